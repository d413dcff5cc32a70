"""Crash safety: ``kill -9`` a ``--jobs 2`` sweep and an export at random moments, rerun, and compare.

    python -m tasknet_edge.benchmarks.crash_safety [--home /tmp/wt16home] [--sweep-kills 3] [--export-kills 2]
        [--seed 0] [--work /tmp/crash-safety] [--json runs/bench/crash_safety.json]

Checks, and counts: worker processes still alive 3 s after their sweep's parent was killed (orphans);
scratch left after the rerun (``.*.tmp`` under the outputs, anything in the private TMPDIR); points
whose codec.pt hash and metrics differ from an uninterrupted sweep's, and exports whose robot.tflite
differs from an uninterrupted export's; a second sweep into a directory a first one is writing to
must be refused with one line.  Tiny runs of the mnist recipe (``--limit 600``): minutes, not hours.
``--home`` must hold a task model (``tasknet pretrain mnist --limit 3000 --epochs 3``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

SWEEP = ["train", "mnist", "--scheme", "tasknet,task-agnostic", "--z", "2,4", "--epochs", "2", "--limit", "600",
         "--test-limit", "200", "--no-progress", "--jobs", "2"]
TIMING_KEYS = {"train_seconds", "peak_rss_mib", "sweep_seconds", "history"}  # differ between identical runs


def tasknet(*args: str) -> list[str]:
    return [sys.executable, "-m", "tasknet_edge.cli.main", *args]


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc: no psutil needed)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
                parents[int(d.name)] = int(fields[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


TORCH_OWN = "torchinductor_"  # torch creates its compile cache in TMPDIR at import: a cache, not our scratch


def leftovers(*dirs: Path) -> list[str]:
    """Scratch that should not outlive its process: ``.*.tmp`` under the outputs, anything in TMPDIR."""
    found = []
    for d in dirs:
        if d.name == "tmp":
            found += [str(p) for p in d.iterdir() if not p.name.startswith(TORCH_OWN)] if d.exists() else []
        elif d.exists():
            found += [str(p) for p in d.rglob(".*.tmp")]
    return found


def sweep_result(out: Path) -> dict[str, Any]:
    """What must be identical: each point's codec.pt hash and its metrics without timings."""
    res = {}
    for m in sorted(out.glob("*/metrics.json")):
        d = json.loads(m.read_text())
        res[m.parent.name] = {k: v for k, v in d.items() if k not in TIMING_KEYS}
    return res


def run(args: list[str], env: dict[str, str], timeout: float = 1800) -> subprocess.CompletedProcess:
    return subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout)


