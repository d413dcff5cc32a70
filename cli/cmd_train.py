"""``tasknet pretrain``, ``tasknet train`` and ``tasknet demo``."""

from __future__ import annotations

import sys
from pathlib import Path

import click
from tasknet_edge.cli.main import top
from tasknet_edge.cli.workers import JOBS, THREADS, set_threads


def _echo(msg: str) -> None:
    click.echo(msg, err=False)


@top
@click.command("pretrain")
@click.argument("recipe")
@click.option("--epochs", type=int, default=None, help="Override the recipe's pre-training epochs.")
@click.option("--data-dir", type=click.Path(), default=None, help="The recipe's data from here instead of its "
              "default (mnist: an IDX folder; a user recipe: its data.format); a task model is stored per data.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Train on the first N samples only "
              "(quick looks).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--force", is_flag=True, help="Retrain even if a task model is stored.")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help="Adopt these pre-trained weights (a state dict, loaded as data) instead of training.")
@click.option("--min-accuracy", type=click.FloatRange(0, 1), default=None,
              help="Refuse to store a network below this validation accuracy (no gate unless given).")
@click.option("--no-progress", is_flag=True, help="No progress bars (for logs).")
@THREADS
def pretrain_cmd(recipe: str, epochs: int | None, data_dir: str | None, limit: int | None, seed: int,
                 force: bool, weights: str | None, min_accuracy: float | None, no_progress: bool,
                 threads: int) -> None:
    """Train RECIPE's task network once for its data and store it (with the data's and its own hashes) for
    every later command.

    A network that is trained already (--weights, or the recipe's own weights) is not trained: its accuracy
    on the data is measured and recorded.  Accuracy is a gate only with --min-accuracy, judged on the
    validation split; the test split is only reported."""
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.options import MAX_EPOCHS, check_int, check_seed

    r = get_recipe(recipe)
    native = getattr(r, "pretrain_task_net", None)
    if native is not None:  # a recipe whose task net trains on data of its own kind (mpnet2d: planning problems)
        if weights is not None or data_dir is not None or limit is not None or min_accuracy is not None:
            raise UserError(f"recipe {recipe!r} generates its own data and trains its task network itself; it "
                            f"takes --epochs, --seed, --force, --threads only")
        if epochs is not None:
            check_int("epochs", epochs, 1, MAX_EPOCHS)
        check_seed(seed)
        set_threads(threads)
        native(epochs=epochs, seed=seed, force=force, log=_echo)
        return
    if getattr(r, "train_point", None) is not None:
        raise UserError(f"recipe {recipe!r} has no task network to pre-train (its task is analytic)")
    if epochs is not None:
        check_int("epochs", epochs, 1, MAX_EPOCHS)
    check_seed(seed)
    set_threads(threads)
    if weights is not None:
        from tasknet_edge.models.store import adopt

        adopt(r, weights, data_dir=data_dir, min_accuracy=min_accuracy, log=_echo)
        return
    from tasknet_edge.models.store import pretrain

    pretrain(r, data_dir=data_dir, epochs=epochs, limit=limit, seed=seed, force=force, min_accuracy=min_accuracy,
             progress=not no_progress, log=_echo)


def _train_options(cmd):
    """The TrainOptions schema as click options, with no default of their own: a value not given falls
    through to the recipe's ``train_defaults``, then to the library default (both shown in ``--help``)."""
    from tasknet_edge.train.options import cli_fields

    for name, meta, default in reversed(cli_fields()):
        kind = click.Choice(list(meta["choices"])) if meta["choices"] else meta["type"]
        shown = f" [default: the recipe's, else {default}]" if default is not None else ""
        cmd = click.option(f"--{name.replace('_', '-')}", name, type=kind, default=None,
                           help=meta["help"] + shown)(cmd)
    return cmd


@top
@click.command("train")
@click.argument("recipe")
@click.option("--scheme", "schemes", default="tasknet", show_default=True,
              help="Comma-separated schemes: tasknet, task-aware, task-agnostic, end-to-end, uncompressed.")
