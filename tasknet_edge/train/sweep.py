"""Sweeps: plan every (cut, scheme, lambda, Z) point, skip the finished ones, run the rest through an
executor, write results.csv/.json/.png.

Each point writes a run directory::

    <out>/<scheme>_z<Z>_lam<lambda>[_cut<b>]/
        manifest.json   config, package versions, data and task-model hashes
        codec.pt        trained weights and the codec's own constructor arguments (weights_only loadable)
        metrics.json    written last, with codec.pt's sha256: the point is finished when it is there and
                        codec.pt still has that hash (a damaged codec.pt is trained again, never skipped)

A finished point with the same config is never retrained, so an interrupted sweep resumes where it
stopped (an unfinished point resumes from its last epoch checkpoint).  Points of one chain (same scheme,
lambda and cut) run in increasing Z, because the restart rule compares a point with the smaller Z of its
chain -- except when that chain alone would keep the workers waiting (more than its share of the work
left): then its next point starts *speculatively*, before the smaller Z is known, and is judged by the rule
when it is (a point that fails it trains again, its first attempt counted as a restart).  Where a point runs is the executor's business (:class:`SerialExecutor` in this process,
:class:`ProcessExecutor` in local worker processes); a distributed engine can take their place without
touching training (:class:`tasknet_edge.train.cluster.DaskExecutor`: ``cluster``).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch

from tasknet_edge.codec.schemes import (
    Scheme,
    effective_lam,
    get_scheme,
    refines_one_byte,
)
from tasknet_edge.errors import UserError
from tasknet_edge.recipes import get_recipe
from tasknet_edge.recipes.base import Recipe
from tasknet_edge.store.artifacts import (
    check_output_dir,
    clean_stale_scratch,
    ensure_writable_dir,
    manifest,
    write_json,
)
from tasknet_edge.store.records import chosen_valid_accuracy
from tasknet_edge.train.point import PARTIAL_FILE, spent_before, train_point
from tasknet_edge.train.points import point_config, point_name, same_config

from .context import TrainingContext, build_context
from .hardware import peak_rss_mib
from .options import TrainOptions, scheme_options
from .restarts import restart_reason

if TYPE_CHECKING:
    from tasknet_edge.train.cluster import ClusterOptions

LOCK_FILE = ".sweep.lock"


@dataclass(frozen=True)
class Point:
    """One planned point of a sweep."""

    scheme: Scheme
    lam: float
    z: int | None
    cut: str | None
    refines: bool = False  # starts from its chain's one-byte point (Codec.refine)

    @property
    def name(self) -> str:
        return point_name(self.scheme.name, self.z, self.lam, self.cut)

    @property
    def chain(self) -> tuple[str, float, str | None]:
        """Points of one chain differ only in Z; they train in increasing Z (the restart rule compares them),
        a larger Z starting early only speculatively (:func:`schedule`)."""
        return self.scheme.name, self.lam, self.cut

    def cost(self, opts: TrainOptions) -> float:
        """Relative training cost, for scheduling: epochs x step cost (a codec step that runs f costs about 3
        of one that does not)."""
        step = 0.1 if not self.scheme.trains_codec else 3.0 if self.scheme.uses_task else 1.0
        o = scheme_options(opts, self.scheme, self.z, self.refines)
        return step * (o.steps if o.steps is not None else o.epochs)


def plan_points(schemes: Sequence[Scheme], zs: Sequence[int], lams: Sequence[float],
                cuts: Sequence[str | None], message: str = "auto") -> list[Point]:
    """Every point of a sweep, in chain order and increasing Z.  A categorical point at Z >= 2 refines its
    chain's one-byte point, which its chain gains when ``zs`` lacks Z = 1 (:func:`implied_one_byte`)."""
    plan = []
    for c in cuts:
        for s in schemes:
            lam_set = sorted({effective_lam(s, lam) for lam in lams}) if s.uses_task else [lams[0]]
            chain = sorted({1, *zs}) if implied_one_byte(s, zs, message) else list(zs)
            for lam in lam_set:
                for z in ([None] if not s.trains_codec else chain):
                    plan.append(Point(s, lam, z, c, 1 in chain and refines_one_byte(s, z, message)))
    return plan


