"""Candidates trained as sweep points: each (message kind, budget) is one sweep directory under
``<out>/points/``, each candidate the very point ``tasknet train RECIPE --z Z --cut CUT --message KIND
--steps S`` trains (a categorical Z >= 2 refines its one-byte point, which trains first).  Finished points
are reused by their config and codec hash, so a second plan -- other constraints, the same candidates --
trains nothing again, and ``--cluster`` spreads the points as it spreads a sweep's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from tasknet_edge.codec.schemes import get_scheme
from tasknet_edge.deploy_plan.costing import Candidate
from tasknet_edge.deploy_plan.search import Trained
from tasknet_edge.store.records import chosen_valid_accuracy
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.sweep import Point, plan_points, train_points

SCHEME = "tasknet"  # Algorithm 1: the codec learns what f needs, f stays frozen


def score(m: dict[str, Any]) -> float | None:
    """A point's validation score, higher is better (accuracy, or minus the task loss)."""
    acc = chosen_valid_accuracy(m)
    if acc is not None:
        return float(acc)
    attempts = m.get("attempts") or []
    valid = (attempts[int(m.get("chosen_attempt") or 0)].get("valid") or {}) if attempts else {}
    return -float(valid["task_loss"]) if "task_loss" in valid else None


class SweepTrainer:
    """Trains candidates into ``out/points`` (see the module docstring); ``slots``: points at once."""

    def __init__(self, recipe, out: Path, opts: TrainOptions, *, lam: float, full_steps: int, jobs: int = 1,
                 cluster=None, home: Path | None = None, log: Callable[[str], None] = print):
        self.recipe, self.out, self.opts, self.lam, self.full_steps = recipe, Path(out), opts, lam, full_steps
        self.jobs, self.cluster, self.home, self.log = jobs, cluster, home, log
        spec = getattr(cluster, "spec", None) or ""
        self.slots = int(spec.split(":")[1]) if spec.startswith("local:") else max(1, jobs)
        self.ledger: dict[str, Trained] = {}  # every point trained or reused, one-byte bases included

    def seconds(self) -> float:
        """Training seconds of every point in the ledger, as each point's metrics recorded them."""
        return sum(t.train_seconds for t in self.ledger.values())

    def _quiet(self, line: str) -> None:
        """A point's result line, the sweep's notes and its long first steps (the frozen outputs computed once);
        not every epoch of every point."""
        if line.lstrip().startswith(("->", "note", "STUCK", "restart")) or "skipped" in line or "computing" in line:
            self.log(line)

    def point_dir(self, message: str, steps: int) -> Path:
        return self.out / "points" / f"{message}-{steps}steps"

    def plan(self, cands: list[Candidate], message: str) -> list[Point]:
        """The sweep points of ``cands`` (one kind), with the one-byte points categorical ones refine."""
        scheme = get_scheme(SCHEME)
        points: dict[str, Point] = {}
        for c in sorted(cands, key=lambda c: c.order):
            for p in plan_points([scheme], [c.z], [self.lam], [c.cut], message):
                points.setdefault(p.name, p)
        return sorted(points.values(), key=lambda p: (p.cut or "", p.z or 0))

    def __call__(self, cands: list[Candidate], steps: int) -> dict[Candidate, Trained]:
        out: dict[Candidate, Trained] = {}
        for message in dict.fromkeys(c.message for c in sorted(cands, key=lambda c: c.order)):
            plan = self.plan([c for c in cands if c.message == message], message)
            where = self.point_dir(message, steps)
            before = {p.name for p in plan if (where / p.name / "metrics.json").is_file()}
            # a short rung only ranks: a point stuck there is a low score, not worth restarts
            restarts = self.opts.max_restarts if steps >= self.full_steps else 0
            opts = replace(self.opts, steps=steps, message=message, max_restarts=restarts)
            results = train_points(self.recipe, plan, where, opts=opts, home=self.home, jobs=self.jobs,
                                   log=self._quiet, cluster=self.cluster)
            for p, m in zip(plan, results, strict=True):
                cand = Candidate(int(p.z), message, p.cut)
                out[cand] = Trained(score(m), float(m.get("train_seconds") or 0.0), int(m.get("steps") or steps),
                                    bool(m.get("stuck")), str(where / p.name), p.name in before, m)
                self.ledger[str(where / p.name)] = out[cand]
        return {c: t for c, t in out.items() if c in cands}
