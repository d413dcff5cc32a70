"""The terrain targets of the split-computing issue, measured on the synthetic terrain recipe:

- at cut 5c with Z = 16 (where the paper reports it), task-aware error at most one third of the
  task-agnostic error (the paper: 3.87x lower);
- at every cut from 4c on (4c, 5a, 5b, 5c, 6a, 6b, 6c, 6d) with Z = 128, task-aware within 1.5 points of
  the uncompressed accuracy.

    python -m tasknet_edge.benchmarks.terrain_targets --out runs/terrain-targets [--jobs 2]

Two resumable sweeps with the recipe's training defaults (``<out>/z128`` and ``<out>/5c-z16``), so a rerun
only trains what is missing.  Needs the stored task net (``tasknet pretrain terrain``).  About 25 minutes
on two cores with ``--jobs 2``, most of it the early cuts (the suffix is most of the network there).
Errors are against the labels; the error against f's own predictions (``agreement_with_f``) is printed
too, since it isolates what compression costs from what f gets wrong anyway.
"""

from __future__ import annotations

import argparse
from pathlib import Path

CUTS_4C_ON = ["4c", "5a", "5b", "5c", "6a", "6b", "6c", "6d"]


def check_targets(z128: list[dict], z16: list[dict]) -> list[tuple[str, bool, str]]:
    unc = z128[0]["uncompressed_test_accuracy"]
    by16 = {r["scheme"]: r for r in z16}
    aware, agnostic = by16["task-aware"], by16["task-agnostic"]
    e_aw, e_ag = 1 - aware["test_accuracy"], 1 - agnostic["test_accuracy"]
    d_aw, d_ag = 1 - aware["agreement_with_f"], 1 - agnostic["agreement_with_f"]
    ratio = e_ag / max(e_aw, 1e-9)
    checks = [("5c, Z=16: task-aware error <= 1/3 of task-agnostic", ratio >= 3.0,
               f"{100 * e_aw:.2f}% vs {100 * e_ag:.2f}% = {ratio:.2f}x lower (against f's own predictions: "
               f"{100 * d_aw:.2f}% vs {100 * d_ag:.2f}% = {d_ag / max(d_aw, 1e-9):.2f}x); f itself errs on "
               f"{100 * (1 - unc):.2f}%")]
    worst = min(z128, key=lambda r: r["test_accuracy"])
    ok = all(unc - r["test_accuracy"] <= 0.015 for r in z128)
    detail = ", ".join(f"{r['cut']} {100 * r['test_accuracy']:.2f}%" for r in z128)
    checks.append(("cuts 4c+ at Z=128 within 1.5 pt of uncompressed", ok,
                   f"uncompressed {100 * unc:.2f}%; {detail}; worst {worst['cut']} "
                   f"{100 * (unc - worst['test_accuracy']):+.2f} pt"))
    return checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/terrain-targets")
    ap.add_argument("--jobs", type=int, default=2, help="points trained at once (worker processes)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from tasknet_edge.benchmarks.feature_probe import probe

    from tasknet_edge.artifacts import write_json
    from tasknet_edge.options import train_options
    from tasknet_edge.report import table
    from tasknet_edge.sweep import sweep

    opts = train_options("terrain", progress=False)
    out = Path(args.out)
    z128 = [r for r in sweep("terrain", ["task-aware"], [128], [0.0], out / "z128", cut=CUTS_4C_ON, opts=opts,
                             jobs=args.jobs) if r["scheme"] == "task-aware"]
    z16 = sweep("terrain", ["tasknet", "task-aware", "task-agnostic"], [16], [1e-4], out / "5c-z16", cut="5c",
                opts=opts, jobs=args.jobs)
    print(table(z128 + z16))
    checks = check_targets(z128, z16)
    print("\nterrain targets (synthetic terrain, 1,600 test images, int8 messages):")
    for name, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    # The reference that says whether the task-agnostic fit is converged and how much any codec can gain at 5c
    ref = probe("terrain", "5c", [16], log=lambda *_: None)["rows"][0]
    agnostic = next(r for r in z16 if r["scheme"] == "task-agnostic")
    print(f"  reference, 5c Z=16 linear MSE-optimal code (PCA, feature_probe): MSE/value {ref['mse_per_value']:.4f} "
          f"(trained task-agnostic: {agnostic['recon_loss']:.4f}), f on it {100 * ref['accuracy']:.2f}%")
    write_json(out / "targets.json", {"checks": [{"target": n, "pass": ok, "measured": d} for n, ok, d in checks],
                                      "pca_reference_5c_z16": ref})
    from tasknet_edge.figures import record

    record("terrain_targets", "python -m tasknet_edge.benchmarks.terrain_targets",
           [(f"terrain (synthetic): {n}", d) for n, _, d in checks]
           + [("terrain 5c Z=16, PCA reference (feature_probe)", f"f on it {100 * ref['accuracy']:.2f}%, MSE/value "
               f"{ref['mse_per_value']:.4f}")], out_dir=args.figures)
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
