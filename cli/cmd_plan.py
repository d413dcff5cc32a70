"""``tasknet plan``: choose the cut and the message size (and kind) for a robot, its link and an accuracy budget."""

from __future__ import annotations

import sys

import click
from tasknet_edge.cli.constraint_types import BLOCK, DROP, DURATION, LINK, MESSAGE_RATE, MILLISECONDS, SIZE
from tasknet_edge.cli.main import top
from tasknet_edge.cli.workers import JOBS, THREADS


@top
@click.command("plan")
@click.argument("recipe")
@click.option("--link", "link_bps", type=LINK, required=True, help="The link's rate: 64kbit/s, 2Mbit/s, ...")
@click.option("--rate", "rate_hz", type=MESSAGE_RATE, required=True, help="Messages per second the robot sends, "
              "e.g. 10/s.")
@click.option("--robot-ms", type=MILLISECONDS, default=None, help="Robot latency budget in ms (against the Edge "
              "TPU ESTIMATE of 'bench split'); none unless given.")
@click.option("--max-drop", type=DROP, default=1.0, show_default=True, help="Points of validation accuracy the "
              "point may lose against f (a regression recipe: the validation task loss allowed).")
@click.option("--on-chip", "on_chip", type=SIZE, default="6MiB", show_default=True,
              help="On-chip parameter budget of the robot side, e.g. 6MiB.")
@click.option("--budget", type=DURATION, default=None, help="Time the search may take, e.g. 30m: when it runs "
              "out, the best point established so far is chosen (and said so).")
@click.option("--block", type=BLOCK, default="32", show_default=True, help="Messages per entropy-coded block "
              "(1..256): a categorical message whose int8 frame does not fit the link is sent range-coded in "
              "blocks of N, the block's framing shared by N (each message then waits for N - 1 others).")
@click.option("--cuts", default=None, help="Candidate cuts, comma-separated; 'none' is the codec on the input "
              "(default: none and every cut of the recipe).")
@click.option("--z", "zs", default=None, help="Candidate Z values (default: the recipe's sweep).")
@click.option("--messages", default="scalar,categorical", show_default=True, help="Candidate message kinds.")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="The full training budget in optimizer "
              "steps (default: the recipe's); the shorter rungs divide it by --eta.")
@click.option("--rungs", type=click.IntRange(1, 6), default=3, show_default=True, help="Successive-halving rungs.")
@click.option("--eta", type=click.FloatRange(min=1.5, max=10), default=3.0, show_default=True,
              help="Budget factor between rungs; 1/eta of the candidates continue.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Train on the first N training samples "
              "(validation: N/5, at least 200).")
@click.option("--test-limit", type=click.IntRange(min=1), default=None, help="Test figures on the first N samples.")
@click.option("--check/--no-check", default=True, show_default=True, help="Judge each cut's robot side with the "
              "EMULATED Edge TPU compiler (full-int8 conversion, tens of seconds per cut and kind; cached).")
@click.option("--cost-only", is_flag=True, help="Stop after costing every candidate (no training, no task "
              "model needed): what is feasible, and why the rest is not.")
@click.option("--export/--no-export", "export", default=True, show_default=True,
              help="Export the chosen point for the Edge TPU ('tasknet export').")
@click.option("--jobs", type=JOBS, default="1", show_default=True, help="Points trained at once "
              "(worker processes; auto: one per CPU core). The plan trains in waves of this many points.")
@click.option("--cluster", default=None, metavar="local:N|tcp://HOST:PORT", help="Train the points on a Dask "
              "cluster, as 'tasknet train --cluster'.")
@click.option("--out", default=None, type=click.Path(file_okay=False), help="Output directory (default "
              "runs/plan-<recipe>); its points are reused by a later plan.")
