"""Sweeps on a Dask cluster (``--cluster``): the same points, bit for bit, as the local process pool, through
``local:2`` and a simulated two-node cluster (its own scheduler and workers on 127.0.0.1, started and stopped
here); a worker killed mid-point, the scheduler lost and Ctrl-C; every socket on 127.0.0.1."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
from click.testing import CliRunner
from distributed.comm.core import CommClosedError
from tasknet_edge.benchmarks.cluster_bench import SimulatedNodes, SocketWatch, simulated_nodes
from tasknet_edge.cli.main import main

from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import sha256_file
from tasknet_edge.train.cluster import ClusterOptions, DaskExecutor, parse_cluster
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.sweep import sweep

SCHEMES, ZS = ["tasknet", "task-agnostic"], [2, 3]
OPTS = TrainOptions(epochs=1, limit=1000, test_limit=300, max_restarts=0, progress=False)
# What differs between two runs of the same point: timings, and what depends on which point finished first
# (a larger Z started speculatively is judged by the restart rule later; with max_restarts=0 it never retrains)
VARYING = {"train_seconds", "train_cpu_seconds", "peak_rss_mib", "speculative_start", "restart_reasons", "recovered"}


def points(out: Path) -> dict[str, tuple[str, dict]]:
    """Each finished point of a sweep that trained a codec: codec.pt's sha256 and its metrics without the
    fields above."""
    res = {}
    for d in sorted(p for p in out.iterdir() if (p / "metrics.json").is_file() and (p / "codec.pt").is_file()):
        m = {k: v for k, v in json.loads((d / "metrics.json").read_text()).items() if k not in VARYING}
        m["attempts"] = [{k: v for k, v in a.items() if k != "reason"} for a in m.get("attempts", [])]
        res[d.name] = (sha256_file(d / "codec.pt"), m)
    return res


def leftovers(out: Path) -> list[Path]:
    return [p for p in out.rglob("*") if p.name.endswith(".tmp") or p.name == "last.pt"]


def alive(pids: list[int]) -> list[int]:
    return [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]


@pytest.fixture(scope="session")
def pool_points(pool_sweep) -> dict:
    """The shared process-pool sweep's points of SCHEMES x ZS (trained with these OPTS)."""
    assert pool_sweep["opts"] == OPTS
    return {name: p for name, p in points(pool_sweep["out"]).items() if p[1]["scheme"] in SCHEMES and p[1]["z"] in ZS}


class SharedNodes:
    """The run's simulated two-node cluster (nannies, as ``dask worker`` runs by default), shared by every test
    that needs one: a test that kills a worker leaves it to its nanny to restart, and a cluster whose scheduler
    a test killed is started again for the next.  Idle between tests for longer than the default timeout."""

    def __init__(self, root: Path):
        self.root, self.stack, self.sim, self.starts = root, contextlib.ExitStack(), None, 0

    def get(self) -> SimulatedNodes:
        if self.sim is None or self.sim.scheduler.poll() is not None:
            self.close()
            self.starts += 1
            self.sim = self.stack.enter_context(simulated_nodes(self.root / f"cluster{self.starts}",
                                                                idle_timeout_s=3600))
        return self.sim

    def close(self) -> None:
        """Stop the cluster; none of its processes (nannies' workers included) may outlive it."""
        if self.sim is None:
            return
        procs = [psutil.Process(pid) for pid in tree(self.sim) if psutil.pid_exists(pid)]
        self.stack.close()
        self.sim = None
        # a worker told to stop while it trains a point ends once the point's current step returns
        assert not psutil.wait_procs(procs, timeout=60)[1], "cluster processes outlived the block"


def tree(sim: SimulatedNodes) -> list[int]:
    """The pids of ``sim``'s processes and all their children."""
    pids = []
    for pid in sim.pids:
        with contextlib.suppress(psutil.NoSuchProcess):
            pids += [pid, *(c.pid for c in psutil.Process(pid).children(recursive=True))]
    return pids


@pytest.fixture(scope="session")
def shared_nodes(tmp_path_factory) -> Iterator[SharedNodes]:
    shared = SharedNodes(tmp_path_factory.mktemp("nodes"))
    yield shared
    shared.close()


