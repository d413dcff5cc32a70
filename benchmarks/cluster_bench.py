"""The same 8-point MNIST sweep through the local process pool (``--jobs 2``), ``--cluster local:2`` and a
simulated two-node Dask cluster on this machine (``dask scheduler --host 127.0.0.1`` and two ``dask worker
--nthreads 1`` processes, each in its own working directory, receiving the sweep's inputs by hash):

- wall time of each, and whether the three gave bitwise-identical codecs (codec.pt sha256) and metrics;
- per-point engine overhead: the seconds from a point's start line to its codec.pt landing in ``--out``,
  minus the point's own training seconds (its ``train_seconds``), per point and as max / median;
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
def simulated_nodes(root: Path, workers: int = 2, nanny: bool = True) -> Iterator[SimulatedNodes]:
    """``dask scheduler`` and ``workers`` x ``dask worker --nthreads 1`` on 127.0.0.1, each in a working
    directory of its own under ``root`` (two "nodes" sharing nothing but the loopback network).  Workers
    stop by themselves 60 s after losing the scheduler, the scheduler after 10 idle minutes; all are
    stopped (SIGTERM, then SIGKILL) when the block ends."""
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
                       str(sched_file), "--idle-timeout", "600"], root / "scheduler")
        deadline = time.time() + START_TIMEOUT_S
        while not sched_file.is_file() and time.time() < deadline and sched.poll() is None:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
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