@THREADS
def plan_cmd(recipe: str, link_bps: float, rate_hz: float, robot_ms: float | None, max_drop: float, on_chip,
             budget: float | None, block: int, cuts: str | None, zs: str | None, messages: str, steps: int | None, rungs: int,
             eta: float, limit: int | None, test_limit: int | None, check: bool, cost_only: bool, export: bool, jobs: int,
             cluster: str | None, out: str | None, threads: int) -> None:
    """The cut, Z and message kind of RECIPE that meet the link (--link at --rate, framed bytes; entropy-coded
    blocks of --block messages where int8 frames do not fit a categorical message), the robot's
    latency (--robot-ms, Edge TPU ESTIMATE), the on-chip budget and every op mapped (EMULATED compiler), with at
    most --max-drop points below f on the validation split -- found by costing every candidate without
    training, then successive halving, smallest messages first.  Test figures for the chosen point only.

    Writes plan.json, plan.txt, frontier.csv, frontier.png, costing.json, manifest.json and the chosen point's
    export to --out.  Exit code 4: the constraints cannot be met (one line names the binding constraint and the
    closest feasible point); 2: bad input."""
    from pathlib import Path

    from tasknet_edge.cli.lists import parse_int_list, split_names

    from tasknet_edge.codec.message import check_kind
    from tasknet_edge.deploy_plan.constraints import Constraints
    from tasknet_edge.deploy_plan.plan import Settings
    from tasknet_edge.errors import EXIT_UNMET, UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.points import train_options

    r = get_recipe(recipe)
    if getattr(r, "train_point", None) is not None:
        raise UserError(f"recipe {recipe!r} is solved without a task network; plan takes a recipe with one")
    cut_list = [None if c == "none" else c for c in split_names(cuts, "cut")] if cuts else [None, *r.cuts()]
    for c in cut_list:
        if c is not None and c not in r.cuts() and not r.any_module_path:
            raise UserError(f"unknown cut {c!r} for recipe {recipe!r}; valid: none, {', '.join(r.cuts())}")
    z_list = parse_int_list(zs, "Z") if zs else list(getattr(r, "default_zs", (1, 2, 4, 8, 16)))
    kinds = [check_kind(m) for m in split_names(messages, "message kind")]
    cons = Constraints(link_bps, rate_hz, robot_ms, max_drop, on_chip, budget, block)
    opts = train_options(r, steps=steps, limit=limit, test_limit=test_limit, progress=False)
    cluster_opts = _cluster(cluster)
    import torch

    torch.set_num_threads(threads)
    out_dir = Path(out or f"runs/plan-{r.name}")
    settings = Settings(cut_list, z_list, kinds, rungs, eta, steps, check, export, test_limit, cost_only)
    result = _run(r, cons, settings, out_dir, opts, jobs, cluster_opts)
    if "unmet" in result:
        click.echo(f"error: {result['unmet']['line']}", err=True)
        sys.exit(EXIT_UNMET)


def _cluster(spec: str | None):
    if spec is None:
        return None
    from tasknet_edge.train.cluster import ClusterOptions, parse_cluster

    return ClusterOptions(parse_cluster(spec))


def _run(r, cons, settings, out_dir, opts, jobs, cluster_opts) -> dict:
    """Run the plan, print its table, write its files and manifest."""
    from tasknet_edge.deploy_plan.plan import run_plan
    from tasknet_edge.deploy_plan.report import format_table, write_outputs
    from tasknet_edge.store.artifacts import check_output_dir, manifest, write_json

    check_output_dir(out_dir)
    result = run_plan(r, cons, settings, out_dir, opts, jobs=jobs, cluster=cluster_opts,
                      log=lambda m: click.echo(m, err=True))
    click.echo(format_table(result))
    names = write_outputs(result, out_dir)
    write_json(out_dir / "manifest.json", {**manifest({"command": "plan", "argv": sys.argv[1:],
                                                      "constraints": cons.to_dict(), "settings": result["settings"]}),
                                           "outputs": [*names, "costing.json"]})
    click.echo(f"wrote {out_dir / 'plan.json'}, plan.txt, frontier.csv, frontier.png, costing.json, manifest.json",
               err=True)
    return result
