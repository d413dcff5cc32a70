"""Targets of recipes written on the user-recipe interface, end to end: pre-train (or reuse) the task net,
sweep tasknet and task-agnostic over Z, export one point for the Edge TPU (emulated check), and record.

- ``sensors`` (built in, SYNTHETIC simulator; paper Section IV-D): task net >= 90% test accuracy; tasknet
  within 1 pp of uncompressed at some Z <= 4 bytes per window (the Z is chosen on validation), task-agnostic
  at that Z clearly below (error ratio); that robot model fully mapped.
- ``fashion`` (``examples/fashion_mnist.toml``: a TOML file and the user's own ResNet, no package edits;
  needs Debian's dataset-fashion-mnist): tasknet / task-agnostic at Z = 1, 3, 8; Z = 3 exported, fully
  mapped, int8 vs float accuracy.

    python -m tasknet_edge.benchmarks.recipe_targets sensors [--jobs 2]
    python -m tasknet_edge.benchmarks.recipe_targets fashion [--jobs 2]

Resumable (a finished point or a stored task net is reused).  Test figures are reported; every choice
reads the validation split.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tasknet_edge.bench.figures import record
from tasknet_edge.bench.report import table
from tasknet_edge.recipes import get_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPES = {
    "sensors": {"ref": "sensors", "zs": [1, 2, 4, 8], "export_z": None, "max_z": 4},
    "fashion": {"ref": str(ROOT / "examples" / "fashion_mnist.toml"), "zs": [1, 3, 8], "export_z": 3, "max_z": None},
}


def _valid(r: dict) -> float:
    return r["attempts"][r.get("chosen_attempt", 0)]["valid"]["accuracy"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recipe", choices=sorted(RECIPES))
    ap.add_argument("--out", default=None, help="sweep directory (default runs/<recipe>-targets)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from tasknet_edge.export.runs_export import export_run

    from tasknet_edge.models.store import pretrain
    from tasknet_edge.train.points import train_options
    from tasknet_edge.train.sweep import sweep

    spec = RECIPES[args.recipe]
    recipe = get_recipe(spec["ref"])
    out = Path(args.out or f"runs/{recipe.name}-targets")
    t0 = time.time()
    info = pretrain(recipe, progress=False)
    pretrain_s = time.time() - t0
    lam = float(getattr(recipe, "default_lam", 0.01))
    t1 = time.time()
    res = sweep(recipe.ref, ["tasknet", "task-agnostic"], spec["zs"], [lam], out, jobs=args.jobs,
                opts=train_options(recipe, progress=False))
    sweep_s = time.time() - t1
    print(table(res))
    unc_test, unc_valid = info["test_accuracy"], info["valid_accuracy"]
    tn = {r["z"]: r for r in res if r["scheme"] == "tasknet"}
    ag = {r["z"]: r for r in res if r["scheme"] == "task-agnostic"}
    checks: list[tuple[str, bool, str]] = []
    pct = lambda a: f"{100 * a:.2f}%"  # noqa: E731
    if spec["max_z"] is not None:  # the smallest Z within 1 pp of uncompressed, chosen on validation
        ok_z = [z for z in sorted(tn) if z <= spec["max_z"] and unc_valid - _valid(tn[z]) <= 0.01]
        z_sel = ok_z[0] if ok_z else max(z for z in tn if z <= spec["max_z"])
        checks.append(("task net >= 90% (test)", unc_test >= 0.90, pct(unc_test)))
        gap = unc_test - tn[z_sel]["test_accuracy"]
        checks.append((f"tasknet within 1 pp of uncompressed at Z <= {spec['max_z']} (Z={z_sel}, chosen on valid)",
                       gap <= 0.01, f"{pct(tn[z_sel]['test_accuracy'])} vs {pct(unc_test)} ({100 * -gap:+.2f} pp)"))
        ratio = (1 - ag[z_sel]["test_accuracy"]) / max(1 - tn[z_sel]["test_accuracy"], 1e-4)
        checks.append((f"task-agnostic at Z={z_sel} clearly below (error ratio)",
                       ag[z_sel]["test_accuracy"] < tn[z_sel]["test_accuracy"] - 0.05,
                       f"{pct(ag[z_sel]['test_accuracy'])}, error {ratio:.1f}x tasknet's"))
    else:
        z_sel = spec["export_z"]
    run_dir = out / f"tasknet_z{z_sel}_lam{lam:g}"
    t2 = time.time()
    rep = export_run(run_dir, target="edgetpu", log=None)
    export_s = time.time() - t2
    mapped = rep.get("ops_on_edgetpu") == rep.get("ops_total")
    checks.append((f"exported Z={z_sel} robot model fully mapped (emulated edgetpu_compiler)", bool(mapped),
                   f"{rep.get('ops_on_edgetpu')}/{rep.get('ops_total')} ops, off-chip {rep.get('off_chip_param_bytes')} B"))
    checks.append((f"int8 deployed vs float (Z={z_sel})", abs(rep["int8_test_accuracy"] - rep["float_test_accuracy"]) <= 0.01,
                   f"{pct(rep['int8_test_accuracy'])} vs {pct(rep['float_test_accuracy'])}"))
    print(f"\n{recipe.display_name} targets (test split):")
    for name, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    summary = {"recipe": recipe.ref, "data": info.get("data_name"), "uncompressed_test_accuracy": unc_test,
               "pretrain_seconds": pretrain_s, "sweep_seconds": sweep_s, "export_seconds": export_s,
               "checks": [{"target": n, "pass": ok, "measured": d} for n, ok, d in checks],
               "points": {f"{r['scheme']} Z={r['z']}": r["test_accuracy"] for r in res}}
    (out / "targets.json").write_text(json.dumps(summary, indent=2))
    name = recipe.display_name if args.recipe != "sensors" else "sensors (SYNTHETIC)"
    rows = [(f"{name}: task net (uncompressed), test", pct(unc_test))]
    rows += [(f"{name}: tasknet / task-agnostic Z={z}", f"{pct(tn[z]['test_accuracy'])} / {pct(ag[z]['test_accuracy'])}")
             for z in sorted(tn)]
    rows += [(f"{name}: exported Z={z_sel} robot model (emulated Edge TPU check)",
              f"{rep.get('ops_on_edgetpu')}/{rep.get('ops_total')} ops mapped; int8 {pct(rep['int8_test_accuracy'])} "
              f"vs float {pct(rep['float_test_accuracy'])}"),
             (f"{name}: targets met", f"{sum(ok for _, ok, _ in checks)} of {len(checks)}")]
    record(f"recipe_{args.recipe}", f"python -m tasknet_edge.benchmarks.recipe_targets {args.recipe}", rows,
           out_dir=args.figures)
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
