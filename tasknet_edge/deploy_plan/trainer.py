"""Candidates trained as sweep points: each message kind is one sweep directory under ``<out>/points/``,
each candidate the very point ``tasknet train RECIPE --z Z --cut CUT --message KIND --steps S`` trains at
the full budget S (a categorical Z >= 2 refines its one-byte point, which trains first, in full).  A short
rung trains a point only part-way into that budget's schedule and ranks it by its validation history there;
a promoted point goes on from its epoch checkpoint, so no point is trained twice and the chosen one is the
very point ``tasknet train`` gives.  Finished and partial points are reused by their config and codec hash,
so a second plan -- other constraints, the same candidates -- trains nothing again, and ``--cluster``
spreads the points as it spreads a sweep's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from tasknet_edge.codec.schemes import get_scheme
from tasknet_edge.deploy_plan.constraints import Constraints
from tasknet_edge.deploy_plan.costing import Candidate
from tasknet_edge.deploy_plan.search import Trained, Trainer
from tasknet_edge.deploy_plan.wire import entropy_coded, measure, wire
from tasknet_edge.store.records import chosen_valid_accuracy
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.points import point_config, same_config
from tasknet_edge.train.sweep import (
    PARTIAL_FILE,
    Point,
    ProcessExecutor,
    one_byte_point,
    plan_points,
    train_points,
)

SCHEME = "tasknet"  # Algorithm 1: the codec learns what f needs, f stays frozen


def score(m: dict[str, Any]) -> float | None:
    """A point's validation score, higher is better (accuracy, or minus the task loss)."""
    acc = chosen_valid_accuracy(m)
    if acc is not None:
        return float(acc)
    attempts = m.get("attempts") or []
    valid = (attempts[int(m.get("chosen_attempt") or 0)].get("valid") or {}) if attempts else {}
    return -float(valid["task_loss"]) if "task_loss" in valid else None