def kill_at_random(args: list[str], env: dict[str, str], at: float) -> dict[str, Any]:
    """Start ``args``, SIGKILL its process (the parent only) after ``at`` s; report the children left alive."""
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    kids: set[int] = set()
    while time.time() - t0 < at and proc.poll() is None:
        kids |= descendants(proc.pid)
        time.sleep(0.2)
    finished_first = proc.poll() is not None
    if not finished_first:
        kids |= descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(3.0)
    orphans = sorted(k for k in kids if alive(k))
    for k in orphans:  # never leave them running beside the rerun (or after this script)
        try:
            os.kill(k, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return {"killed_after_s": round(at, 2), "finished_before_kill": finished_first, "children_seen": len(kids),
            "orphans": len(orphans)}


def _sweep_trials(n: int, work: Path, tmp: Path, env: dict[str, str], rng: random.Random, t_ref: float,
                  want: dict) -> list[dict[str, Any]]:
    """Sweeps killed at random moments, each rerun into the same --out and compared with the reference."""
    trials = []
    for i in range(n):
        out = work / f"sweep{i}"
        k = kill_at_random(tasknet(*SWEEP, "--out", str(out)), env, rng.uniform(0.15, 0.9) * t_ref)
        left_after_kill = leftovers(out, tmp)
        rr = run(tasknet(*SWEEP, "--out", str(out)), env)
        got = sweep_result(out)
        trial = {**k, "rerun_exit": rr.returncode, "scratch_after_kill": len(left_after_kill),
                 "scratch_after_rerun": leftovers(out, tmp), "identical": got == want,
                 "differing_points": sorted(p for p in set(want) | set(got) if want.get(p) != got.get(p))}
        trials.append(trial)
        print(f"sweep kill {i + 1}: at {k['killed_after_s']:.1f} s, orphans {k['orphans']}, rerun exit "
              f"{rr.returncode}, identical {trial['identical']}, scratch left {len(trial['scratch_after_rerun'])}")
    return trials


def _concurrent(work: Path, env: dict[str, str], t_ref: float, want: dict) -> dict[str, Any]:
    """Two sweeps into one directory: the second is refused with one line while the first trains."""
    out = work / "concurrent"
    first = subprocess.Popen(tasknet(*SWEEP, "--out", str(out)), env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    deadline = time.time() + t_ref
    while time.time() < deadline and not list(out.glob("*/manifest.json")):
        time.sleep(0.3)
    second = run(tasknet(*SWEEP, "--out", str(out)), env)
    err = [ln for ln in second.stderr.splitlines() if ln.strip()]
    first.wait()
    print(f"concurrent sweep: second exit {second.returncode}: {err[-1] if err else ''}")
    return {"second_exit": second.returncode, "second_stderr": err,
            "refused_with_one_line": second.returncode == 2 and len(err) == 1 and "another sweep" in err[0],
            "first_exit": first.returncode, "first_identical": sweep_result(out) == want}


def _export_trials(n: int, run_dir: Path, work: Path, tmp: Path, env: dict[str, str], rng: random.Random,
                   report: dict[str, Any]) -> list[dict[str, Any]]:
    """An export uninterrupted, then killed at random moments and rerun into the same --out."""
    t1 = time.time()
    e_ref = work / "export_ref"
    r = run(tasknet("export", str(run_dir), "--out", str(e_ref), "--limit", "200"), env)
    t_exp = time.time() - t1
    report["reference_export_seconds"] = round(t_exp, 1)
    report["reference_export_exit"] = r.returncode
    ref_model = (e_ref / "robot.tflite").read_bytes() if r.returncode == 0 else b""
    exports = []
    for i in range(n):
        e_out = work / f"export{i}"
        k = kill_at_random(tasknet("export", str(run_dir), "--out", str(e_out), "--limit", "200"), env,
                           rng.uniform(0.2, 0.9) * t_exp)
        left_after_kill = [str(p) for p in work.glob(f".{e_out.name}.*.tmp")] + leftovers(tmp)
        rr = run(tasknet("export", str(run_dir), "--out", str(e_out), "--limit", "200"), env)
        left = [str(p) for p in work.glob(f".{e_out.name}.*.tmp")] + leftovers(tmp)
        same = rr.returncode == 0 and (e_out / "robot.tflite").read_bytes() == ref_model
        exports.append({**k, "scratch_after_kill": len(left_after_kill), "rerun_exit": rr.returncode,
                        "scratch_after_rerun": left, "robot_tflite_identical": same})
        print(f"export kill {i + 1}: at {k['killed_after_s']:.1f} s, scratch after kill {len(left_after_kill)}, "
              f"after rerun {len(left)}, identical robot.tflite {same}")
    return exports


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--home", default=os.environ.get("TASKNET_HOME", "/tmp/wt16home"))
    ap.add_argument("--work", default="/tmp/crash-safety")
    ap.add_argument("--sweep-kills", type=int, default=3)
    ap.add_argument("--export-kills", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="runs/bench/crash_safety.json")
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    work = Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    tmp = work / "tmp"
    tmp.mkdir(parents=True)
    env = {**os.environ, "TASKNET_HOME": a.home, "TMPDIR": str(tmp), "PYTHONUNBUFFERED": "1"}
    report: dict[str, Any] = {"command": SWEEP, "home": a.home, "seed": a.seed}

    t0 = time.time()
    ref = work / "reference"
    r = run(tasknet(*SWEEP, "--out", str(ref)), env)
    if r.returncode != 0:
        print(r.stderr[-2000:], file=sys.stderr)
        return 1
    t_ref = time.time() - t0
    want = sweep_result(ref)
    report["reference_sweep_seconds"] = round(t_ref, 1)
    print(f"reference sweep: {len(want)} points in {t_ref:.0f} s")
    trials = report["sweep_trials"] = _sweep_trials(a.sweep_kills, work, tmp, env, rng, t_ref, want)
    report["concurrent"] = _concurrent(work, env, t_ref, want)
    exports = report["export_trials"] = _export_trials(a.export_kills, ref / "tasknet_z4_lam0.01", work, tmp, env,
                                                       rng, report)
    report["counts"] = c = {
        "sweep_kills": len(trials), "export_kills": len(exports),
        "orphans": sum(t["orphans"] for t in trials + exports),
        "scratch_left_after_rerun": sum(len(t["scratch_after_rerun"]) for t in trials + exports),
        "sweeps_identical": sum(t["identical"] for t in trials),
        "exports_identical": sum(t["robot_tflite_identical"] for t in exports),
        "concurrent_refused": int(report["concurrent"]["refused_with_one_line"]),
    }
    report["total_seconds"] = round(time.time() - t0, 1)
    print(json.dumps(c))
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(report, allow_nan=False, indent=1) + "\n")
    print(f"wrote {a.json}")
    ok = (c["orphans"] == 0 and c["scratch_left_after_rerun"] == 0 and c["sweeps_identical"] == len(trials)
          and c["exports_identical"] == len(exports) and c["concurrent_refused"] == 1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
