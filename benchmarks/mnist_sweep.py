"""The MNIST targets of the training core, measured on the real data:

- ``tasknet`` (lambda = 0.01) at Z = 3 with 3-byte messages within 1.0 point of the uncompressed accuracy,
  and ``task-agnostic`` at Z = 32 falling short of that (the paper's 10x);
- the full sweep, Z in {1,2,3,4,8,16,32} x four schemes (+ the uncompressed reference), in <= 30 minutes;
- peak memory under 4 GiB;
- no collapsed point: ``tasknet`` never drops by more than 0.5 points as Z grows, and Z = 1 reaches >= 95%.

    python -m tasknet_edge.benchmarks.mnist_sweep --out runs/mnist-sweep [--jobs 2]

Trains with the recipe's defaults (5 epochs, task-loss temperature 4, no warm-up), two points at a time
(``--jobs 2``: one worker process per core, one torch thread each).

Resumable like any sweep (finished points are skipped; the time then counts only the new ones).
Needs the stored task net: ``tasknet pretrain mnist``.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

from tasknet_edge.bench.figures import record
from tasknet_edge.bench.report import table

SCHEMES = ["tasknet", "task-aware", "task-agnostic", "end-to-end", "uncompressed"]
ZS = [1, 2, 3, 4, 8, 16, 32]


def check_targets(results: list[dict], sweep_seconds: float, peak_mib: float,
                  reused: int = 0) -> list[tuple[str, bool, str]]:
    by = {(r["scheme"], r.get("z")): r for r in results}
    unc = by[("uncompressed", None)]["test_accuracy"]
    checks = []
    t3 = by[("tasknet", 3)]["test_accuracy"]
    checks.append(("tasknet Z=3 within 1.0 pt of uncompressed", unc - t3 <= 0.010,
                   f"{100 * t3:.2f}% vs {100 * unc:.2f}% ({100 * (unc - t3):+.2f} pt)"))
    a32 = by[("task-agnostic", 32)]["test_accuracy"]
    checks.append(("task-agnostic Z=32 falls short of that", unc - a32 > 0.010,
                   f"{100 * a32:.2f}% ({100 * (unc - a32):+.2f} pt below uncompressed)"))
    tn = [by[("tasknet", z)]["test_accuracy"] for z in ZS]
    worst = max((max(tn[:i]) - tn[i] for i in range(1, len(tn))), default=0.0)
    checks.append(("tasknet never drops > 0.5 pt as Z grows", worst <= 0.005, f"largest drop {100 * worst:.2f} pt"))
    checks.append(("tasknet Z=1 (one byte) >= 95%", tn[0] >= 0.95, f"{100 * tn[0]:.2f}%"))
    if reused:
        checks.append(("full sweep <= 30 min", False, f"not measured: a resumed run ({reused} finished points "
                       f"reused, the rest trained in {sweep_seconds / 60:.1f} min)"))
    else:
        checks.append(("full sweep <= 30 min", sweep_seconds <= 1800, f"{sweep_seconds / 60:.1f} min"))
    checks.append(("peak memory < 4 GiB", peak_mib < 4096, f"{peak_mib:.0f} MiB"))
    return checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/mnist-sweep")
    ap.add_argument("--epochs", type=int, default=None, help="default: the recipe's")
    ap.add_argument("--lam", type=float, default=0.01)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2, help="points trained at once (worker processes)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)

    from tasknet_edge.train.hardware import peak_rss_mib
    from tasknet_edge.train.points import train_options
    from tasknet_edge.train.sweep import sweep

    t0 = time.time()
    results = sweep("mnist", SCHEMES, ZS, [args.lam], args.out, jobs=args.jobs,
                    opts=train_options("mnist", epochs=args.epochs, progress=False))
    seconds = time.time() - t0
    # A resumed sweep reuses finished points: its time is not the full sweep's, and is recorded as such
    from tasknet_edge.train.points import point_name

    trained = [r for r in results if r.get("z") is not None]
    reused = [r for r in trained if (Path(args.out) / point_name(r["scheme"], r["z"], r["lam"], r.get("cut"))
                                     / "metrics.json").stat().st_mtime < t0]
    # every process of the sweep at its peak at once: an upper bound on the sweep's resident memory
    workers = args.jobs if args.jobs > 1 else 0
    peak = peak_rss_mib() + workers * resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(table(results))
    checks = check_targets(results, seconds, peak, reused=len(reused))
    print("\nMNIST targets (Z-byte messages, test split):")
    for name, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    recovered = [(r["scheme"], r["z"], r.get("restart_reasons")) for r in results if r.get("restarts")]
    print(f"  restarted points: {recovered or 'none'}")
    Path(args.out, "targets.json").write_text(json.dumps(
        {"sweep_seconds": seconds, "peak_rss_mib": peak, "restarted": recovered,
         "checks": [{"target": n, "pass": ok, "measured": d} for n, ok, d in checks]}, indent=2))
    by = {(r["scheme"], r.get("z")): r["test_accuracy"] for r in results}
    kind3 = next(r.get("message") for r in results if r["scheme"] == "tasknet" and r.get("z") == 3)
    pct = lambda a: f"{100 * a:.2f}%"  # noqa: E731
    record("mnist_sweep", f"python -m tasknet_edge.benchmarks.mnist_sweep --out {args.out} --jobs {args.jobs}", [
        (f"MNIST tasknet Z=3 (lambda {args.lam:g}), 3 {kind3} bytes", f"{pct(by[('tasknet', 3)])} (uncompressed "
         f"{pct(by[('uncompressed', None)])})"),
        ("MNIST tasknet Z=1 (one categorical byte) / Z=2", f"{pct(by[('tasknet', 1)])} / {pct(by[('tasknet', 2)])}"),
        ("MNIST task-aware Z=3", pct(by[("task-aware", 3)])),
        ("MNIST task-agnostic VAE Z=8 / 16 / 32", " / ".join(pct(by[("task-agnostic", z)]) for z in (8, 16, 32))),
        ("MNIST end-to-end Z=3", pct(by[("end-to-end", 3)])),
        (f"full MNIST sweep, {len(results)} points, --jobs {args.jobs}",
         f"{seconds / 60:.1f} min, peak {peak / 1024:.1f} GiB" if not reused else
         f"not measured: resumed ({len(reused)} of {len(trained)} points reused; {len(trained) - len(reused)} "
         f"trained in {seconds / 60:.1f} min), peak {peak / 1024:.1f} GiB"),
        ("MNIST targets met", f"{sum(ok for _, ok, _ in checks)} of {len(checks)}"),
    ], out_dir=args.figures)
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
