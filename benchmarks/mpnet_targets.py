"""The motion-planning targets (the paper's Fig. "Neural Motion Planning on Mars Terrain Data"), measured
on the mpnet2d recipe:

- uncompressed MPNet (the float 28-value embedding): success >= 95% seen, >= 90% unseen, path cost within
  2% of the exact expert on its feasible paths;
- tasknet at Z = 4 within 1 point of uncompressed on seen and unseen; task-agnostic at Z = 4 below it;
- out of domain (SYNTHETIC Mars-like steep slopes): tasknet at Z = 4 and 8 at least as successful as
  task-agnostic at the same Z, beside MPNet's own Z = 28;
- the Z = 1, 2, 4, 8, 28 curves of both schemes on one plot (``docs/figures/mpnet_targets.png``);
- tasknet Z = 4 exported at the embedding cut: every robot op mapped (EMULATED Edge TPU check), the deployed
  pair's planning success within 1 point of PyTorch's.

    python -m tasknet_edge.benchmarks.mpnet_targets --out runs/mpnet-targets

It pre-trains MPNet if none is stored (``tasknet pretrain mpnet2d``), then runs one resumable sweep
(tasknet, task-agnostic, uncompressed) with the recipe's defaults, and records the figures with the CPU
time and the machine's load.  A finished point planned in another loop than the recipe's is planned
again (its codec as trained: planning only).  The parts can run as side-by-side processes (``--only
rescore --points A,B``, ``--only references``, ``--only export``), then one ``--reuse`` run collects
them (the references and the export as they were written: the record names the loop each was planned in,
and the plot says so where the references' loop is not the recipe's).  As references it also plans with a **zero** embedding (no obstacle
information) and a **shuffled** one (a neighbouring environment's): what success owes to the obstacle code;
and it reports every point's **first-plan** success (before any replanning), which replanning otherwise hides.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ZS = [1, 2, 4, 8, 28]
SPLITS = ("seen", "unseen", "ood")


def _pt(rows: list[dict], scheme: str, z: int | None = None) -> dict[str, Any]:
    return next(r for r in rows if r["scheme"] == scheme and (z is None or r["z"] == z))


def checks(rows: list[dict]) -> list[tuple[str, bool, str]]:
    from math import inf

    from tasknet_edge.planning.planner import ratio_text

    unc = _pt(rows, "uncompressed")
    out = []
    out.append(("uncompressed MPNet: success >= 95% seen, >= 90% unseen, cost within 2% of the expert",
                unc["success_seen"] >= 0.95 and unc["success_unseen"] >= 0.90
                and max(unc["cost_ratio_unseen"] or inf, unc["cost_ratio_seen"] or inf) <= 1.02,
                f"seen {100 * unc['success_seen']:.1f}%, unseen {100 * unc['success_unseen']:.1f}%, cost/expert "
                f"{ratio_text(unc['cost_ratio_seen'])} seen, {ratio_text(unc['cost_ratio_unseen'])} unseen"))
    tn4, ag4 = _pt(rows, "tasknet", 4), _pt(rows, "task-agnostic", 4)
    gaps = {s: unc[f"success_{s}"] - tn4[f"success_{s}"] for s in ("seen", "unseen")}
    out.append(("tasknet Z=4 within 1 pt of uncompressed (seen, unseen)", all(g <= 0.01 for g in gaps.values()),
                ", ".join(f"{s} {100 * tn4[f'success_{s}']:.1f}% ({-100 * g:+.1f} pt)" for s, g in gaps.items())))
    out.append(("task-agnostic Z=4 below tasknet Z=4 (seen, unseen)",
                all(ag4[f"success_{s}"] < tn4[f"success_{s}"] for s in ("seen", "unseen")),
                ", ".join(f"{s} {100 * ag4[f'success_{s}']:.1f}% vs {100 * tn4[f'success_{s}']:.1f}%"
                          for s in ("seen", "unseen"))))
    z48 = [(_pt(rows, "tasknet", z), _pt(rows, "task-agnostic", z)) for z in (4, 8)]
    out.append(("ood: tasknet >= task-agnostic at Z=4 and 8", all(t["success_ood"] >= a["success_ood"] for t, a in z48),
                ", ".join(f"Z={t['z']}: tasknet {100 * t['success_ood']:.1f}% vs task-agnostic "
                          f"{100 * a['success_ood']:.1f}%" for t, a in z48)
                + f"; MPNet's own Z=28 {100 * unc['success_ood']:.1f}%"))
    return out


BLIND_NOISE = (1.0, 2.0)  # workspace units; MPNet's dropout moves its waypoints by about 1


def blind_step(noise: float, seed: int = 0):
    """A planner with no obstacle code at all: a step of at most 4 units straight at the target plus
    Gaussian noise, as a step function of the same planning loop.  What replanning alone achieves."""
    import numpy as np

    rng = np.random.default_rng(seed)

    def step(_z, cur, goal):
        d = goal - cur
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return cur + d / np.maximum(n, 1e-9) * np.minimum(n, 4.0) + noise * rng.standard_normal(cur.shape)
    return step


def blind_references(splits, loop, names: tuple[str, ...] = SPLITS) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`blind_step`'s probe figures (success, first plans, cost, checks, replans) per noise level on
    the splits ``names``, planned by ``loop`` (the loop every planner is scored with)."""
    import numpy as np

    from tasknet_edge.planning import train as T

    out: dict[str, dict[str, dict[str, float]]] = {}
    for nz in BLIND_NOISE:
        for s in names:
            m = T.evaluate(blind_step(nz), np.zeros((len(splits[s].clouds), 1)), splits[s], loop=loop)
            out.setdefault(f"blind_noise_{nz:g}", {})[s] = T.probe_row(m)
    return out