def implied_one_byte(scheme: Scheme, zs: Sequence[int], message: str = "auto") -> bool:
    """Whether a chain trains Z = 1 although ``zs`` does not ask for it: one Z asked alone whose categorical
    bytes refine the exactly trained one-byte codec, which was more accurate than straight-through bytes
    from scratch (MNIST Z = 3: 98.67% refined, 97.97% from scratch, f 99.22%).  A list of Z without 1
    (a study of from-scratch codecs) is trained as asked."""
    return len(zs) == 1 and zs[0] != 1 and refines_one_byte(scheme, zs[0], message)


def one_byte_point(plan: list[Point], i: int) -> int | None:
    """The index of the one-byte point that point ``i`` refines (None: it refines none)."""
    if not plan[i].refines:
        return None
    return next(j for j, q in enumerate(plan) if q.chain == plan[i].chain and q.z == 1)


@dataclass(frozen=True)
class Job:
    """What a point trains with: the restart rule's floor (None: no smaller Z known), the attempts a
    speculative start already made (judged by the floor afterwards), and whether this start is speculative."""

    floor: float | None = None
    prior_attempts: tuple[dict[str, Any], ...] = ()
    speculative: bool = False
    refine_from: Path | None = None  # the run directory of the one-byte point it refines
    until_steps: int | None = None  # train only this far into the budget's schedule (a partial, resumable run)


def run_point(ctx: TrainingContext | None, recipe, p: Point, opts: TrainOptions, run_dir: Path,
              job: Job, log: Callable[[str], None]) -> dict[str, Any]:
    """Train one planned point into ``run_dir``: manifest first, metrics.json last (its presence, with the
    sha256 of codec.pt in it, means finished; ``floor_pending`` in it: a speculative start not yet judged).
    A partial run (``job.until_steps``) writes partial.json instead, its seconds counting those of the
    partial runs before it, as a finished point's do."""
    cfg = point_config(recipe.ref, p.scheme.name, p.z, p.lam, p.cut, opts, p.refines)
    clean_stale_scratch(run_dir)  # a killed earlier attempt's half-written files
    native = getattr(recipe, "train_point", None)
    if native is not None:  # recipes solved without a task network (the linear case); they write nothing
        t0 = time.time()
        point_opts = scheme_options(opts, p.scheme, p.z, p.refines)  # the options the recipe takes, as trained
        m = native(p.scheme.name, p.z, p.lam, p.cut, run_dir, seed=opts.seed,
                   **{k: getattr(point_opts, k) for k in getattr(recipe, "native_options", ())})
        m.setdefault("train_seconds", time.time() - t0)
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "manifest.json", manifest(cfg))
    else:
        assert ctx is not None
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "manifest.json", manifest(cfg, {"data": ctx.data.sha256, "data_source":
                                                              ctx.data.source, "task_model": ctx.task_sha256}))
        before = spent_before(run_dir)
        m = train_point(ctx, p.scheme.name, p.z, p.lam, run_dir, opts, floor_accuracy=job.floor,
                        prior_attempts=list(job.prior_attempts), refine_from=job.refine_from,
                        until_steps=job.until_steps, log=log)
        for k, v in before.items():
            m[k] = m.get(k, 0.0) + v
        if m.get("partial"):
            write_json(run_dir / PARTIAL_FILE, m)
            return m
    if job.speculative:
        m["floor_pending"] = True
    write_json(run_dir / "metrics.json", m)
    (run_dir / PARTIAL_FILE).unlink(missing_ok=True)
    return m


# --- executors ---------------------------------------------------------------------------------------------

class Executor(Protocol):
    """Runs points somewhere and hands back futures of their metrics."""

    slots: int

    def submit(self, p: Point, run_dir: Path, job: Job) -> Future: ...

    def close(self) -> None: ...


