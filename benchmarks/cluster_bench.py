"""The same 8-point MNIST sweep through the local process pool (``--jobs 2``), ``--cluster local:2`` and a
simulated two-node Dask cluster on this machine (``dask scheduler --host 127.0.0.1`` and two ``dask worker
--nthreads 1`` processes, each in its own working directory, receiving the sweep's inputs by hash):

- wall time of each, and whether the three gave bitwise-identical codecs (codec.pt sha256) and metrics;
- per-point engine overhead: the seconds from a point's start line to its codec.pt landing in ``--out``,
  minus the point's own training seconds (its ``train_seconds``), per point and as max / median over the
  points after each worker's first (whose overhead, the worker's start-up, is reported apart);
- a *model* (not a measurement) of the speed-up k workers would give, k = 2, 8, 32: the measured per-point
  times packed onto k slots longest-first in chain order, plus the measured median overhead per point.
- every socket the sweep's processes held, sampled while they ran, must be on 127.0.0.1.

    python -m tasknet_edge.benchmarks.cluster_bench --out runs/cluster-bench [--epochs 1]

Writes ``docs/figures/cluster_bench.json``.  Needs the stored MNIST task net (``tasknet demo`` or
``tasknet pretrain mnist``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psutil

SCHEMES = ["tasknet", "task-aware", "task-agnostic", "end-to-end"]
ZS = [1, 3]  # 4 schemes x 2 Z = 8 points, each chain two long
START_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 20.0


@dataclass
class SimulatedNodes:
    """A scheduler and its workers started as separate processes on 127.0.0.1."""

    address: str
    root: Path
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)

    @property
    def pids(self) -> list[int]:
        return [self.scheduler.pid, *(w.pid for w in self.workers)]


def _dask_cli() -> list[str]:
    exe = Path(sys.executable).parent / "dask"
    return [str(exe)] if exe.is_file() else [shutil.which("dask") or "dask"]


@contextlib.contextmanager
def simulated_nodes(root: Path, workers: int = 2, nanny: bool = True,
                    idle_timeout_s: int = 120) -> Iterator[SimulatedNodes]:
    """``dask scheduler`` and ``workers`` x ``dask worker --nthreads 1`` on 127.0.0.1, each in a working
    directory of its own under ``root`` (two "nodes" sharing nothing but the loopback network).  Workers
    stop by themselves 60 s after losing the scheduler, the scheduler after ``idle_timeout_s`` with no task;
    all are stopped (SIGTERM, then SIGKILL) when the block ends."""
    root.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    sched_file = root / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    procs: list[subprocess.Popen] = []

    def start(args: list[str], cwd: Path) -> subprocess.Popen:
        cwd.mkdir(parents=True, exist_ok=True)
        with open(cwd / "log.txt", "ab") as log:
            p = subprocess.Popen([*_dask_cli(), *args], cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
        procs.append(p)
        return p

    try:
        sched = start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                       # its HTTP routes (health, metrics) listen on 0.0.0.0:8787 even without a dashboard
                       "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                       str(sched_file), "--idle-timeout", str(idle_timeout_s)], root / "scheduler")
        address = _scheduler_address(sched_file, sched)
        sim = SimulatedNodes(address, root, sched)
        for k in range(workers):
            d = root / f"node{k}"
            sim.workers.append(start(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard",
                                      "--dashboard-address", "127.0.0.1:0",
                                      "--local-directory", str(d), "--death-timeout", "60",
                                      *([] if nanny else ["--no-nanny"])], d))
        from distributed import Client

        with Client(address, timeout=START_TIMEOUT_S) as c:
            c.wait_for_workers(workers, timeout=START_TIMEOUT_S)
        yield sim
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _scheduler_address(path: Path, sched: subprocess.Popen) -> str:
    """The address the scheduler writes to its ``--scheduler-file`` (which exists, empty, a moment before)."""
    deadline = time.time() + START_TIMEOUT_S
    while time.time() < deadline and sched.poll() is None:
        with contextlib.suppress(OSError, ValueError, KeyError):
            return json.loads(path.read_text())["address"]
        time.sleep(0.1)
    raise RuntimeError(f"the Dask scheduler wrote no address to {path} (exit code {sched.poll()}); see "
                       f"{path.parent / 'scheduler' / 'log.txt'}")


class SocketWatch:
    """Samples the inet sockets of some processes and all their descendants while a block runs; ``foreign``
    lists every one with an end off 127.0.0.1."""

    def __init__(self, pids: list[int], every_s: float = 0.25):
        self.pids, self.every_s = list(pids), every_s
        self.seen: set[tuple] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _procs(self) -> list[psutil.Process]:
        out = []
        for pid in self.pids:
            with contextlib.suppress(psutil.Error):
                p = psutil.Process(pid)
                out += [p, *p.children(recursive=True)]
        return out

    def sample(self) -> None:
        for p in self._procs():
            with contextlib.suppress(psutil.Error):
                for c in p.net_connections(kind="inet"):
                    self.seen.add((c.laddr[:2] if c.laddr else (), c.raddr[:2] if c.raddr else (), c.status))

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.sample()

    def __enter__(self) -> SocketWatch:
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def foreign(self) -> list[tuple]:
        return sorted(s for s in self.seen if any(a and a[0] not in ("127.0.0.1", "::ffff:127.0.0.1")
                                                  for a in s[:2]))


def _points(out: Path) -> dict[str, dict]:
    """codec.pt's sha256 and the evaluation metrics of each finished point (timings left out)."""
    from tasknet_edge.store.artifacts import sha256_file

    res = {}
    for d in sorted(p for p in out.iterdir() if (p / "metrics.json").is_file()):
        m = json.loads((d / "metrics.json").read_text())
        res[d.name] = {"codec_sha256": sha256_file(d / "codec.pt"), "test_accuracy": m.get("test_accuracy"),
                       "recon_loss": m.get("recon_loss"), "history": m.get("history"),
                       "train_seconds": m["train_seconds"], "codec_written": (d / "codec.pt").stat().st_mtime}
    return res