def score_at(m: dict[str, Any], steps: int) -> float | None:
    """A point's validation score after the epoch that reaches ``steps`` of its budget (its per-epoch
    history, a slice of the validation split; the last epoch run when it stopped before)."""
    per_epoch = max(1, int(m["steps"]) // max(1, int(m["epochs"])))
    epoch = math.ceil(steps / per_epoch)
    seen = [h for h in m.get("history") or [] if h["epoch"] <= epoch]
    if not seen:
        return None
    h = seen[-1]
    return float(h["valid_accuracy"]) if h.get("valid_accuracy") is not None else -float(h["valid_task_loss"])


def progress(run_dir: Path) -> tuple[bool, int] | None:
    """(finished, steps run) of a point's directory; None: nothing trained there yet."""
    for name, finished in (("metrics.json", True), (PARTIAL_FILE, False)):
        try:
            m = json.loads((run_dir / name).read_text())
        except (OSError, ValueError):
            continue
        return finished, int(m.get("steps_run") or m.get("steps") or 0)
    return None


def held(run_dir: Path, cfg: dict[str, Any], until: int) -> dict[str, Any] | None:
    """The partial figures of a point trained at least ``until`` steps with the config ``cfg`` (None: it has
    not been): taken as they are, since resuming it only to stop again costs seconds and charges them."""
    try:
        m = json.loads((run_dir / PARTIAL_FILE).read_text())
        old = json.loads((run_dir / "manifest.json").read_text()).get("config")
    except (OSError, ValueError, AttributeError):
        return None
    per_epoch = max(1, int(m.get("steps") or 0) // max(1, int(m.get("epochs") or 1)))
    if int(m.get("steps_run") or 0) < math.ceil(until / per_epoch) * per_epoch or not same_config(old, cfg, m):
        return None
    return m


class SweepTrainer:
    """Trains candidates into ``out/points`` (see the module docstring); ``slots``: points at once."""

    def __init__(self, recipe, out: Path, opts: TrainOptions, *, lam: float, full_steps: int, jobs: int = 1,
                 cluster=None, home: Path | None = None, log: Callable[[str], None] = print):
        self.recipe, self.out, self.opts, self.lam, self.full_steps = recipe, Path(out), opts, lam, full_steps
        self.jobs, self.cluster, self.home, self.log = jobs, cluster, home, log
        spec = getattr(cluster, "spec", None) or ""
        self.slots = int(spec.split(":")[1]) if spec.startswith("local:") else max(1, jobs)
        self.ledger: dict[str, Trained] = {}  # every point trained or reused, one-byte bases included
        self.pools: dict[str, ProcessExecutor] = {}  # per message kind: its workers start once, not every wave

    def seconds(self) -> float:
        """Training seconds of every point in the ledger, as each point's metrics recorded them."""
        return sum(t.train_seconds for t in self.ledger.values())

    def cpu_seconds(self) -> float:
        """CPU seconds of every point in the ledger (its worker process's, as its metrics recorded them)."""
        return sum(t.cpu_seconds for t in self.ledger.values())

    def _quiet(self, line: str) -> None:
        """A point's result line, the sweep's notes and its long first steps (the frozen outputs computed once);
        not every epoch of every point."""
        if line.lstrip().startswith(("->", "note", "STUCK", "restart")) or "skipped" in line or "computing" in line:
            self.log(line)

    def point_dir(self, message: str) -> Path:
        """Every rung's points of one kind, at the full budget (a short rung stops part-way)."""
        return self.out / "points" / f"{message}-{self.full_steps}steps"

    def plan(self, cands: list[Candidate], message: str) -> list[Point]:
        """The sweep points of ``cands`` (one kind), with the one-byte points categorical ones refine."""
        scheme = get_scheme(SCHEME)
        points: dict[str, Point] = {}
        for c in sorted(cands, key=lambda c: c.order):
            for p in plan_points([scheme], [c.z], [self.lam], [c.cut], message):
                points.setdefault(p.name, p)
        return sorted(points.values(), key=lambda p: (p.cut or "", p.z or 0))

    def _pool(self, message: str, opts: TrainOptions) -> ProcessExecutor | None:
        """The kind's worker processes, kept for the whole search (None: one process, or a Dask cluster)."""
        if self.cluster is not None or self.jobs < 2:
            return None
        if message not in self.pools:
            self.pools[message] = ProcessExecutor(self.jobs, self.recipe.ref, opts, self.home)
        return self.pools[message]

    def close(self) -> None:
        """Stop the worker processes."""
        for pool in self.pools.values():
            pool.close()
        self.pools.clear()

    def _held(self, plan: list[Point], where: Path, until: int | None, opts: TrainOptions) -> dict[str, dict]:
        """The points of ``plan`` trained this far already (none that another point of it refines)."""
        if until is None:
            return {}
        out = {}
        for i, p in enumerate(plan):
            if any(one_byte_point(plan, k) == i for k in range(len(plan))):
                continue
            cfg = point_config(self.recipe.ref, p.scheme.name, p.z, p.lam, p.cut, opts, p.refines)
            if (m := held(where / p.name, cfg, until)) is not None:
                out[p.name] = m
        return out

    def __call__(self, cands: list[Candidate], steps: int) -> dict[Candidate, Trained]:
        out: dict[Candidate, Trained] = {}
        until = steps if steps < self.full_steps else None
        for message in dict.fromkeys(c.message for c in sorted(cands, key=lambda c: c.order)):
            plan = self.plan([c for c in cands if c.message == message], message)
            where = self.point_dir(message)
            opts = replace(self.opts, steps=self.full_steps, message=message)
            known = self._held(plan, where, until, opts)
            todo = [p for p in plan if p.name not in known]
            before = {p.name: progress(where / p.name) for p in todo}
            results = train_points(self.recipe, todo, where, opts=opts, home=self.home, jobs=self.jobs,
                                   log=self._quiet, cluster=self.cluster, until_steps=until,
                                   executor=self._pool(message, opts)) if todo else []
            got = {**known, **{p.name: m for p, m in zip(todo, results, strict=True)}}
            for p in plan:
                m = got[p.name]
                cand = Candidate(int(p.z), message, p.cut)
                value = score(m) if until is None else score_at(m, until)
                reused = p.name in known or before[p.name] == progress(where / p.name)
                out[cand] = Trained(value, float(m.get("train_seconds") or 0.0), steps, bool(m.get("stuck")),
                                    str(where / p.name), reused, m, float(m.get("train_cpu_seconds") or 0.0))
                self.ledger[str(where / p.name)] = out[cand]  # a point's seconds so far, every part counted
        return {c: t for c, t in out.items() if c in cands}


class WireMeasured:
    """A trainer whose categorical points at the full budget get their entropy-coded bytes measured on
    validation (:func:`tasknet_edge.deploy_plan.wire.measure`): a point sent entropy-coded whose measured
    bytes break the link then never passes, whatever the estimate said before training."""

    def __init__(self, inner: Trainer, c: Constraints, full_steps: int, home: Path | None = None,
                 measure_bytes: Callable[..., dict[str, Any]] = measure):
        self.inner, self.c, self.full_steps, self.home, self.measure_bytes = inner, c, full_steps, home, measure_bytes
        self.slots = inner.slots
        self.ledger: dict[str, Trained] = getattr(inner, "ledger", {})

    def _measured(self, cand: Candidate, t: Trained) -> Trained:
        if not entropy_coded(cand.message) or t.run_dir is None:  # a STUCK point's bytes are real bytes too
            return t
        got = self.measure_bytes(t.run_dir, self.c.block, home=self.home)
        w = wire(cand.z, cand.message, self.c, got["entropy_bytes"], "measured")
        return replace(t, wire={**w, "messages": got["messages"], "fits": self.c.link_fits(w["wire_bytes"])})

    def __call__(self, cands: list[Candidate], steps: int) -> dict[Candidate, Trained]:
        got = self.inner(cands, steps)
        if steps < self.full_steps:
            return got
        return {cand: self._measured(cand, t) for cand, t in got.items()}