class SerialExecutor:
    """In this process, one point at a time, with the sweep's contexts (built once per cut)."""

    slots = 1

    def __init__(self, recipe, opts: TrainOptions, ctxs: dict[str | None, TrainingContext],
                 log: Callable[[str], None]):
        self.recipe, self.opts, self.ctxs, self.log = recipe, opts, ctxs, log

    def submit(self, p: Point, run_dir: Path, job: Job) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(run_point(self.ctxs.get(p.cut), self.recipe, p, self.opts, run_dir, job, self.log))
        except BaseException as e:  # noqa: BLE001 -- re-raised by fut.result() in the scheduler
            fut.set_exception(e)
        return fut

    def close(self) -> None:
        pass


_WORKER: dict[str, Any] = {"ctx": {}}  # per worker process: options, and a training context per cut


def _die_with_parent() -> None:
    """Ask Linux to kill this worker when the sweep's process dies (even by SIGKILL), so no orphan keeps
    training into ``--out`` beside a rerun."""
    import ctypes
    import signal

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG


def _worker_init(recipe_name: str, opts: TrainOptions, home: Path | None, threads: int, parent: int) -> None:
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    torch.set_num_threads(threads)
    _WORKER.update(recipe=recipe_name, opts=opts, home=home)


def _worker_point(p: Point, run_dir: Path, job: Job) -> dict[str, Any]:
    if p.cut not in _WORKER["ctx"]:  # the caches exist already: this only reads them
        _WORKER["ctx"][p.cut] = build_context(_WORKER["recipe"], cut=p.cut, opts=_WORKER["opts"],
                                              home=_WORKER["home"], log=lambda _m: None)
    ctx = _WORKER["ctx"][p.cut]

    def log(msg: str) -> None:
        print(f"[{p.name}] {msg.strip()}", flush=True)

    return run_point(ctx, ctx.recipe, p, _WORKER["opts"], run_dir, job, log)


class ProcessExecutor:
    """Local worker processes of one torch thread each: on a small CPU, points side by side use the cores
    better than threads inside one point, which spin.  Workers die with the sweep's process."""

    def __init__(self, jobs: int, recipe_name: str, opts: TrainOptions, home: Path | None):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.slots = jobs
        self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                        initializer=_worker_init,
                                        initargs=(recipe_name, replace(opts, progress=False), home, 1, os.getpid()))

    def submit(self, p: Point, run_dir: Path, job: Job) -> Future:
        return self.pool.submit(_worker_point, p, run_dir, job)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def point_job(plan: list[Point], i: int, out: Path, until_steps: int | None) -> Job:
    """Point ``i``'s job before the restart rule: the one-byte run it refines, and ``until_steps`` unless other
    points refine it (they start from its finished codec)."""
    base = one_byte_point(plan, i)
    partial = until_steps is not None and not any(one_byte_point(plan, k) == i for k in range(len(plan)))
    return Job(refine_from=out / plan[base].name if base is not None else None,
               until_steps=until_steps if partial else None)