@pytest.fixture
def nodes(shared_nodes) -> SimulatedNodes:
    return shared_nodes.get()


def others(sim: SimulatedNodes) -> list[psutil.Process]:
    """This process's children that are not ``sim``'s (nor multiprocessing's resource tracker)."""
    mine = set(tree(sim))
    return [c for c in psutil.Process().children(recursive=True)
            if c.pid not in mine and "resource_tracker" not in " ".join(c.cmdline())]


def test_cluster_spec_is_checked(tmp_path):
    assert parse_cluster("local:2") == "local:2" and parse_cluster("tcp://127.0.0.1:8786")
    for bad in ("local:0", "local:65", "local", "tcp://host", "tcp://127.0.0.1:99999", "ray://x:1", ""):
        with pytest.raises(UserError, match="valid: local:N"):
            parse_cluster(bad)
    out = tmp_path / "never"
    for args in (["--cluster", "local:0"], ["--cluster", "http://x:1"], ["--dashboard"], ["--shared-home"]):
        res = CliRunner().invoke(main, ["train", "mnist", "--out", str(out), *args], catch_exceptions=False)
        assert res.exit_code == 2 and "Traceback" not in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1 and "--" in res.output
    assert not out.exists()


@pytest.mark.slow  # a cluster's start (about 5-15 s) and a few one-epoch points
def test_local_and_two_nodes_train_the_pool_points_bit_for_bit(mnist_home, pool_points, nodes, tmp_path):
    logs: list[str] = []
    with SocketWatch([os.getpid()]) as watch:
        sweep("mnist", SCHEMES, ZS, [0.01], tmp_path / "local", opts=OPTS, home=mnist_home, log=logs.append,
              cluster=ClusterOptions("local:2"))
    assert points(tmp_path / "local") == pool_points
    assert sum("-> [" in line and ", on tcp://127.0.0.1:" in line for line in logs) == len(pool_points)
    assert not others(nodes), "the local cluster's processes outlived the sweep"
    with SocketWatch([os.getpid(), *nodes.pids]) as watch2:
        sweep("mnist", SCHEMES, ZS, [0.01], tmp_path / "nodes-out", opts=OPTS, home=mnist_home,
              log=lambda *_: None, cluster=ClusterOptions(nodes.address))
    # each node trained from inputs it received (its own TASKNET_HOME copy), not from this one's files
    for node in ("node0", "node1"):
        assert list((nodes.root / node).rglob("tasknet/home/models/mnist/*/task_model.pt"))
    assert points(tmp_path / "nodes-out") == pool_points
    assert watch.seen and watch2.seen and not watch.foreign and not watch2.foreign
    assert not leftovers(tmp_path / "local") and not leftovers(tmp_path / "nodes-out")


@pytest.mark.slow  # a cluster's start (about 5-15 s) and a few one-epoch points
def test_ctrl_c_stops_remote_work(mnist_home, nodes, tmp_path):
    """SIGINT to ``tasknet train --cluster tcp://...``: exit 130, and the point a worker was training stops
    (its scratch folder goes) instead of running on to its end."""
    out = tmp_path / "sweep"
    env = {**os.environ, "TASKNET_HOME": str(mnist_home), "OMP_NUM_THREADS": "1"}
    # -X faulthandler: a client that does not exit is aborted and its threads' stacks end the failure message
    cmd = [sys.executable, "-X", "faulthandler", "-m", "tasknet_edge.cli.main", "train", "mnist", "--scheme",
           "tasknet", "--z", "2", "--message", "scalar", "--epochs", "300", "--limit", "1000", "--test-limit", "300",
           "--no-progress", "--out", str(out), "--cluster", nodes.address]  # far longer than the signal takes
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list(nodes.root.rglob("tasknet/point-*")):
        time.sleep(0.1)
    assert list(nodes.root.rglob("tasknet/point-*")), proc.communicate()
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        raise AssertionError(f"no exit within 120 s of SIGINT:\n{proc.communicate(timeout=60)[1][-6000:]}") from None
    assert proc.returncode == 130, err
    deadline = time.time() + 120  # the worker notices at the end of its current epoch
    while time.time() < deadline and list(nodes.root.rglob("tasknet/point-*")):
        time.sleep(0.2)
    assert not list(nodes.root.rglob("tasknet/point-*")), "the remote point kept training"
    assert not (out / "tasknet_z2_lam0.01" / "metrics.json").exists() and not leftovers(out)