def references(home: Path | None = None) -> tuple[dict[str, dict[str, dict[str, float]]], dict[str, Any]]:
    """The code probes on the validation and test splits, planned by the recipe's loop: the planner with its
    **own** embedding, a **zero** one (no obstacle information) and a **shuffled** one (each environment
    with its neighbour's): next-waypoint RMS error on the expert steps, final and first-plan success, cost,
    collision checks, replans; and the blind reference planners (:func:`blind_references`)."""
    from tasknet_edge.planning import train as T
    from tasknet_edge.recipes import get_recipe

    r = get_recipe("mpnet2d")
    net, _ = r.load_task_net(home)
    splits, _ = r.planning_data(home, log=lambda _m: None)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for s in ("valid", *SPLITS):
        e = T.embed(net.encoder, splits[s].clouds)
        out[s] = T.code_probes(net.planner, e, splits[s], r.spacing, loop=r.loop, dropout=r.plan_dropout)
    return out, blind_references(splits, r.loop, ("valid", *SPLITS))


def stored_references(out: Path, reuse: bool) -> tuple[dict, dict, dict | None]:
    """:func:`references`, written to ``out/references.json`` with the loop they were planned in; with
    ``reuse``, read from there as they are.  Returns them and that loop (None: not recorded)."""
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import read_json, write_json

    path = out / "references.json"
    if reuse and path.exists():
        r = read_json(path, "code probes")
        return r["references"], r["blind"], _loop_of(r)
    rec = get_recipe("mpnet2d")
    refs, blind = references()
    write_json(path, {"references": refs, "blind": blind, "loop": rec.loop_kwargs, "plan_dropout": rec.plan_dropout})
    return refs, blind, _loop_of({"loop": rec.loop_kwargs, "plan_dropout": rec.plan_dropout})


def _loop_of(r: dict) -> dict | None:
    return {"loop": r["loop"], "plan_dropout": r.get("plan_dropout")} if r.get("loop") else None


def stored_export(point: Path, reuse: bool) -> dict[str, Any]:
    """The tasknet Z=4 point exported and planned deployed; with ``reuse``, an earlier export.json of it
    (its report names the loop it was planned in)."""
    from tasknet_edge.planning.export import export_point
    from tasknet_edge.store.artifacts import read_json

    path = point / "export_edgetpu" / "export.json"
    if reuse and path.exists():
        return read_json(path, "export report")
    return export_point(point, point / "export_edgetpu")