def schedule(plan: list[Point], pending: list[int], executor: Executor, opts: TrainOptions,
             floor_for: Callable[[int], float | None], report: Callable[[int, dict[str, Any]], None],
             out: Path, log: Callable[[str], None], held: dict[int, dict[str, Any]] | None = None,
             until_steps: int | None = None) -> None:
    """Run the pending points.  A point is *ready* when every smaller Z of its chain is finished; with one
    slot points run in plan order; with more, the chain with the most work left goes first, and a chain
    with more than its share of the work left (total / slots) may start its next point speculatively (a
    refining point only once the one-byte point it starts from is finished).
    ``held``: speculative points finished but not yet judged (their smaller Zs still unfinished).
    ``until_steps``: every point but the one-byte points others refine (they need its finished codec)
    trains only that far into its budget."""
    todo, running = list(pending), {}
    held = dict(held or {})
    done = set(range(len(plan))) - set(pending) - set(held)
    prior: dict[int, tuple[dict[str, Any], ...]] = {}

    def smaller(i: int) -> list[int]:
        return [j for j, q in enumerate(plan) if q.chain == plan[i].chain and (q.z or 0) < (plan[i].z or 0)]

    def judge_held() -> None:
        """Judge each held point whose smaller Zs are all finished: accept it, or train it again."""
        for i in sorted(held, key=lambda k: plan[k].z or 0):
            if not all(j in done for j in smaller(i)):
                continue
            m = held.pop(i)
            floor = floor_for(i)
            attempts = m.get("attempts") or []
            reason = restart_reason(chosen_valid_accuracy(m), stuck=False, floor=floor)
            if reason is None or len(attempts) > opts.max_restarts:
                m.pop("floor_pending", None)
                m["speculative_start"] = {"floor": floor, "accepted": reason is None}
                write_json(out / plan[i].name / "metrics.json", m)
                report(i, m)
                done.add(i)
            else:
                log(f"[{i + 1}/{len(plan)}] {plan[i].name}: started before its smaller Z; {reason}: training again")
                prior[i] = tuple({**a, "reason": a["reason"] or reason} for a in attempts)
                todo.append(i)

    judge_held()
    while todo or running:
        heads: dict[tuple, int] = {}
        for i in todo:  # the smallest unstarted Z of each chain
            c = plan[i].chain
            if c not in heads or (plan[i].z or 0) < (plan[heads[c]].z or 0):
                heads[c] = i
        ready = {c: i for c, i in heads.items() if all(j in done for j in smaller(i))}
        if executor.slots == 1:
            order = sorted(ready, key=lambda c: ready[c])
            spec: set[tuple] = set()
        else:
            left = {c: sum(plan[j].cost(opts) for j in [*todo, *running.values()] if plan[j].chain == c)
                    for c in heads}
            share = sum(left.values()) / executor.slots
            spec = {c for c in heads if c not in ready and left[c] > share
                    and one_byte_point(plan, heads[c]) in {*done, None}}
            order = sorted([*ready, *spec], key=lambda c: -left[c])
        for c in order[: executor.slots - len(running)]:
            i = heads[c]
            job = point_job(plan, i, out, until_steps)
            job = replace(job, speculative=True) if c in spec else replace(job, floor=floor_for(i),
                                                                           prior_attempts=prior.pop(i, ()))
            log(f"[{i + 1}/{len(plan)}] {plan[i].name}" + (" started" if executor.slots > 1 else "")
                + (" (speculatively: a smaller Z is unfinished)" if job.speculative else ""))
            todo.remove(i)
            running[executor.submit(plan[i], out / plan[i].name, job)] = i
        if not running:
            break
        finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
        for fut in finished:
            i = running.pop(fut)
            m = fut.result()
            if m.get("floor_pending"):
                held[i] = m
            else:
                report(i, m)
                done.add(i)
        judge_held()
    if held:  # cannot happen: a held point's smaller Zs are all planned and run
        raise RuntimeError(f"speculative points left unjudged: {sorted(held)}")


@contextlib.contextmanager
def sweep_lock(out: Path) -> Iterator[None]:
    """One sweep at a time into a directory: a second one is refused with one line (the lock dies with its
    process, so a killed sweep never blocks a rerun)."""
    import fcntl

    path = out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise UserError(f"another sweep (pid {holder}) is writing to {str(out)!r}; wait for it or use "
                            f"another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def _check_grid(cut: str | Sequence[str] | None, schemes: Sequence[str], zs: Sequence[int],
                lams: Sequence[float]) -> tuple[list[str | None], list[Scheme], list[int]]:
    """The sweep's cuts, schemes and sorted Z, every value and lambda/scheme pair checked before anything
    is written."""
    cuts: list[str | None] = [cut] if cut is None or isinstance(cut, str) else list(dict.fromkeys(cut))
    if not cuts:
        raise UserError("the list of cuts is empty")
    if not schemes:
        raise UserError("the list of schemes is empty")
    scheme_objs = [get_scheme(s) for s in schemes]
    z_list = sorted(set(int(z) for z in zs))
    if not z_list or not lams:
        raise UserError("the list of " + ("Z" if not z_list else "lambda") + " values is empty")
    if any(z < 1 for z in z_list):
        raise UserError(f"Z must be >= 1, got {min(z_list)}")
    for lam in lams:
        if not (0 <= lam < float("inf")):
            raise UserError(f"lambda must be >= 0 and finite, got {lam}")
    for s in scheme_objs:
        for lam in lams:
            effective_lam(s, lam)
    return cuts, scheme_objs, z_list