@pytest.mark.slow  # a cluster's start (about 5-15 s) and a few one-epoch points
def test_a_recipe_folder_travels_to_workers_that_share_nothing(nodes, tmp_path):
    """A TOML recipe with its own network file and data, pre-trained here: the two nodes receive the folder,
    the task model and f(x) by hash and train what the local pool trains."""
    from test_user_recipes import make_recipe

    from tasknet_edge.models.store import pretrain
    from tasknet_edge.recipes import get_recipe

    recipe = make_recipe(tmp_path / "recipe")
    home = tmp_path / "home"
    pretrain(get_recipe(str(recipe)), home=home, progress=False, log=lambda *_: None)
    opts = TrainOptions(epochs=1, max_restarts=0, progress=False)
    kw = dict(opts=opts, home=home, log=lambda *_: None)
    sweep(str(recipe), ["tasknet"], [2, 3], [0.01], tmp_path / "pool", jobs=2, **kw)
    sweep(str(recipe), ["tasknet"], [2, 3], [0.01], tmp_path / "nodes-out", cluster=ClusterOptions(nodes.address),
          **kw)
    assert all(list((nodes.root / n).rglob("tasknet/recipes/*/toy.npz")) for n in ("node0", "node1"))
    assert points(tmp_path / "nodes-out") == points(tmp_path / "pool")
    man = json.loads((tmp_path / "nodes-out" / "tasknet_z2_lam0.01" / "manifest.json").read_text())
    assert man["config"]["recipe"] == str(recipe.resolve())  # named as here, not as the worker's copy


def test_a_result_that_cannot_be_fetched_ends_the_sweep_with_one_line(tmp_path):
    """A point finished on a worker whose connection drops while its result is fetched (the scheduler or the
    worker going down): the sweep ends with the lost-cluster line, not a distributed traceback."""
    class Finished:
        status = "finished"

        def result(self):
            raise CommClosedError("in <TCP (closed) ConnectionPool.gather>: ConnectionResetError: reset by peer")

    ex = object.__new__(DaskExecutor)
    ex.closing, ex.futures, ex.lost = False, {}, None
    ex.cluster_opts = ClusterOptions("tcp://127.0.0.1:8786")
    fut: Future = Future()
    ex._finished(Finished(), fut, SimpleNamespace(name="tasknet_z2_lam0.01"), tmp_path / "p")
    with pytest.raises(UserError, match=r"lost the Dask cluster at tcp://127.0.0.1:8786 while fetching "
                                        r"tasknet_z2_lam0.01's result \(in <TCP.*finished points are kept"):
        fut.result()
    assert ex.lost and not (tmp_path / "p").exists()


def test_the_speedup_model_packs_longest_first():
    from tasknet_edge.benchmarks.cluster_bench import speedup_model

    m = speedup_model({"a_z1": 4.0, "a_z3": 4.0, "b_z1": 2.0, "b_z3": 2.0}, overhead=0.0, ks=(1, 2, 4))
    assert m["serial_seconds"] == 12.0
    assert m["k=1"] == {"chains_serial": 1.0, "points_independent": 1.0}
    assert m["k=2"] == {"chains_serial": 1.5, "points_independent": 2.0}  # chain a (8 s) sets the pace
    assert m["k=4"] == {"chains_serial": 1.5, "points_independent": 3.0}


