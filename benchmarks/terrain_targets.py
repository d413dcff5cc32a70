"""The terrain targets of the split-computing issue, measured on the synthetic terrain recipe with its
default task net (EfficientNet-Lite0 fine-tuned from ImageNet; ``--recipe terrain-b0`` for B0 from scratch):

- at cut 5c with Z = 16 (where the paper reports it), task-aware error at most one third of the
  task-agnostic error (the paper: 3.87x lower), with tasknet beside it and the PCA probe
  (:mod:`tasknet_edge.benchmarks.feature_probe`) as the reference a converged task-agnostic fit is held to;
- the exported robot side at 5c (prefix + encoder of the task-aware Z = 16 point): every op on the Edge TPU
  (EMULATED check), parameters within the on-chip budget, deployed int8 accuracy within 1 point of the float
  pipeline, export in under 3 minutes;
- at every cut from 4c on (4c, 5a, 5b, 5c, 6a, 6b, 6c, 6d) with Z = 128, task-aware within 1.5 points of
  the uncompressed accuracy.

    python -m tasknet_edge.benchmarks.terrain_targets --out runs/terrain-targets [--jobs 2]

Resumable sweeps with the recipe's training defaults (``<out>/5c-z16`` first, then ``<out>/z128``), so a
rerun only trains what is missing.  Needs the stored task net (``tasknet pretrain terrain``).
``--z128-cuts none`` skips the Z = 128 sweep (the slow part: the early cuts' suffix is most of the network);
``--epochs``/``--baseline-epochs``/``--limit`` give a reduced run, which the recorded figures then say they
are.  Errors are against the labels; the error against f's own predictions (``agreement_with_f``) is
printed too, since it isolates what compression costs from what f gets wrong anyway.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import record
from tasknet_edge.bench.report import table
from tasknet_edge.errors import UserError
from tasknet_edge.recipes import get_recipe
from tasknet_edge.store.artifacts import write_json

CUTS_4C_ON = ["4c", "5a", "5b", "5c", "6a", "6b", "6c", "6d"]
EXPORT_SECONDS_TARGET = 180.0
INT8_GAP_TARGET = 0.01


def ratio_check(z16: list[dict], unc: float) -> tuple[str, bool, str]:
    """Task-aware vs task-agnostic error at 5c, Z = 16 (tasknet beside them)."""
    by16 = {r["scheme"]: r for r in z16}
    aware, agnostic = by16["task-aware"], by16["task-agnostic"]
    e_aw, e_ag = 1 - aware["test_accuracy"], 1 - agnostic["test_accuracy"]
    d_aw, d_ag = 1 - aware["agreement_with_f"], 1 - agnostic["agreement_with_f"]
    ratio = e_ag / max(e_aw, 1e-9)
    tasknet = by16.get("tasknet")
    tn = (f"; tasknet {100 * (1 - tasknet['test_accuracy']):.2f}% error = "
          f"{e_ag / max(1 - tasknet['test_accuracy'], 1e-9):.2f}x lower") if tasknet else ""
    return ("5c, Z=16: task-aware error <= 1/3 of task-agnostic", ratio >= 3.0,
            f"{100 * e_aw:.2f}% vs {100 * e_ag:.2f}% = {ratio:.2f}x lower (against f's own predictions: "
            f"{100 * d_aw:.2f}% vs {100 * d_ag:.2f}% = {d_ag / max(d_aw, 1e-9):.2f}x){tn}; f itself errs on "
            f"{100 * (1 - unc):.2f}%")


def z128_check(z128: list[dict], unc: float) -> tuple[str, bool, str]:
    """Every cut from 4c on within 1.5 points of uncompressed at Z = 128."""
    worst = min(z128, key=lambda r: r["test_accuracy"])
    ok = all(unc - r["test_accuracy"] <= 0.015 for r in z128) and {r["cut"] for r in z128} >= set(CUTS_4C_ON)
    detail = ", ".join(f"{r['cut']} {100 * r['test_accuracy']:.2f}%" for r in z128)
    missing = sorted(set(CUTS_4C_ON) - {r["cut"] for r in z128})
    return ("cuts 4c+ at Z=128 within 1.5 pt of uncompressed", ok,
            f"uncompressed {100 * unc:.2f}%; {detail}; worst {worst['cut']} "
            f"{100 * (unc - worst['test_accuracy']):+.2f} pt" + (f"; not run: {', '.join(missing)}" if missing else ""))


def check_targets(z128: list[dict], z16: list[dict]) -> list[tuple[str, bool, str]]:
    unc = (z128 or z16)[0]["uncompressed_test_accuracy"]
    return [ratio_check(z16, unc), *([z128_check(z128, unc)] if z128 else [])]


def export_checks(rep: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The exported 5c robot side: mapped ops, on-chip fit, int8 vs float accuracy, export time."""
    total, mapped = rep["ops_total"], rep["ops_on_edgetpu"]
    gap = rep["float_test_accuracy"] - rep["int8_test_accuracy"]
    secs = rep["export_seconds"]
    return [
        ("5c robot side (prefix + encoder): 100% of ops on the Edge TPU (emulated)", mapped == total,
         f"{mapped}/{total} ops mapped, {rep['robot_tflite_bytes']} B robot.tflite"),
        ("5c robot side fits the on-chip budget (emulated)", rep["off_chip_param_bytes"] == 0,
         f"{rep['on_chip_param_bytes']} B parameters on chip, {rep['off_chip_param_bytes']} B off chip, budget "
         f"{rep['on_chip_budget_bytes']} B"),
        ("5c deployed int8 accuracy within 1 pt of float", abs(gap) <= INT8_GAP_TARGET,
         f"int8 {100 * rep['int8_test_accuracy']:.2f}% vs float {100 * rep['float_test_accuracy']:.2f}% "
         f"({100 * -gap:+.2f} pt) on {rep['test_samples']} test images; message bytes equal "
         f"{100 * rep['message_agreement']['exact_fraction']:.1f}%"),
        ("5c export < 3 min", secs < EXPORT_SECONDS_TARGET, f"{secs:.0f} s"),
    ]