def sweep(recipe: Recipe | str, schemes: Sequence[str], zs: Sequence[int], lams: Sequence[float], out: str | Path,
          *, cut: str | Sequence[str] | None = None, opts: TrainOptions | None = None, home: Path | None = None,
          force: bool = False, jobs: int = 1, log: Callable[[str], None] = print,
          cluster: ClusterOptions | None = None) -> list[dict[str, Any]]:
    """Train every (cut, scheme, lambda, Z) point, skipping finished ones; write results.csv/.json/.png.

    ``recipe``: resolved once (a name or file is looked up here) and carried as the object through the sweep;
    worker processes find it again by its ``ref``.  ``cut`` is one cut, several (a sweep over cut blocks), or
    None (no split).  ``jobs`` > 1 trains points in that many worker processes; ``cluster`` on a Dask cluster
    instead.  Everything that can fail on bad input fails before anything is written."""
    opts = opts or TrainOptions()
    opts.validate()
    if cluster is not None:
        from tasknet_edge.train.cluster import parse_cluster

        parse_cluster(cluster.spec)
    recipe = get_recipe(recipe) if isinstance(recipe, str) else recipe
    cuts, scheme_objs, zs = _check_grid(cut, schemes, zs, lams)
    out = Path(out)
    check_output_dir(out)
    plan = plan_points(scheme_objs, zs, lams, cuts, opts.message)
    implied = [p for p in plan if p.z == 1 and 1 not in zs]
    if 1 not in zs and not implied and any(p.refines is False and refines_one_byte(p.scheme, p.z, opts.message)
                                           for p in plan):
        log("note: categorical points at Z >= 2 train straight-through from scratch; with Z = 1 in the sweep "
            "(--z 1,...) they refine its exactly trained byte instead, which was more accurate (MNIST Z = 3)")
    if implied:
        log(f"note: categorical Z = {zs[0]} refines the exactly trained one-byte "
            f"codec (more accurate than from scratch), so {', '.join(p.name for p in implied)} trains first "
            f"(reused, by its codec's hash, when it is finished in {str(out)!r})")
    return train_points(recipe, plan, out, opts=opts, home=home, force=force, jobs=jobs, log=log, cluster=cluster)


