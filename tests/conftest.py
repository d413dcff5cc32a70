"""Shared fixtures: a task-model home with a small MNIST task net, trained once per test run (one
pre-training shared by every pytest-xdist worker, behind a file lock).

A test module's costly fixtures are session-scoped, not module-scoped: pytest-xdist's work stealing
interleaves the modules a worker runs, and a module fixture is built again each time its module comes back."""

from __future__ import annotations

import json
import os
from pathlib import Path

# Each pytest-xdist worker has a core: the libraries' own thread pools (OpenMP, TensorFlow's converter and
# calibration) would only contend with the other workers (the suite: 399 s of CPU instead of 422 here).  Set
# before torch is imported; subprocesses inherit it.
for _var in ("OMP_NUM_THREADS", "TF_NUM_INTRAOP_THREADS", "TF_NUM_INTEROP_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402
import torch  # noqa: E402
from filelock import FileLock  # noqa: E402

# Small test models gain nothing from two threads, and on a shared 2-core machine OpenMP spinning
# between threads makes them many times slower.
torch.set_num_threads(1)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests marked slow first, each group in file order: with work stealing, a long test that starts
    last leaves the other worker idle until it ends."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def shared_tmp(tmp_path_factory) -> Path:
    """This run's temporary root, the same for every pytest-xdist worker (each worker's base is below it):
    for artifacts built once behind a file lock."""
    root = tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


@pytest.fixture(scope="session")
def tiny_export(shared_tmp) -> dict:
    """The tiny trained pair exported for the Edge TPU once per run (see samples.cached_tiny_export)."""
    from tasknet_edge.train.samples import cached_tiny_export

    with FileLock(str(shared_tmp / "tiny_export.lock")):
        return cached_tiny_export(shared_tmp / "tiny_export_cache")


@pytest.fixture(scope="session")
def mnist_home(shared_tmp) -> Path:
    """TASKNET_HOME with the MNIST task net the package ships (made by ``tasknet pretrain mnist``, 99.2% test),
    adopted once for the whole run (measured on the data: seconds, where pre-training takes minutes)."""
    home = shared_tmp / "tasknet_home"
    with FileLock(str(shared_tmp / "tasknet_home.lock")):
        if not (home / ".ready").is_file():
            from tasknet_edge.models.store import shipped_task_model
            from tasknet_edge.recipes import get_recipe

            home.mkdir(exist_ok=True)
            shipped_task_model(get_recipe("mnist"), home=home, log=lambda *_: None)
            (home / ".ready").touch()
    old = os.environ.get("TASKNET_HOME")
    os.environ["TASKNET_HOME"] = str(home)
    yield home
    if old is None:
        os.environ.pop("TASKNET_HOME", None)
    else:
        os.environ["TASKNET_HOME"] = old


@pytest.fixture(scope="session")
def pool_sweep(mnist_home, shared_tmp) -> dict:
    """A six-point MNIST sweep (tasknet, task-agnostic, uncompressed at Z = 2, 3; one epoch on 1,000 images)
    trained once per run by the process pool (jobs=2), shared by every worker behind a file lock: what the
    sequential sweep and the cluster sweeps are compared with.  ``results``: its results.json points in plan
    order; ``logs``: the sweep's log lines."""
    from tasknet_edge.train.options import TrainOptions
    from tasknet_edge.train.sweep import sweep

    out, opts = shared_tmp / "pool_sweep", TrainOptions(epochs=1, limit=1000, test_limit=300, max_restarts=0,
                                                        progress=False)
    with FileLock(str(shared_tmp / "pool_sweep.lock")):
        if not (out / "sweep.log").is_file():
            logs: list[str] = []
            sweep("mnist", ["tasknet", "task-agnostic", "uncompressed"], [2, 3], [0.01], out / "sweep", jobs=2,
                  opts=opts, home=mnist_home, log=logs.append)
            (out / "sweep.log").write_text("\n".join(logs))  # last: it marks the sweep finished
    results = json.loads((out / "sweep" / "results.json").read_text())
    return {"out": out / "sweep", "opts": opts, "results": results["points"], "summary": results["summary"],
            "logs": (out / "sweep.log").read_text().splitlines()}