@click.option("--z", "zs", default=None, help="Comma-separated bottleneck sizes (default: the recipe's sweep).")
@click.option("--lam", "lams", default=None, help="Comma-separated reconstruction weights lambda >= 0 "
              "(default: the recipe's).")
@click.option("--cut", default=None, help="Split the task network after this block (see 'tasknet bench split'); "
              "several, comma-separated, sweep over cut blocks.")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Sweep directory "
              "(default runs/<recipe>).")
@_train_options
@click.option("--force", is_flag=True, help="Retrain finished points.")
@click.option("--no-progress", is_flag=True, help="No progress bars.")
@click.option("--jobs", type=JOBS, default="auto", show_default=True,
              help="Train this many points at once, in worker processes of one thread each; auto: one per CPU "
                   "core (at most one per point; a single point trains in this process).")
@click.option("--cluster", default=None, metavar="local:N|tcp://HOST:PORT",
              help="Train the points on a Dask cluster instead: local:N (N one-thread worker processes on "
                   "127.0.0.1) or tcp://HOST:PORT (a running 'dask scheduler'); --jobs is then ignored.")
@click.option("--shared-home", is_flag=True, help="With --cluster tcp://...: the workers read TASKNET_HOME and "
              "the recipe file at this machine's paths (a shared file system) instead of receiving them.")
@click.option("--dashboard", is_flag=True, help="With --cluster local:N: serve Dask's dashboard on 127.0.0.1 "
              "(off by default).")
@THREADS
def train_cmd(recipe: str, schemes: str, zs: str | None, lams: str | None, cut: str | None, out: str | None,
              force: bool, no_progress: bool, jobs: int, cluster: str | None, shared_home: bool, dashboard: bool,
              threads: int, **options) -> None:
    """Train codecs around RECIPE's frozen task network (Algorithm 1) for every scheme x lambda x Z.

    Finished points are skipped, so an interrupted sweep resumes (also one started with another --jobs or
    --cluster).  Writes a run directory per point (manifest.json, codec.pt, metrics.json) and
    results.csv/.json/.png, and prints a table.

    Exit code 3: a point is still at chance after its restarts (marked STUCK in the table, results.json
    and the plot; one line on stderr names the points and what to try).  Exit code 2: bad input."""
    from tasknet_edge.cli.lists import parse_float_list, parse_int_list, split_names

    from tasknet_edge.codec.schemes import get_scheme
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.points import train_options

    r = get_recipe(recipe)
    scheme_list = [get_scheme(s).name for s in split_names(schemes, "scheme")]
    z_list = parse_int_list(zs, "Z") if zs is not None else list(getattr(r, "default_zs", (1, 2, 4, 8, 16, 32)))
    lam_list = parse_float_list(lams, "lambda") if lams is not None else [float(getattr(r, "default_lam", 0.01))]
    cuts = split_names(cut, "cut") if cut is not None else None
    for c in cuts or []:
        if c not in r.cuts() and not r.any_module_path:
            raise UserError(f"unknown cut {c!r} for recipe {recipe!r}; valid: {', '.join(r.cuts()) or 'none'}")
    opts = train_options(r, **options, progress=not no_progress)
    cluster_opts = None
    if cluster is not None:
        from tasknet_edge.train.cluster import ClusterOptions, parse_cluster

        cluster_opts = ClusterOptions(parse_cluster(cluster), shared_home=shared_home, dashboard=dashboard)
    elif shared_home or dashboard:
        raise UserError("--shared-home and --dashboard go with --cluster (local:N or tcp://HOST:PORT)")
    set_threads(threads)
    run_sweep(r, scheme_list, z_list, lam_list, out or default_out(r, opts.data_dir), cut=cuts, opts=opts,
              force=force, jobs=jobs, cluster=cluster_opts)


def default_out(recipe, data_dir: str | None) -> str:
    """``runs/<recipe>``, or ``runs/<recipe>-<data folder>`` for other data than the recipe's own."""
    import re

    if not data_dir:
        return f"runs/{recipe.name}"
    return f"runs/{recipe.name}-{re.sub(r'[^A-Za-z0-9_.-]+', '_', Path(data_dir).resolve().name)[:48]}"