def train_points(recipe: Recipe, plan: list[Point], out: Path, *, opts: TrainOptions, home: Path | None = None,
                 force: bool = False, jobs: int = 1, log: Callable[[str], None] = print,
                 cluster: ClusterOptions | None = None, until_steps: int | None = None,
                 executor: Executor | None = None) -> list[dict[str, Any]]:
    """Train the points of ``plan`` (all of one ``opts``) into ``out`` as a sweep does: finished points are
    reused, the rest run on the executor ``jobs``/``cluster`` pick; results.csv/.json/.png describe the
    finished ones.  Returns their metrics in plan order.  ``until_steps``: the unfinished points train only
    that far into their budget (see :func:`schedule`) and return partial figures; a later call goes on.
    ``executor``: one the caller keeps across calls (its workers and their contexts started once) instead
    of one started and closed here."""
    from tasknet_edge.bench.report import write_results

    check_output_dir(out)
    max_z = max((p.z for p in plan if p.z is not None), default=None)
    check = getattr(recipe, "check_point", None)
    for p in plan if check is not None else []:  # a native recipe's own limits (Z <= n, ...)
        check(p.scheme.name, p.z, p.lam, p.cut, seed=opts.seed)
    finished = finished_points(plan, out, recipe, opts, force, log=lambda _m: None)
    native = getattr(recipe, "train_point", None)
    # Data, task model and cut fail here, before anything is written; this also fills the on-disk caches
    # (f(x), prefix features) that worker processes then only read.
    ctxs: dict[str | None, TrainingContext] = {}

    def contexts(cut_list) -> None:
        for c in dict.fromkeys(cut_list):
            if native is None and c not in ctxs:
                ctxs[c] = build_context(recipe, cut=c, opts=opts, home=home, log=log, max_z=max_z)

    contexts(p.cut for i, p in enumerate(plan) if i not in finished)
    ensure_writable_dir(out)
    with sweep_lock(out):
        clean_stale_scratch(out)
        # again under the lock: another sweep may have finished points since, and this one logs why a
        # point it found earlier is not finished after all
        finished = finished_points(plan, out, recipe, opts, force, log=log)
        contexts(p.cut for i, p in enumerate(plan) if i not in finished)
        _check_inputs(plan, finished, out, ctxs)
        t_sweep = time.time()
        results, jobs_used = _run(plan, finished, recipe, opts, out, home, jobs, ctxs, log, cluster, until_steps,
                                  executor)
        summary = {"sweep_seconds": time.time() - t_sweep, "jobs": jobs_used,
                   **({"cluster": cluster.spec} if cluster is not None else {}), "peak_rss_mib": peak_rss_mib(),
                   "peak_rss_mib_worker": peak_rss_mib(children=True)}
        data_name = next((c.data.name for c in ctxs.values()), None)
        write_results(out, [m for m in results if not m.get("partial")], recipe, summary=summary,
                      data_name=data_name)
    return results


def _check_inputs(plan: list[Point], finished: dict[int, dict[str, Any]], out: Path,
                  ctxs: dict[str | None, TrainingContext]) -> None:
    """A finished point counts only if it was made from this data and this task model: resuming a sweep
    over other data (the same --data-dir path, other files) is refused, naming both hashes."""
    from tasknet_edge.store.records import read_run_manifest

    for i in finished:
        ctx = ctxs.get(plan[i].cut)
        man_path = out / plan[i].name / "manifest.json"
        if ctx is None or not man_path.exists():
            continue
        inputs = read_run_manifest(man_path).get("inputs") or {}
        for key, now in (("data", ctx.data.sha256), ("task_model", ctx.task_sha256)):
            was = inputs.get(key)
            if was and was != now:
                raise UserError(f"{out / plan[i].name} was trained with {key.replace('_', ' ')} {was[:12]}, not this "
                                f"{key.replace('_', ' ')} {now[:12]}; use --force to retrain or another --out")


def finished_points(plan: list[Point], out: Path, recipe, opts: TrainOptions, force: bool,
                    log: Callable[[str], None]) -> dict[int, dict[str, Any]]:
    """The points of ``plan`` already finished in ``out``: metrics.json present and well-formed, the same
    config, and (for a trained codec) a codec.pt whose sha256 is the one its metrics recorded.  A point
    whose codec.pt is missing or changed is trained again, never skipped."""
    from tasknet_edge.store.records import codec_matches, read_metrics, read_run_manifest

    finished: dict[int, dict[str, Any]] = {}
    if force:
        return finished
    native = getattr(recipe, "train_point", None)
    for i, p in enumerate(plan):
        run_dir = out / p.name
        if not (run_dir / "metrics.json").exists():
            continue
        man_path = run_dir / "manifest.json"
        old = read_run_manifest(man_path) if man_path.exists() else {}
        m = read_metrics(run_dir / "metrics.json")
        if not same_config(old.get("config"), point_config(recipe.ref, p.scheme.name, p.z, p.lam, p.cut, opts,
                                                           p.refines), m):
            raise UserError(f"{run_dir} holds a finished run with another config; use --force to retrain or "
                            f"another --out")
        why = codec_matches(run_dir, m) if native is None and p.scheme.trains_codec else None
        base = one_byte_point(plan, i)
        if why is None and base is not None:  # the one-byte point it refined: finished, and the very same one
            b = finished.get(base)
            if b is None or (m.get("refines") or {}).get("codec_sha256") != b.get("codec_sha256"):
                why = f"the one-byte point it refines ({plan[base].name}) is not the one it started from"
        if why is not None:
            log(f"{p.name}: not finished after all, {why}; training it again")
            continue
        finished[i] = m
    return finished


