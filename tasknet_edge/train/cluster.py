"""Sweep points on a Dask cluster: ``tasknet train ... --cluster local:N`` or ``--cluster tcp://HOST:PORT``.

:class:`DaskExecutor` is the sweep's :class:`~tasknet_edge.train.sweep.Executor` on Dask distributed, so planning,
the chains of Z, the restart rule and speculative starts (:func:`tasknet_edge.train.sweep.schedule`) are the
same as with the local process pool.  What a point needs travels without a shared file system:

- the recipe: a built-in or plugin name, or a recipe file's folder (regular files, at most
  :data:`MAX_SHIPPED_BYTES`), loaded on the worker under the client's ref (so manifests are the same);
- the stored task model and the cached frozen outputs (f(x), a cut's features), by sha256, in a worker
  plugin: the scheduler hands them to every worker once, also to one that joins or restarts later;
- per point, the one-byte codec it refines and an epoch checkpoint of an interrupted earlier run.

A worker trains in a scratch folder of its own and returns the point's codec.pt, manifest.json and
metrics.json; the client checks codec.pt's hash and writes them into ``--out`` atomically, metrics.json
last, as a local run does, so resume rules hold either way.  ``local:N`` workers share this machine's
file system and read the task model store in place (``--shared-home`` says the same of a real cluster).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import re
import tempfile
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from distributed import Client, Event, get_worker
from distributed.diagnostics.plugin import WorkerPlugin

from tasknet_edge.errors import UserError, one_line
from tasknet_edge.store.artifacts import atomic_path, sha256_bytes
from tasknet_edge.train.options import TrainOptions

ARTIFACTS = ("codec.pt", "manifest.json", "metrics.json")  # in this order: metrics.json marks a point finished
PARTIAL_ARTIFACTS = ("last.pt", "partial.json")  # a point trained part of its budget, resumed later
MAX_SHIPPED_BYTES = 64 << 20  # a recipe folder sent to workers; a larger one belongs on a shared path
CONNECT_TIMEOUT_S = 10.0
WORKER_WAIT_S = 60.0  # an existing scheduler with no worker yet: how long to wait for the first one
_LOCAL = re.compile(r"local:(\d+)")
_TCP = re.compile(r"tcp://(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9.-]+):(\d{1,5})")


@dataclass(frozen=True)
class ClusterOptions:
    """Where a sweep's points run: ``local:N`` or ``tcp://HOST:PORT``; whether workers read TASKNET_HOME (and
    recipe files) at the client's paths; whether the scheduler serves its dashboard."""

    spec: str
    shared_home: bool = False
    dashboard: bool = False

    @property
    def local_workers(self) -> int | None:
        m = _LOCAL.fullmatch(self.spec)
        return int(m[1]) if m else None


def parse_cluster(spec: str) -> str:
    """``spec`` if it is ``local:N`` (1 <= N <= 64) or ``tcp://HOST:PORT``, else a UserError saying what is valid."""
    valid = "valid: local:N (N worker processes on this machine, 1 to 64) or tcp://HOST:PORT (a running scheduler)"
    m = _LOCAL.fullmatch(spec)
    if m:
        if not 1 <= int(m[1]) <= 64:
            raise UserError(f"--cluster {spec}: N must be 1 to 64; {valid}")
        return spec
    m = _TCP.fullmatch(spec)
    if m and 1 <= int(m[2]) <= 65535:
        return spec
    raise UserError(f"--cluster {one_line(spec, 80)!r} is not a cluster; {valid}")


class Cancelled(Exception):
    """The sweep that submitted a point stopped (Ctrl-C, an error): its worker stops training it."""


# --- what workers receive ----------------------------------------------------------------------------------

def _folder_files(folder: Path) -> dict[str, bytes]:
    """The regular files under ``folder`` (no links, no hidden names, no bytecode), by relative path."""
    files, total = {}, 0
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if any(part.startswith(".") or part == "__pycache__" for part in rel.parts) or p.is_symlink() \
                or not p.is_file():
            continue
        total += p.stat().st_size
        if total > MAX_SHIPPED_BYTES:
            raise UserError(f"the recipe folder {str(folder)!r} holds more than {MAX_SHIPPED_BYTES >> 20} MiB; put "
                            f"it on a path every worker reads and pass --shared-home")
        files[rel.as_posix()] = p.read_bytes()
    return files


def _digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + sha256_bytes(files[name]).encode())
    return h.hexdigest()[:24]


