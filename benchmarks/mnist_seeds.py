"""The MNIST small-Z targets judged over seeds: each seed a fresh pre-trained task net f as well as a fresh
codec, from its own fresh ``TASKNET_HOME``, so one lucky f or codec cannot carry the figure.

- ``tasknet`` (lambda 0.01) Z = 3: worst seed within 1.0 pt of its own f's uncompressed accuracy (goal: mean
  within 0.5 pt);
- ``tasknet`` Z = 1 (one categorical byte): worst seed within 1.5 pt (goal: 1.0 pt).

    python -m tasknet_edge.benchmarks.mnist_seeds --out runs/mnist-seeds [--seeds 0,1,2] [--jobs 2]

Each seed k runs the commands a user types, with ``TASKNET_HOME=OUT/home-seedk``: ``tasknet pretrain mnist
--seed k``, then ``tasknet train mnist --scheme tasknet --z 1,3 --lam 0.01 --seed k`` (the recipe's defaults,
so the same restart rules as any user's run; Z = 3 refines the sweep's Z = 1 byte).  ``--jobs`` commands run at once (one
torch thread each), the pre-trainings first.  Resumable: a stored f and finished points are reused (the
commands themselves skip them).  Logs: OUT/seedk/*.log.  Writes OUT/seeds.json and records the figures
in docs/figures/mnist_seeds.json.  Accuracies are of the int8-message pipeline in PyTorch (float32), on the
test split; nothing is selected on it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tasknet_edge.bench.figures import record
from tasknet_edge.errors import UserError
from tasknet_edge.store.records import read_metrics
from tasknet_edge.train.options import check_seed

ZS = (3, 1)
LIMITS_PT = {3: 1.0, 1: 1.5}  # worst seed
GOALS_PT = {3: ("mean", 0.5), 1: ("worst", 1.0)}


@dataclass
class Task:
    """One command of one seed; ``after`` names the task it needs finished first."""

    name: str
    seed: int
    argv: list[str]
    priority: int
    after: str | None = None
    log: Path = field(default=Path())
    seconds: float | None = None
    rc: int | None = None


def plan(out: Path, seeds: list[int], lam: float) -> list[Task]:
    tasks = []
    for k in seeds:
        d = out / f"seed{k}"
        tasks.append(Task(f"pretrain-seed{k}", k, ["pretrain", "mnist", "--seed", str(k), "--no-progress"], 3,
                          log=d / "pretrain.log"))
        tasks.append(Task(f"sweep-seed{k}", k, ["train", "mnist", "--scheme", "tasknet", "--z",
                                                ",".join(map(str, sorted(ZS))), "--lam", f"{lam:g}", "--seed", str(k),
                                                "--out", str(d / "sweep"), "--no-progress"],
                          1, after=f"pretrain-seed{k}", log=d / "sweep.log"))
    return tasks


def run_tasks(tasks: list[Task], out: Path, jobs: int, poll_s: float = 2.0) -> None:
    """Run the commands, ``jobs`` at once, each after the one it needs; a failed one skips its dependents.
    Bounded: every loop turn starts or finishes a command, or waits on a running one; when none runs and
    none can start, the rest are skipped."""
    pending = sorted(tasks, key=lambda t: (-t.priority, t.seed))
    running: dict[str, tuple[Task, subprocess.Popen, float]] = {}
    done: dict[str, Task] = {}
    while pending or running:
        for t in [t for t in pending if t.after is not None and t.after in done and done[t.after].rc != 0]:
            t.rc = -1  # its prerequisite failed: not run
            done[t.name] = t
            pending.remove(t)
        ready = [t for t in pending if t.after is None or (t.after in done and done[t.after].rc == 0)]
        while ready and len(running) < jobs:
            t = ready.pop(0)
            pending.remove(t)
            t.log.parent.mkdir(parents=True, exist_ok=True)
            env = {**os.environ, "TASKNET_HOME": str(out / f"home-seed{t.seed}"), "OMP_NUM_THREADS": "1",
                   "PYTHONUNBUFFERED": "1"}
            with open(t.log, "w") as log:
                proc = subprocess.Popen([sys.executable, "-m", "tasknet_edge.cli.main", *t.argv], env=env,
                                        stdout=log, stderr=subprocess.STDOUT)
            running[t.name] = (t, proc, time.time())
            print(f"  started {t.name}: tasknet {' '.join(t.argv)}  (log {t.log})", flush=True)
        if not running:
            for t in pending:  # nothing runs and nothing can start: what they wait on is not among the tasks
                t.rc = -1
                done[t.name] = t
            break
        time.sleep(poll_s)
        for name, (t, proc, t0) in list(running.items()):
            if proc.poll() is not None:
                t.rc, t.seconds = proc.returncode, time.time() - t0
                done[name] = t
                del running[name]
                print(f"  {'finished' if t.rc == 0 else f'FAILED (exit {t.rc})'} {name} in {t.seconds / 60:.1f} min",
                      flush=True)


def collect(out: Path, seeds: list[int], lam: float) -> list[dict]:
    """Per seed: f's test accuracy (the run's own uncompressed reference) and each Z's test accuracy."""
    from tasknet_edge.train.points import point_name

    rows = []
    for k in seeds:
        row: dict = {"seed": k}
        for z in ZS:
            path = out / f"seed{k}" / "sweep" / point_name("tasknet", z, lam, None) / "metrics.json"
            if not path.is_file():
                row[f"z{z}"] = None
                continue
            m = read_metrics(path)
            row["uncompressed"] = m["uncompressed_test_accuracy"]
            row[f"z{z}"] = m["test_accuracy"]
            row[f"z{z}_message"] = m.get("message")
            row[f"z{z}_restarts"] = m.get("restarts", 0)
        rows.append(row)
    return rows