def _run(plan: list[Point], finished: dict[int, dict[str, Any]], recipe, opts: TrainOptions, out: Path,
         home: Path | None, jobs: int, ctxs: dict[str | None, TrainingContext],
         log: Callable[[str], None], cluster: ClusterOptions | None = None,
         until_steps: int | None = None, kept: Executor | None = None) -> tuple[list[dict[str, Any]], int]:
    """Run the unfinished points; return the metrics of every point in plan order, and the jobs used."""
    held = {i: m for i, m in finished.items() if m.get("floor_pending")}  # speculative, judged when they can be
    done: dict[int, dict[str, Any]] = {i: m for i, m in finished.items() if i not in held}
    for i in done:
        log(f"[{i + 1}/{len(plan)}] {plan[i].name}: done already, skipped")

    native = getattr(recipe, "train_point", None)  # a recipe that trains its own points takes no floor

    def floor_for(i: int) -> float | None:
        """Best validation accuracy of a smaller Z in the same chain (for the restart rule), at most f's own:
        a small code that happens to beat f (it regularises) sets no floor above what more bytes approach."""
        p = plan[i]
        if native is not None or not (p.scheme.uses_task and p.z is not None and recipe.task == "classification"):
            return None
        prev = [chosen_valid_accuracy(done[j]) for j, q in enumerate(plan)
                if j in done and q.chain == p.chain and q.z is not None and q.z < p.z and done[j].get("attempts")]
        if not prev:
            return None
        return min(max(prev), ctxs[p.cut].task_info["valid_accuracy"])  # a classifier's f always has one

    def report(i: int, m: dict[str, Any]) -> None:
        done[i] = m
        if m.get("partial"):
            last = (m.get("history") or [{}])[-1]
            log(f"  -> [{i + 1}/{len(plan)}] {plan[i].name}: {m['steps_run']} of {m['steps']} steps, valid "
                + ", ".join(f"{k[6:]} {v:.4f}" for k, v in last.items() if k.startswith("valid_"))
                + f", {m['train_seconds']:.0f} s so far")
            return
        acc = m.get("test_accuracy")
        metric = f"accuracy {acc:.4f}" if acc is not None else f"task loss {m['task_loss']:.3g}"
        restarts = f", {m['restarts']} restart(s)" if m.get("restarts") else ""
        where = getattr(executor, "where", {}).get(plan[i].name)
        log(f"  -> [{i + 1}/{len(plan)}] {plan[i].name}: {metric}, recon {m['recon_loss']:.4g}, "
            f"{m['train_seconds']:.0f} s{restarts}" + (f", on {where}" if where else ""))

    pending = [i for i in range(len(plan)) if i not in done]
    jobs = max(1, min(int(jobs), len(pending))) if pending else 1
    executor: Executor
    if kept is not None and native is None:
        executor, jobs = kept, kept.slots
    elif cluster is not None and native is None and pending:
        from tasknet_edge.train.cluster import DaskExecutor

        executor = DaskExecutor(cluster, recipe, opts, home, ctxs, log, run_point)
        jobs = executor.slots
    else:
        executor = (SerialExecutor(recipe, opts, ctxs, log) if native is not None or jobs == 1
                    else ProcessExecutor(jobs, recipe.ref, opts, home))
    try:
        schedule(plan, [i for i in pending if i not in held], executor, opts, floor_for, report, out, log, held,
                 until_steps)
    finally:
        if executor is not kept:
            executor.close()
    return [done[i] for i in range(len(plan))], jobs