def _install(root: Path, files: dict[str, bytes]) -> None:
    """Write ``files`` under ``root``, each atomically; one already there with the same bytes is kept."""
    for rel, data in files.items():
        dest = root / rel
        if root.resolve() not in dest.resolve().parents:  # only ever below the worker's own folder
            raise UserError(f"refused to install {rel!r} outside {str(root)!r}")
        if dest.is_file() and dest.stat().st_size == len(data) and dest.read_bytes() == data:
            continue
        with atomic_path(dest) as tmp:
            tmp.write_bytes(data)


def _worker_root(worker) -> Path:
    return Path(worker.local_directory) / "tasknet"


class SweepInputs(WorkerPlugin):
    """The task model store entry, the frozen-output caches and the recipe folder of one sweep, installed
    on every worker (also one that joins or restarts later: the scheduler keeps the plugin)."""

    def __init__(self, home_files: dict[str, bytes], recipe_files: dict[str, bytes]):
        self.home_files, self.recipe_files = home_files, recipe_files

    def setup(self, worker) -> None:
        root = _worker_root(worker)
        _install(root / "home", self.home_files)
        if self.recipe_files:
            _install(root / "recipes" / _digest(self.recipe_files), self.recipe_files)


@dataclass(frozen=True)
class Remote:
    """What every point of one sweep shares on a worker."""

    recipe_ref: str  # the client's ref: what manifests record
    recipe_file: str | None  # a recipe file: its path inside the shipped folder, or (shared) the client's path
    recipe_digest: str | None  # the shipped folder (None: not shipped)
    architecture: str  # the client's recipe.architecture_id(): part of the task model store's key
    opts: TrainOptions
    home: str | None  # a shared TASKNET_HOME; None: the worker's own, filled by SweepInputs
    cancel: str  # the name of the sweep's Event: set when the sweep stops


_CONTEXTS: dict[tuple, Any] = {}  # per worker process: a training context per (sweep inputs, cut)


def _remote_recipe(remote: Remote, root: Path):
    from tasknet_edge.recipes import get_recipe

    if remote.recipe_file is None:
        return get_recipe(remote.recipe_ref), remote.recipe_ref
    load = remote.recipe_file if remote.recipe_digest is None \
        else str(root / "recipes" / remote.recipe_digest / remote.recipe_file)
    rec = get_recipe(load)
    rec._ref = remote.recipe_ref  # the manifests and attempt keys name the recipe as the client does
    if rec.architecture_id() != remote.architecture:  # a .py recipe's classes are named after its file's path
        rec.architecture_id = lambda: remote.architecture
    return rec, load


def remote_point(run_point: Callable[..., dict[str, Any]], remote: Remote, p, job, extra: dict[str, bytes],
                 refine_name: str | None) -> dict[str, Any]:
    """Train one point on a Dask worker in a scratch folder with the sweep's ``run_point`` (sent by
    reference: the worker imports it); return its artifacts' bytes and metrics."""
    import torch

    from tasknet_edge.train.context import build_context

    worker = get_worker()
    cancel = Event(remote.cancel)
    if cancel.is_set():
        raise Cancelled(p.name)
    root = _worker_root(worker)
    home = Path(remote.home) if remote.home is not None else root / "home"
    torch.set_num_threads(1)  # as the process pool's workers: one point per core, the same arithmetic
    recipe, load = _remote_recipe(remote, root)
    key = (remote.recipe_ref, remote.recipe_digest, repr(remote.opts), str(home), p.cut)
    if key not in _CONTEXTS:
        _CONTEXTS[key] = build_context(load, cut=p.cut, opts=remote.opts, home=home, log=lambda _m: None)

    def log(msg: str) -> None:  # called at each epoch's end: where a stopped sweep's point stops too
        if cancel.is_set():
            raise Cancelled(p.name)

    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root, prefix="point-") as tmp:
        run_dir = Path(tmp) / p.name
        run_dir.mkdir()
        for name in PARTIAL_ARTIFACTS:
            if name in extra:
                (run_dir / name).write_bytes(extra[name])
        if refine_name is not None:
            base = Path(tmp) / refine_name  # the same folder name: metrics record the run it refines by name
            base.mkdir()
            (base / "codec.pt").write_bytes(extra["refine.codec.pt"])
            job = replace(job, refine_from=base)
        m = run_point(_CONTEXTS[key], recipe, p, remote.opts, run_dir, job, log)
        names = (*PARTIAL_ARTIFACTS, *ARTIFACTS) if m.get("partial") else ARTIFACTS
        files = {n: (run_dir / n).read_bytes() for n in names if (run_dir / n).is_file()}
    return {"metrics": m, "files": files, "worker": worker.address}