def check_targets(rows: list[dict]) -> list[tuple[str, bool, str]]:
    checks = []
    for z in ZS:
        gaps = [100 * (r["uncompressed"] - r[f"z{z}"]) for r in rows if r.get(f"z{z}") is not None]
        if len(gaps) < len(rows):
            checks.append((f"tasknet Z={z}: every seed measured", False, f"{len(gaps)} of {len(rows)} seeds"))
            continue
        worst, mean = max(gaps), sum(gaps) / len(gaps)
        detail = f"gaps {', '.join(f'{g:+.2f}' for g in gaps)} pt (mean {mean:+.2f}, worst {worst:+.2f})"
        checks.append((f"tasknet Z={z}: worst of {len(gaps)} seeds within {LIMITS_PT[z]:g} pt", worst <= LIMITS_PT[z],
                       detail))
        how, limit = GOALS_PT[z]
        value = mean if how == "mean" else worst
        checks.append((f"goal: tasknet Z={z} {how} within {limit:g} pt", value <= limit, f"{how} {value:+.2f} pt"))
    return checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/mnist-seeds")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds, each with a fresh f and codec")
    ap.add_argument("--lam", type=float, default=0.01)
    ap.add_argument("--jobs", type=int, default=2, help="commands run at once (one torch thread each)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    try:
        seeds = [check_seed(int(s)) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds takes comma-separated integers, got {args.seeds!r}")
    except UserError as e:
        ap.error(str(e))
    if len(set(seeds)) != len(seeds) or not seeds:
        ap.error(f"--seeds must name distinct seeds, got {args.seeds!r}")
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    tasks = plan(out, seeds, args.lam)
    t0 = time.time()
    run_tasks(tasks, out, args.jobs)
    seconds = time.time() - t0
    rows = collect(out, seeds, args.lam)
    checks = check_targets(rows)
    pct = lambda a: "-" if a is None else f"{100 * a:.2f}%"  # noqa: E731
    print("\n| seed | f (uncompressed) | tasknet Z=3 | tasknet Z=1 |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {pct(r.get('uncompressed'))} | {pct(r.get('z3'))} | {pct(r.get('z1'))} |")
    print("\nMNIST targets over seeds (test split):")
    for name, ok, detail in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    failed = [t.name for t in tasks if t.rc not in (0, None)]
    if failed:
        print(f"  commands that failed or were skipped: {', '.join(failed)} (see their logs in {out})")
    tmp = out / "seeds.json.tmp"
    tmp.write_text(json.dumps({"seeds": rows, "seconds": seconds, "failed": failed,
                               "tasks": [{"name": t.name, "argv": t.argv, "rc": t.rc, "seconds": t.seconds}
                                         for t in tasks],
                               "checks": [{"target": n, "pass": ok, "measured": d} for n, ok, d in checks]},
                              allow_nan=False, indent=2))
    tmp.replace(out / "seeds.json")
    measured = [r for r in rows if r.get("z3") is not None and r.get("z1") is not None]
    record("mnist_seeds", "python -m tasknet_edge.benchmarks.mnist_seeds", [
        (f"MNIST over {len(seeds)} seeds (fresh f + codec each): f test accuracy",
         " / ".join(pct(r.get("uncompressed")) for r in rows)),
        ("MNIST tasknet Z=3 per seed", " / ".join(pct(r.get("z3")) for r in rows)),
        ("MNIST tasknet Z=1 (one byte) per seed", " / ".join(pct(r.get("z1")) for r in rows)),
        *[(f"MNIST {n}", f"{d} ({'pass' if ok else 'FAIL'})") for n, ok, d in checks],
        ("MNIST seed targets met", f"{sum(ok for _, ok, _ in checks)} of {len(checks)} "
                                   f"({len(measured)} of {len(rows)} seeds complete)"),
    ], out_dir=args.figures)
    return 0 if all(ok for _, ok, _ in checks) and not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