DEMO_ZS, DEMO_EPOCHS = (1, 3), 2
# The rise of the recipe's full-budget Z = 1 point (15% of 8 epochs of 391 batches): with 15% of the demo's
# 2 epochs the one byte settled on a poor code book (86.84% vs 98.61%; with this rise 97.79%, demo.json).
DEMO_RISE_STEPS = 469


def demo_options(recipe):
    """The demo's training options: DEMO_EPOCHS epochs a point, rising to the peak learning rate over
    DEMO_RISE_STEPS steps."""
    from tasknet_edge.train.points import train_options

    return train_options(recipe, epochs=DEMO_EPOCHS, rise_steps=DEMO_RISE_STEPS)


def run_sweep(recipe, schemes, zs, lams, out, *, cut=None, opts=None, force=False, jobs=1,
              cluster=None) -> list[dict]:
    """The sweep of ``recipe`` (the object, resolved once by the command), its table printed; exits 3
    when a point is STUCK."""
    from tasknet_edge.bench.report import stuck_summary, table
    from tasknet_edge.errors import EXIT_STUCK
    from tasknet_edge.train.sweep import sweep

    results = sweep(recipe, schemes, zs, lams, out, cut=cut, opts=opts, force=force, jobs=jobs, log=_echo,
                    cluster=cluster)
    click.echo("")
    click.echo(table(results))
    click.echo(f"\nresults: {Path(out) / 'results.csv'}, {Path(out) / 'results.json'}, plot: "
               f"{Path(out) / 'results.png'}")
    stuck = stuck_summary(results)
    if stuck is not None:
        click.echo(f"error: {stuck}", err=True)
        sys.exit(EXIT_STUCK)
    return results


@top
@click.command("demo")
@click.option("--out", type=click.Path(file_okay=False), default="runs/demo", show_default=True)
@click.option("--no-export", is_flag=True, help="Stop after training (skip the Edge TPU export).")
@click.option("--pretrain", "do_pretrain", is_flag=True,
              help="Pre-train the MNIST task net here (~4-5 min on 2 cores) instead of adopting the weights the "
                   "package ships (made by 'tasknet pretrain mnist'); either way a task net already stored in "
                   "TASKNET_HOME is reused.")
@THREADS
def demo_cmd(out: str, no_export: bool, do_pretrain: bool, threads: int) -> None:
    """The main job on the embedded default: the MNIST task net (the shipped weights, measured on the data;
    or pre-trained here), tasknet and task-agnostic codecs at Z = 1 and 3, the table and the plot, then the
    Z = 3 codec exported for the Edge TPU and checked with the emulated compiler."""
    from tasknet_edge.models.store import pretrain, shipped_task_model
    from tasknet_edge.recipes import get_recipe

    set_threads(threads)
    recipe = get_recipe("mnist")
    if do_pretrain:
        pretrain(recipe, log=_echo)
    else:
        shipped_task_model(recipe, log=_echo)
    # DEMO_EPOCHS epochs (not the recipe's 5/8) and two Z keep the demo short; the points train two at a time
    # (tasknet's chain sets the pace, so its Z = 3 starts speculatively beside Z = 1's end: sweep.schedule).
    run_sweep(recipe, ["tasknet", "task-agnostic"], list(DEMO_ZS), [0.01], out,
              opts=demo_options(recipe), jobs=2)
    if no_export:
        return
    from tasknet_edge.cli.cmd_export import export_cmd

    click.get_current_context().invoke(export_cmd, run_dir=str(Path(out) / "tasknet_z3_lam0.01"), target="edgetpu",
                                       out_dir=None, input_type=None, limit=None, budget_mib=None)
    click.echo("\nnext: the 'tasknet' command is in the virtual environment: 'source .venv/bin/activate' (or run "
               ".venv/bin/tasknet), then 'tasknet --help'")