def rescore_stale(out: Path, names: list[str] | None = None, log=print) -> list[str]:
    """Plan again, in the recipe's loop, every finished point under ``out`` (only ``names`` if given)
    that was planned in another; returns the points re-planned."""
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import read_json

    rec = get_recipe("mpnet2d")
    done = []
    for d in sorted(p.parent for p in out.glob("*/metrics.json")):
        if (names is None or d.name in names) and not rec.scored_in_loop(read_json(d / "metrics.json", "run metrics")):
            rec.rescore_point(d, log=log)
            done.append(d.name)
    return done


def verdicts(rows: list[dict], refs: dict[str, dict[str, float]], exported: dict[str, Any] | None
             ) -> list[tuple[str, bool, str]]:
    """Each target as (what, met, the figures)."""
    # first, whether the comparison means anything: a planner that plans as well with no obstacle code is a
    # failed task network for this experiment, whatever the curves show (own, zero and shuffled code all
    # from the references, so all three were planned in one loop)
    u = refs["unseen"]
    own = u["own"]
    results = [("the task net uses its obstacle code: MPNet (Z=28 float) beats a zero and a shuffled embedding "
                "by more than 3 pt (unseen, final and first plans, in the references' loop)",
                own["success"] - 0.03 > max(u["zero"]["success"], u["shuffled"]["success"])
                and own["first_plan_success"] - 0.03 > max(u["zero"]["first_plan_success"],
                                                            u["shuffled"]["first_plan_success"]),
                f"{100 * own['success']:.1f}% vs zero {100 * u['zero']['success']:.1f}% and shuffled "
                f"{100 * u['shuffled']['success']:.1f}%; first plans {100 * own['first_plan_success']:.1f}% vs "
                f"{100 * u['zero']['first_plan_success']:.1f}% and {100 * u['shuffled']['first_plan_success']:.1f}%; "
                f"next-waypoint RMS {own['next_waypoint_rms']:.2f} / {u['zero']['next_waypoint_rms']:.2f} / "
                f"{u['shuffled']['next_waypoint_rms']:.2f} units (own / zero / shuffled)"),
               *checks(rows)]
    if exported is not None:
        pl = exported["planning"]
        tpu = exported["edgetpu_emulated"]
        results.append(("export tasknet Z=4: every op mapped (emulated), deployed success within 1 pt of PyTorch",
                        tpu["ops_on_edgetpu"] == tpu["ops_total"] and all(
                            abs(v["deployed_success"] - v["pytorch_success"]) <= 0.01 for v in pl.values()),
                        f"{tpu['ops_on_edgetpu']}/{tpu['ops_total']} ops mapped (emulated); "
                        + ", ".join(f"{s} {100 * v['deployed_success']:.1f}% deployed vs {100 * v['pytorch_success']:.1f}%"
                                    for s, v in pl.items())
                        + f"; bytes equal to PyTorch {100 * exported['message_agreement']['exact_fraction']:.2f}%"))
    return results


def code_worth_rows(refs: dict, blind: dict) -> list[tuple[str, str]]:
    """Per split, what the code is worth: MPNet with its own, a zero and a shuffled code and the blind
    planners, each with success, first-plan success, cost/expert, collision checks and replans."""
    from tasknet_edge.planning.planner import ratio_text

    def cell(v: dict) -> str:
        return (f"{100 * v['success']:.1f}% / {100 * v['first_plan_success']:.1f}% / {ratio_text(v['cost_ratio'])} / "
                f"{v['mean_checks']:.0f} / {v['mean_replans']:.2f}")

    out = []
    for s, v in refs.items():
        names = ["own", "zero", "shuffled"] + [n.replace("_noise_", " noise ") for n in blind]
        cells = [cell(v[k]) for k in ("own", "zero", "shuffled")] + [cell(b[s]) for b in blind.values()]
        out.append((f"{s}: success / first plans / cost/expert / checks / replans, " + " | ".join(names),
                    " | ".join(cells)))
        out.append((f"{s}: next-waypoint RMS own / zero / shuffled code (units)",
                    " / ".join(f"{v[k]['next_waypoint_rms']:.3f}" for k in ("own", "zero", "shuffled"))))
    return out