# --- the client side ---------------------------------------------------------------------------------------

def _quiet_dask() -> None:
    """Dask's own log lines (workers coming and going, reconnect attempts) stay out of the sweep's output:
    what matters to the sweep reaches it as a future's outcome and is said there in one line."""
    import logging

    for name in ("distributed", "distributed.scheduler", "distributed.worker", "distributed.nanny",
                 "distributed.core", "distributed.client", "distributed.comm", "distributed.http.proxy"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


class DaskExecutor:
    """Runs points on a Dask cluster (see the module docstring); ``where`` names the worker of each
    finished point."""

    def __init__(self, cluster: ClusterOptions, recipe, opts: TrainOptions, home: Path | None, ctxs: dict,
                 log: Callable[[str], None], run_point: Callable[..., dict[str, Any]]):
        from tasknet_edge.models.store import model_dir, tasknet_home

        _quiet_dask()
        if cluster.dashboard and importlib.util.find_spec("bokeh") is None:
            raise UserError("--dashboard needs the 'bokeh' package on the client and the scheduler (pip install "
                            "'bokeh>=3.1'); without it the sweep runs the same, with no dashboard")
        self.log, self.cluster_opts, self.run_point = log, cluster, run_point
        self.where: dict[str, str] = {}
        self.futures: dict[Any, Future] = {}
        self.closing = False
        self.lost: str | None = None
        self.cluster = None
        self.plugin: str | None = None
        home = Path(home) if home is not None else tasknet_home()
        n_local = cluster.local_workers
        shared = cluster.shared_home or n_local is not None  # local workers read this machine's store in place
        try:
            if n_local is not None:
                from distributed import LocalCluster

                # its HTTP routes listen on 127.0.0.1:8787 even without a dashboard: a free port instead
                self.cluster = LocalCluster(n_workers=n_local, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", scheduler_port=0, dashboard_address="127.0.0.1:0",
                                            silence_logs=40)
                self.client = Client(self.cluster, timeout=CONNECT_TIMEOUT_S)
            else:
                self.client = Client(cluster.spec, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as e:
            self.close()
            raise UserError(one_line(f"cannot reach the Dask scheduler at {cluster.spec}: {e}")) from None
        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except (TimeoutError, OSError):
            self.close()
            raise UserError(f"the Dask scheduler at {cluster.spec} has no workers (waited {WORKER_WAIT_S:.0f} s); "
                            f"start some with 'dask worker {cluster.spec}'") from None
        ref = recipe.ref
        from tasknet_edge.recipes import RECIPES, is_recipe_file

        file_recipe = is_recipe_file(ref) and ref not in RECIPES
        recipe_files: dict[str, bytes] = {}
        if file_recipe and not shared:
            recipe_files = _folder_files(Path(ref).resolve().parent)
        home_files: dict[str, bytes] = {}
        if not shared:
            for ctx in ctxs.values():
                store = model_dir(ctx.recipe, ctx.data.sha256, home)
                for f in [*sorted(p for p in store.iterdir() if p.is_file() and not p.name.startswith(".")),
                          *ctx.cache_files]:
                    home_files[f.relative_to(home).as_posix()] = f.read_bytes()
        recipe_file = None if not file_recipe else Path(ref).name if recipe_files else str(Path(ref).resolve())
        self.remote = Remote(ref, recipe_file, _digest(recipe_files) if recipe_files else None,
                             recipe.architecture_id(), replace(opts, progress=False),
                             str(home.resolve()) if shared else None, f"tasknet-cancel-{uuid.uuid4().hex}")
        self.cancel = Event(self.remote.cancel, client=self.client)
        if home_files or recipe_files:
            self.plugin = f"tasknet-inputs-{_digest({**home_files, **recipe_files})}"
            self.client.register_plugin(SweepInputs(home_files, recipe_files), name=self.plugin)
        info = self.client.scheduler_info()
        dash = f", dashboard {self.client.dashboard_link}" if cluster.dashboard else ", dashboard off"
        sent = f"inputs sent to each worker ({sum(map(len, home_files.values())) / 2**20:.1f} MiB)" if not shared \
            else "workers read TASKNET_HOME in place"
        log(f"cluster {cluster.spec}: scheduler {info.get('address')}, {len(info.get('workers', {}))} worker(s), "
            f"{self.slots} thread(s){dash}; {sent}")

    @property
    def slots(self) -> int:
        """Points at once: the cluster's worker threads now (workers may join or leave during a sweep)."""
        try:
            return max(1, sum(self.client.nthreads().values()))
        except (OSError, TimeoutError):
            return 1

    def submit(self, p, run_dir: Path, job) -> Future:
        if self.lost:
            raise UserError(self.lost)
        extra: dict[str, bytes] = {}
        refine_name = None
        if job.refine_from is not None:
            refine_name = Path(job.refine_from).name
            extra["refine.codec.pt"] = (Path(job.refine_from) / "codec.pt").read_bytes()
        for name in PARTIAL_ARTIFACTS:  # an interrupted or partial earlier attempt resumes on the worker
            if (run_dir / name).is_file():
                extra[name] = (run_dir / name).read_bytes()
        fut: Future = Future()
        fut.set_running_or_notify_cancel()
        dfut = self.client.submit(remote_point, self.run_point, self.remote, p, replace(job, refine_from=None),
                                  extra, refine_name,
                                  key=f"{p.name}-{uuid.uuid4().hex[:12]}", pure=False)
        self.futures[dfut] = fut
        dfut.add_done_callback(lambda d: self._finished(d, fut, p, run_dir))
        return fut

    def _finished(self, dfut, fut: Future, p, run_dir: Path) -> None:
        """In Dask's callback thread: write the point's artifacts into --out, then resolve its future."""
        self.futures.pop(dfut, None)
        if self.closing or fut.done():
            return
        try:
            if dfut.status == "finished":
                try:
                    res = dfut.result()
                except OSError as e:  # the result's worker or the scheduler went away while it was fetched
                    self.lost = (f"lost the Dask cluster at {self.cluster_opts.spec} while fetching {p.name}'s "
                                 f"result ({one_line(e, 160)}); finished points are kept, rerun the same "
                                 f"command to resume")
                    fut.set_exception(UserError(self.lost))
                    return
                self._write(run_dir, res)
                self.where[p.name] = res["worker"]
                fut.set_result(res["metrics"])
                return
            if dfut.status == "cancelled":
                self.lost = (f"lost the Dask scheduler at {self.cluster_opts.spec} while {p.name} was running; "
                             f"finished points are kept, rerun the same command to resume")
                fut.set_exception(UserError(self.lost))
                return
            exc = dfut.exception()
            from distributed.scheduler import KilledWorker

            if isinstance(exc, KilledWorker):
                exc = UserError(f"{p.name}: the Dask workers that ran it died each time ({one_line(exc, 200)}); "
                                f"finished points are kept")
            fut.set_exception(exc)
        except BaseException as e:  # noqa: BLE001 -- handed to the sweep, which raises it
            fut.set_exception(e)

    @staticmethod
    def _write(run_dir: Path, res: dict[str, Any]) -> None:
        files, m = res["files"], res["metrics"]
        if "codec.pt" in files and m.get("codec_sha256") not in (None, sha256_bytes(files["codec.pt"])):
            raise UserError(f"{run_dir.name}: the codec.pt a worker returned does not match its metrics' hash")
        run_dir.mkdir(parents=True, exist_ok=True)
        for name in (*PARTIAL_ARTIFACTS, *ARTIFACTS):
            if name in files:
                with atomic_path(run_dir / name) as tmp:
                    tmp.write_bytes(files[name])
        if not m.get("partial"):  # the point finished: a local attempt's checkpoint is spent
            for name in PARTIAL_ARTIFACTS:
                (run_dir / name).unlink(missing_ok=True)

    def close(self) -> None:
        """Stop: running points stop at their next epoch, queued ones never start, a local cluster ends."""
        self.closing = True
        client = getattr(self, "client", None)
        if client is not None:
            with contextlib.suppress(Exception):
                if self.futures:
                    self.cancel.set()
                    client.cancel(list(self.futures), force=True)
            with contextlib.suppress(Exception):
                if self.plugin is not None:
                    client.unregister_worker_plugin(self.plugin)
            with contextlib.suppress(Exception):
                client.close(timeout=CONNECT_TIMEOUT_S)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=CONNECT_TIMEOUT_S)