def _point(rows: list[dict], scheme: str) -> dict:
    return next(r for r in rows if r["scheme"] == scheme)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/terrain-targets")
    ap.add_argument("--recipe", default="terrain", help="terrain (Lite0, ImageNet start) or terrain-b0")
    ap.add_argument("--jobs", type=int, default=2, help="points trained at once (worker processes)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--z128-cuts", default=",".join(CUTS_4C_ON),
                    help="cuts of the Z = 128 sweep (default 4c..6d), or 'none' to skip it")
    ap.add_argument("--epochs", type=int, default=None, help="a reduced run: epochs per point")
    ap.add_argument("--baseline-epochs", type=int, default=None, help="a reduced run: task-agnostic epochs")
    ap.add_argument("--limit", type=int, default=None, help="a reduced run: first N training samples")
    ap.add_argument("--no-export", action="store_true", help="skip the 5c export")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from tasknet_edge.benchmarks.feature_probe import probe
    from tasknet_edge.export.runs_export import export_run

    from tasknet_edge.train.points import point_name, train_options
    from tasknet_edge.train.sweep import sweep

    z128_cuts = [] if args.z128_cuts.strip().lower() == "none" else [c.strip() for c in args.z128_cuts.split(",")
                                                                        if c.strip()]
    try:
        rec = get_recipe(args.recipe)
        opts = train_options(rec, progress=False, epochs=args.epochs, baseline_epochs=args.baseline_epochs,
                             limit=args.limit)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    reduced = [f"--{k.replace('_', '-')} {v}" for k, v in (("epochs", args.epochs),
               ("baseline_epochs", args.baseline_epochs), ("limit", args.limit)) if v is not None]
    out = Path(args.out)
    z16 = sweep(rec.name, ["tasknet", "task-aware", "task-agnostic"], [16], [1e-4], out / "5c-z16", cut="5c",
                opts=opts, jobs=args.jobs)
    checks = check_targets([], z16)
    # The reference that says whether the task-agnostic fit is converged and how much any codec can gain at 5c
    pr = probe(rec.name, "5c", [16], log=lambda *_: None)
    ref = pr["rows"][0]
    agnostic = _point(z16, "task-agnostic")
    probe_line = (f"PCA-16 keeps {100 * ref['variance_kept']:.1f}% of the variance, f on it "
                  f"{100 * ref['accuracy']:.2f}%, MSE/value {ref['mse_per_value']:.4f} (trained task-agnostic: "
                  f"{agnostic['recon_loss']:.4f}, {100 * agnostic['test_accuracy']:.2f}%)")
    export = None
    if not args.no_export:
        aware = _point(z16, "task-aware")
        run_dir = out / "5c-z16" / point_name("task-aware", 16, aware["lam"], "5c")
        export = export_run(run_dir, target="edgetpu", log=None)
        checks += export_checks(export)
    z128 = []
    if z128_cuts:
        z128 = [r for r in sweep(rec.name, ["task-aware"], [128], [0.0], out / "z128", cut=z128_cuts, opts=opts,
                                 jobs=args.jobs) if r["scheme"] == "task-aware"]
        checks.append(z128_check(z128, z16[0]["uncompressed_test_accuracy"]))
    print(table(z16 + z128))
    f_acc = z16[0]["uncompressed_test_accuracy"]
    print(f"\nterrain targets ({rec.name}: synthetic terrain, {pr['test_samples']} test images, int8 messages; "
          f"f {100 * f_acc:.2f}%{'; REDUCED: ' + ' '.join(reduced) if reduced else ''}):")
    for name, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    print(f"  reference, 5c Z=16 linear MSE-optimal code (feature_probe): {probe_line}")
    write_json(out / "targets.json", {"recipe": rec.name, "reduced": reduced,
                                      "checks": [{"target": n, "pass": ok, "measured": d} for n, ok, d in checks],
                                      "pca_reference_5c_z16": ref, "export_5c": export})
    argv_used = sys.argv[1:] if argv is None else argv
    label = f"terrain ({rec.name}, synthetic{', REDUCED ' + ' '.join(reduced) if reduced else ''})"
    record("terrain_targets", "python -m tasknet_edge.benchmarks.terrain_targets " + shlex.join(argv_used),
           [(f"{label}: {n}", f"{d} ({'pass' if ok else 'FAIL'})") for n, ok, d in checks]
           + [(f"{label}: 5c Z=16, PCA reference (feature_probe)", probe_line)], out_dir=args.figures)
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