@pytest.mark.slow  # a local cluster's start and part of one point
def test_local_workers_die_with_a_killed_sweep(mnist_home, tmp_path):
    """``kill -9`` of ``tasknet train --cluster local:1`` mid-point: its worker processes exit too (0 orphans),
    --out holds no finished or half-written point, and a rerun with the process pool finishes it."""
    out = tmp_path / "sweep"
    env = {**os.environ, "TASKNET_HOME": str(mnist_home), "OMP_NUM_THREADS": "1"}
    args = ["train", "mnist", "--scheme", "tasknet", "--z", "2", "--message", "scalar", "--epochs", "1", "--limit", "1000",
            "--test-limit", "300", "--max-restarts", "0", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "tasknet_edge.cli.main", *args, "--cluster", "local:1"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    for line in proc.stdout:  # the point is submitted once its start is logged
        lines.append(line)
        if line.startswith("[1/1] tasknet_z2_lam0.01"):
            break
    children = psutil.Process(proc.pid).children(recursive=True)
    assert children, lines
    proc.kill()
    proc.wait()
    gone, still = psutil.wait_procs(children, timeout=30)
    assert not still, [" ".join(p.cmdline()) for p in still]
    assert not (out / "tasknet_z2_lam0.01" / "metrics.json").exists() and not leftovers(out)
    res = CliRunner().invoke(main, [*args, "--jobs", "1"], env={"TASKNET_HOME": str(mnist_home)},
                             catch_exceptions=False)
    assert res.exit_code in (0, 3), res.output  # 3: finished, but one epoch on 1,000 images may stay at chance
    assert (out / "tasknet_z2_lam0.01" / "metrics.json").is_file() and not leftovers(out)


# The two tests below come last in this file (each worker runs its tests in file order): the first leaves the
# shared cluster with a restarted worker (and the killed one's scratch folder), the second without a scheduler.
@pytest.mark.slow  # a few one-epoch points on the shared cluster
def test_a_worker_killed_mid_point_reruns_elsewhere(mnist_home, pool_points, nodes, tmp_path):
    """SIGKILL of a worker process while it trains a point: the point finishes all the same (on the other
    worker, or on the one its nanny restarts), bit for bit as the process pool trained it."""
    out = tmp_path / "sweep"
    killed: list[str] = []
    victims: list[psutil.Process] = []
    nanny, node0 = psutil.Process(nodes.workers[0].pid), nodes.root / "node0"
    before = set(node0.rglob("tasknet/point-*/*"))

    def kill_mid_point() -> None:
        deadline = time.time() + 300
        while time.time() < deadline:
            running = [p for p in node0.rglob("tasknet/point-*/*") if p.is_dir() and p not in before]
            if running:
                (worker,) = [c for c in nanny.children() if "resource_tracker" not in " ".join(c.cmdline())]
                killed.extend(p.name for p in running)
                victims.append(worker)
                worker.kill()
                return
            time.sleep(0.02)

    t = threading.Thread(target=kill_mid_point, daemon=True)
    t.start()
    logs: list[str] = []
    sweep("mnist", SCHEMES, ZS, [0.01], out, opts=OPTS, home=mnist_home, log=logs.append,
          cluster=ClusterOptions(nodes.address))
    t.join()
    survivor = [line for line in logs if killed and f"{killed[0]}:" in line and "-> [" in line]
    assert killed and victims and psutil.wait_procs(victims, timeout=30)[0], "no point was running on node0 to kill"
    assert survivor, logs  # the killed point finished all the same
    assert points(out) == pool_points
    assert not leftovers(out)


@pytest.mark.slow  # a few three-epoch points on the shared cluster, whose scheduler it kills
def test_scheduler_lost_keeps_finished_points(mnist_home, nodes, tmp_path):
    out = tmp_path / "sweep"

    def kill_scheduler() -> None:
        deadline = time.time() + 300
        while time.time() < deadline and not list(out.glob("*/metrics.json")):
            time.sleep(0.05)
        os.killpg(nodes.scheduler.pid, signal.SIGKILL)

    threading.Thread(target=kill_scheduler, daemon=True).start()
    with pytest.raises(UserError, match="lost the Dask (scheduler|cluster) at tcp://127.0.0.1:.*finished points are kept"):
        sweep("mnist", SCHEMES, ZS, [0.01], out, opts=TrainOptions(**{**OPTS.__dict__, "epochs": 3}),
              home=mnist_home, log=lambda *_: None, cluster=ClusterOptions(nodes.address))
    finished = points(out)
    assert finished and len(finished) < len(SCHEMES) * len(ZS)
    assert not leftovers(out)