def run_mode(mode: str, out: Path, home: Path, opts, nodes_root: Path) -> dict:
    """One sweep of the 8 points through ``mode`` (pool, local:2, two-node), timed, its sockets watched."""
    from tasknet_edge.train.cluster import ClusterOptions
    from tasknet_edge.train.sweep import sweep

    started: dict[str, float] = {}
    where: dict[str, str] = {}

    def log(line: str) -> None:
        if line.startswith("[") and " started" in line:
            started[line.split("] ", 1)[1].split()[0]] = time.time()
        if line.startswith("  -> [") and ", on " in line:
            where[line.split("] ", 1)[1].split(":")[0]] = line.rsplit(", on ", 1)[1]
        print(f"  {mode}: {line.strip()}", flush=True)

    shutil.rmtree(out, ignore_errors=True)
    with contextlib.ExitStack() as stack:
        pids = [os.getpid()]
        t_up = time.time()
        if mode == "two-node":
            sim = stack.enter_context(simulated_nodes(nodes_root))
            pids += sim.pids
            cluster = ClusterOptions(sim.address)
        else:
            cluster = ClusterOptions("local:2") if mode == "local:2" else None
        up_seconds = time.time() - t_up
        watch = stack.enter_context(SocketWatch(pids))
        t0 = time.time()
        sweep("mnist", SCHEMES, ZS, [0.01], out, opts=opts, home=home, jobs=2, log=log, cluster=cluster)
        wall = time.time() - t0
    pts = _points(out)
    overhead = {n: p["codec_written"] - started[n] - p["train_seconds"] for n, p in pts.items()}
    # the first point of each of the two workers also pays the worker's start-up (torch's import, the data
    # and the context): once per worker, not per point, so it is reported apart
    first = sorted(started, key=started.get)[:2]
    steady = [v for n, v in overhead.items() if n not in first]
    return {"mode": mode, "wall_seconds": round(wall, 2), "nodes_start_seconds": round(up_seconds, 2)
            if mode == "two-node" else None, "points": pts, "worker": where,
            "overhead_seconds": {n: round(v, 3) for n, v in overhead.items()},
            "worker_first_points": first,
            "worker_startup_seconds": [round(overhead[n], 2) for n in first],
            "overhead_max_seconds": round(max(steady), 3),
            "overhead_median_seconds": round(statistics.median(steady), 3),
            "sockets_seen": len(watch.seen), "sockets_off_loopback": [list(map(list, s[:2])) for s in watch.foreign]}