def _curves(ax, rows: list[dict], scheme: str, key: str, in_loop: Callable[[dict], bool], color: str,
            label: bool = True) -> None:
    """One scheme's points over Z: those planned in the recipe's loop filled and joined by a solid line,
    the others hollow on a dotted one (figures of two loops are never joined)."""
    for mine in (True, False):
        pts = sorted((r for r in rows if r["scheme"] == scheme and in_loop(r) == mine), key=lambda r: r["z"])
        if pts:
            ax.plot([r["z"] for r in pts], [100 * r[key] for r in pts], "o-" if mine else "o:", color=color,
                    mfc=color if mine else "none", label=(scheme if mine else f"{scheme} (another loop)") if label
                    else None)


def plot(rows: list[dict], refs: dict[str, dict[str, float]], path: Path, blind: dict | None = None,
         in_loop: Callable[[dict], bool] = lambda _r: True, refs_in_loop: bool = True) -> None:
    """The curves; a point planned in another loop than the recipe's is drawn hollow, and the title says
    where the references were."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tasknet_edge.bench.report import COLORS
    from tasknet_edge.store.artifacts import atomic_path

    unc = _pt(rows, "uncompressed")
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    for ax, s in zip(axes, SPLITS, strict=False):
        for scheme in ("tasknet", "task-agnostic"):
            _curves(ax, rows, scheme, f"success_{s}", in_loop, COLORS[scheme])
        ax.axhline(100 * unc[f"success_{s}"], color=COLORS["uncompressed"], ls="--", label="MPNet (float, Z=28)")
        ax.axhline(100 * refs[s]["zero"]["success"], color="grey", ls=":", label="zero embedding")
        ax.axhline(100 * refs[s]["shuffled"]["success"], color="grey", ls="-.", label="shuffled embedding")
        for name, b in (blind or {}).items():
            ax.axhline(100 * b[s]["success"], color="black", lw=0.8, ls=(0, (1, 3 * float(name.split("_")[-1]))),
                       label=f"no code (straight + noise {name.split('_')[-1]})")
        ax.set_xscale("log", base=2)
        ax.set_xticks(ZS, [str(z) for z in ZS])
        ax.set_xlabel("bottleneck Z (bytes per obstacle message)")
        ax.set_title({"seen": "seen test", "unseen": "unseen test", "ood": "out of domain (SYNTHETIC Mars)"}[s])
        ax.grid(alpha=0.3)
    ax = axes[3]
    for scheme in ("tasknet", "task-agnostic"):
        _curves(ax, rows, scheme, "first_plan_success_unseen", in_loop, COLORS[scheme], label=False)
    ax.axhline(100 * unc["first_plan_success_unseen"], color=COLORS["uncompressed"], ls="--")
    ax.axhline(100 * refs["unseen"]["zero"]["first_plan_success"], color="grey", ls=":")
    ax.axhline(100 * refs["unseen"]["shuffled"]["first_plan_success"], color="grey", ls="-.")
    ax.set_xscale("log", base=2)
    ax.set_xticks(ZS, [str(z) for z in ZS])
    ax.set_xlabel("bottleneck Z")
    ax.set_title("unseen test, first plans (no replanning)")
    ax.grid(alpha=0.3)
    axes[0].set_ylabel("planning success (%)")
    axes[0].legend(fontsize=8)
    notes = [] if all(in_loop(r) for r in rows) else ["hollow points: planned in another loop"]
    notes += [] if refs_in_loop else ["references (MPNet Z=28 excepted) planned in another loop"]
    fig.suptitle("mpnet2d: feasible collision-free paths vs obstacle-code size"
                 + (f" ({'; '.join(notes)}: see the record)" if notes else ""))
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.14, top=0.86, wspace=0.2)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def _part(only: str, out: Path, points: list[str] | None) -> int:
    """One part of the benchmark (``--only``), its results left where a ``--reuse`` run finds them."""
    if only == "rescore":
        print(f"re-planned: {', '.join(rescore_stale(out, points)) or 'none (all in the recipe loop)'}")
    elif only == "references":
        stored_references(out, reuse=False)
    else:
        stored_export(out / "tasknet_z4_lam0.01", reuse=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/mpnet-targets", help="the sweep directory (resumable)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    ap.add_argument("--no-export", action="store_true", help="skip exporting tasknet Z=4 (robot int8 TFLite, "
                    "server ONNX) and planning with the deployed pair")
    ap.add_argument("--reuse", action="store_true", help="take the code probes from OUT/references.json and the "
                    "export from its export.json where an earlier run (or a side-by-side process) wrote them, "
                    "in whatever loop (recorded)")
    ap.add_argument("--only", choices=("rescore", "references", "export"), default=None,
                    help="run one part and stop (no sweep, no record): re-plan stale points, the code probes, or "
                         "the export; for side-by-side processes, collected by a --reuse run")
    ap.add_argument("--points", default=None, help="with --only rescore: these point names only (comma-separated)")
    args = ap.parse_args(argv)
    argv_used = sys.argv[1:] if argv is None else argv
    import torch

    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.sweep import sweep

    torch.set_num_threads(1)
    c0, t0 = time.process_time(), time.time()
    try:
        rec = get_recipe("mpnet2d")
        info = rec.pretrain_task_net()
        if args.only is not None:
            return _part(args.only, Path(args.out), args.points.split(",") if args.points else None)
        if not args.reuse:
            rescore_stale(Path(args.out))
        from tasknet_edge.train.points import train_options

        rows = sweep("mpnet2d", ["tasknet", "task-agnostic", "uncompressed"], ZS, [rec.default_lam], args.out,
                     opts=train_options(rec, progress=False))
        refs, blind, refs_loop = stored_references(Path(args.out), args.reuse)
        point = Path(args.out) / "tasknet_z4_lam0.01"
        exported = None if args.no_export else stored_export(point, args.reuse)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from tasknet_edge.bench.figures import DEFAULT_DIR, record
    from tasknet_edge.planning.planner import ratio_text

    fig_dir = Path(args.figures) if args.figures else DEFAULT_DIR
    refs_in_loop = refs_loop == {"loop": rec.loop_kwargs, "plan_dropout": rec.plan_dropout}
    plot(rows, refs, fig_dir / "mpnet_targets.png", blind, rec.scored_in_loop, refs_in_loop)
    results = verdicts(rows, refs, exported)
    for what, ok, detail in results:
        print(f"[{'PASS' if ok else 'FAIL'}] {what}: {detail}")
    load = os.getloadavg()
    table = [(f"{r['scheme']} Z={r['z'] if r['z'] is not None else '28 float'}: success seen / unseen / ood "
              "(first plans unseen)",
              f"{100 * r['success_seen']:.1f} / {100 * r['success_unseen']:.1f} / {100 * r['success_ood']:.1f}% "
              f"({100 * r['first_plan_success_unseen']:.1f}%), cost/expert seen {ratio_text(r['cost_ratio_seen'])}, "
              f"unseen {ratio_text(r['cost_ratio_unseen'])}; "
              + ("the recipe's loop" if rec.scored_in_loop(r) else f"another loop: {r.get('loop')}")) for r in rows]
    loops = [("the recipe's loop (every figure marked so was planned in it)", f"{rec.loop_kwargs}, dropout "
              f"{rec.plan_dropout}"),
             ("the loop of the references (zero, shuffled, no code)", "the recipe's" if refs_in_loop
              else f"another: {refs_loop or 'not recorded (the loop before best-of-K)'}"),
             ("the loop of the export's planning", "the recipe's" if exported is None or rec.scored_in_loop(exported)
              else f"another: {exported.get('loop')}")]
    record("mpnet_targets", "python -m tasknet_edge.benchmarks.mpnet_targets " + shlex.join(argv_used),
           [(f"{'PASS' if ok else 'FAIL'}: {what}", detail) for what, ok, detail in results] + table + loops
           + code_worth_rows(refs, blind),
           out_dir=fig_dir,
           extra={"points": [{k: v for k, v in r.items() if k != "history"} for r in rows], "references": refs, "blind": blind,
                  "task_model": {k: info.get(k) for k in ("valid", "seen", "unseen", "ood", "cpu_seconds",
                                                          "generation_cpu_seconds", "pretrain", "net", "planning")},
                  "cpu_seconds_this_run": time.process_time() - c0, "wall_seconds_this_run": time.time() - t0,
                  "load_average_end": list(load), "png": "mpnet_targets.png", "export": exported,
                  "recipe_loop": rec.loop_kwargs, "references_loop": refs_loop})
    return 0


if __name__ == "__main__":
    sys.exit(main())