def speedup_model(seconds: dict[str, float], overhead: float, ks=(2, 8, 32)) -> dict:
    """A model, not a measurement: the measured per-point seconds (+ the measured median engine overhead
    each) packed onto k worker slots longest-first, (a) chains serial (a larger Z after its smaller one),
    (b) points independent (every larger Z started speculatively and accepted: the best case)."""
    def makespan(jobs: list[float], k: int) -> float:
        slots = [0.0] * k
        for t in sorted(jobs, reverse=True):
            slots[slots.index(min(slots))] += t
        return max(slots)

    cost = {n: t + overhead for n, t in seconds.items()}
    chains: dict[str, float] = {}
    for n, t in cost.items():
        chains[n.split("_z")[0]] = chains.get(n.split("_z")[0], 0.0) + t
    serial = sum(cost.values())
    return {"serial_seconds": round(serial, 1), **{
        f"k={k}": {"chains_serial": round(serial / makespan(list(chains.values()), k), 2),
                   "points_independent": round(serial / makespan(list(cost.values()), k), 2)} for k in ks}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/cluster-bench")
    ap.add_argument("--epochs", type=int, default=1, help="epochs per point (the recipe's 5 take ~5x longer)")
    ap.add_argument("--limit", type=int, default=4000, help="training samples (MNIST has 50,000)")
    ap.add_argument("--test-limit", type=int, default=2000, help="test samples scored per point (MNIST has 10,000)")
    ap.add_argument("--modes", default="pool,local:2,two-node")
    ap.add_argument("--record-dir", default=None, help="default: docs/figures")
    args = ap.parse_args(argv)
    # a SIGTERM (timeout, a batch system) unwinds like Ctrl-C, so the simulated nodes are stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    import torch

    from tasknet_edge.bench.figures import record
    from tasknet_edge.models.store import shipped_task_model, tasknet_home
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.points import train_options

    torch.set_num_threads(1)
    home = tasknet_home()
    shipped_task_model(get_recipe("mnist"), home=home, log=lambda *_: None)
    # the recipe's training settings but fewer epochs and samples; no restarts: every mode trains each point once
    opts = train_options("mnist", epochs=args.epochs, limit=args.limit, test_limit=args.test_limit, max_restarts=0,
                         progress=False)
    out = Path(args.out)
    load_before = os.getloadavg()
    runs = [run_mode(m, out / m.replace(":", ""), home, opts, out / "nodes") for m in args.modes.split(",")]
    load_after = os.getloadavg()
    ref = {n: p["codec_sha256"] for n, p in runs[0]["points"].items()}
    median_overhead = max(r["overhead_median_seconds"] for r in runs)
    seconds = {n: p["train_seconds"] for n, p in runs[0]["points"].items()}
    point_median = statistics.median(seconds.values())
    budget = max(2.0, 0.05 * point_median)
    model = speedup_model(seconds, median_overhead)
    detail = {
        "sweep": {"recipe": "mnist", "schemes": SCHEMES, "z": ZS, "lam": [0.01], "epochs": args.epochs,
                  "train_samples": args.limit, "test_samples": args.test_limit, "points": len(seconds),
                  "note": "fewer epochs and samples than the recipe's, to fit a shared 2-core machine: the codecs are not "
                          "trained to a useful accuracy at this budget (most at chance); this measures the engine, not the codecs"},
        "load_before": [round(x, 2) for x in load_before], "load_after": [round(x, 2) for x in load_after],
        "runs": runs,
        "identical_codecs": all({n: p["codec_sha256"] for n, p in r["points"].items()} == ref for r in runs),
        "overhead_budget_seconds": round(budget, 2),
        "overhead_within_budget": all(r["overhead_max_seconds"] <= budget for r in runs),
        "speedup_model": {"note": "a model from the measured per-point seconds of the first run (+ the largest "
                                  "median engine overhead per point), not a measurement",
                          "overhead_per_point_seconds": median_overhead, **model},
    }
    what = f"8-point MNIST sweep ({args.epochs} epoch(s), {args.limit} training samples)"
    rows = [(f"{what}, {r['mode']}: wall time", f"{r['wall_seconds']:.0f} s; engine overhead per point median "
             f"{r['overhead_median_seconds']:.2f} s, max {r['overhead_max_seconds']:.2f} s (budget {budget:.1f} s), "
             f"each worker's first point also {' / '.join(f'{x:.0f}' for x in r['worker_startup_seconds'])} s of "
             f"start-up; "
             f"{len(r['sockets_off_loopback'])} sockets off 127.0.0.1") for r in runs]
    rows.append((f"{what}: codecs identical across {', '.join(r['mode'] for r in runs)}",
                 "yes (codec.pt sha256)" if detail["identical_codecs"] else "NO"))
    rows.append(("speed-up of k workers on that sweep (a MODEL from measured per-point times, not measured)",
                 "; ".join(f"k={k}: {model[f'k={k}']['chains_serial']}x chains serial, "
                           f"{model[f'k={k}']['points_independent']}x points independent" for k in (2, 8, 32))))
    command = "python -m tasknet_edge.benchmarks.cluster_bench " + " ".join(sys.argv[1:] if argv is None else argv)
    path = record("cluster_bench", command.strip(), rows, out_dir=args.record_dir, extra=detail)
    for r in runs:
        print(f"{r['mode']:>9}: wall {r['wall_seconds']:.1f} s, overhead per point median "
              f"{r['overhead_median_seconds']:.2f} s max {r['overhead_max_seconds']:.2f} s, "
              f"{len(r['sockets_off_loopback'])} socket(s) off 127.0.0.1")
    print(f"identical codecs: {detail['identical_codecs']}; overhead within {budget:.1f} s: "
          f"{detail['overhead_within_budget']}; speed-up model: {model}")
    print(f"record: {path}")
    return 0 if detail["identical_codecs"] and detail["overhead_within_budget"] else 1


if __name__ == "__main__":
    sys.exit(main())
