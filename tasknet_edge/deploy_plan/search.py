"""Successive halving over the feasible candidates, smallest messages first, stopping as soon as the
smallest message within the accuracy budget is established.

Rungs train at growing budgets (optimizer steps; the last is the full one); the sweep trainer runs a short
rung as the first steps of the full budget's schedule and resumes a promoted point from there, so a point is
never trained twice.  Within a rung, candidates
train in waves in order of message bytes; once one *passes* (its validation score reaches the threshold),
every larger message is dropped for this rung and the rest of the search: more training rarely makes a
point worse, so a larger message can no longer be the answer.  Between rungs the passing candidates of the
smallest size that looks good stay (within the allowed drop of the rung's best score: a short budget under-trains
every point), and the best-scoring smaller messages fill the rest of the 1/eta that continue.  At the full
budget the smallest passing candidate is the choice.

Scores are "higher is better" (accuracy, or minus the task loss); the threshold is f's validation score
less the allowed drop.  A STUCK point never passes (at a short rung it is still ranked by its score).  The trainer is any callable, so a test can give
known accuracies; the plan's trains sweep points (:class:`tasknet_edge.deploy_plan.trainer.SweepTrainer`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from tasknet_edge.deploy_plan.costing import Candidate


@dataclass(frozen=True)
class Trained:
    """A candidate trained at one budget: its validation score (None: none recorded), whether it is STUCK
    (it never passes, but a short rung still ranks it by its score), and what it cost."""

    score: float | None
    train_seconds: float
    steps: int
    stuck: bool = False
    run_dir: str | None = None
    reused: bool = False  # trained this far already (an earlier plan or rung): no training now
    metrics: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    cpu_seconds: float = 0.0


class Trainer(Protocol):
    slots: int

    def __call__(self, cands: list[Candidate], steps: int) -> dict[Candidate, Trained]: ...


@dataclass
class Rung:
    steps: int
    trained: dict[Candidate, Trained] = field(default_factory=dict)
    skipped: list[Candidate] = field(default_factory=list)  # larger than a passing message: never trained
    promoted: list[Candidate] = field(default_factory=list)


@dataclass
class Search:
    threshold: float
    rungs: list[Rung]
    choice: Candidate | None
    stopped: str | None = None  # why the search ended before its last rung (the time budget)

    def final(self) -> dict[Candidate, Trained]:
        """What the deepest rung trained (the full budget unless the search was stopped early)."""
        return self.rungs[-1].trained if self.rungs else {}


def budgets(full_steps: int, rungs: int, eta: float) -> list[int]:
    """``rungs`` budgets ending at ``full_steps``, each ``eta`` times the one before (at least 1 step)."""
    return [max(1, round(full_steps / eta ** (rungs - 1 - i))) for i in range(rungs)]


def passes(t: Trained | None, threshold: float) -> bool:
    return t is not None and not t.stuck and t.score is not None and t.score >= threshold


def _order(cands: Sequence[Candidate]) -> list[Candidate]:
    return sorted(cands, key=lambda c: c.order)


def _best_passing(trained: dict[Candidate, Trained], threshold: float) -> Candidate | None:
    """The smallest passing message; among equal sizes the best score."""
    ok = [c for c, t in trained.items() if passes(t, threshold)]
    return min(ok, key=lambda c: (c.message_bytes, -(trained[c].score or 0.0), c.cut_name)) if ok else None


def run_rung(active: list[Candidate], steps: int, train: Trainer, threshold: float,
             log: Callable[[str], None], deadline: float | None = None) -> Rung:
    """Train ``active`` at ``steps`` in waves of ``train.slots``, smallest first; stop at the first size
    that passes (the rest of that size still trains, so ties are compared)."""
    rung = Rung(steps)
    todo = _order(active)
    bound = math.inf
    while todo:
        if deadline is not None and time.time() > deadline:
            rung.skipped += todo
            break
        size = todo[0].message_bytes
        wave = [c for c in todo if c.message_bytes == size][: max(1, train.slots)]
        wave += [c for c in todo if c not in wave][: max(0, train.slots - len(wave))]
        todo = [c for c in todo if c not in wave]
        rung.trained.update(train(wave, steps))
        best = _best_passing(rung.trained, threshold)
        if best is not None and best.message_bytes < bound:
            bound = best.message_bytes
            dropped = [c for c in todo if c.message_bytes > bound]
            if dropped:
                log(f"  {best.label} passes at {steps} steps: {len(dropped)} larger candidate(s) dropped")
            rung.skipped += dropped
            todo = [c for c in todo if c.message_bytes <= bound]
    return rung


def promote(rung: Rung, threshold: float, margin: float, eta: float) -> list[Candidate]:
    """Who trains at the next budget: at most 1/eta of the rung.  Short budgets under-train every point, so
    a candidate *looks* good when it is within ``margin`` (the allowed drop) of the rung's best score (or
    passes outright); the smallest such size bounds the search, its candidates stay, and the rest of the
    places go to the best-scoring smaller messages."""
    scores = {c: t.score for c, t in rung.trained.items() if t.score is not None}
    if not scores:
        return []
    good = min(threshold, max(scores.values()) - margin)
    looks = [c for c, v in scores.items() if v >= good and not rung.trained[c].stuck]
    bound = min((c.message_bytes for c in looks), default=math.inf)
    keep = sorted((c for c in looks if c.message_bytes == bound), key=lambda c: -scores[c])
    room = max(1, math.ceil(len(rung.trained) / eta))
    keep = keep[:room]
    rest = sorted((c for c in scores if c.message_bytes < bound), key=lambda c: (-scores[c], c.order))
    return _order(keep + rest[: max(1 if rest else 0, room - len(keep))])


def successive_halving(cands: Sequence[Candidate], steps: Sequence[int], train: Trainer, threshold: float, *,
                       margin: float, eta: float = 3.0, log: Callable[[str], None] = print,
                       deadline: float | None = None) -> Search:
    """The search of the module docstring over ``cands`` at the budgets ``steps`` (increasing); ``margin``:
    the allowed drop below f, in score units.  When no survivor passes at the full budget, the larger
    messages never tried there follow in order, so a feasible answer is never missed for want of a rung."""
    active = _order(cands)
    rungs: list[Rung] = []
    stopped = None
    for i, s in enumerate(steps):
        log(f"rung {i + 1}/{len(steps)}: {len(active)} candidate(s) at {s} steps")
        rung = run_rung(active, s, train, threshold, log, deadline)
        rungs.append(rung)
        if deadline is not None and time.time() > deadline and (i < len(steps) - 1 or rung.skipped):
            stopped = f"the time budget ran out in rung {i + 1} of {len(steps)} ({s} steps)"
            break
        if i < len(steps) - 1:
            if rung.trained and all(t.stuck for t in rung.trained.values()):
                log(f"  every point is STUCK at {s} steps: this rung ranks by noise; a longer shortest rung "
                    f"(more --steps or fewer --rungs) would tell them apart")
            rung.promoted = promote(rung, threshold, margin, eta)
            active = rung.promoted
    final = rungs[-1]
    if stopped is None and _best_passing(final.trained, threshold) is None:
        top = max((c.message_bytes for c in final.trained), default=0)
        # the same size too: a candidate of the largest size tried there (another cut or kind) may pass
        larger = [c for c in _order(cands) if c.message_bytes >= top and c not in final.trained]
        if larger:
            log(f"no survivor passes at {steps[-1]} steps: {len(larger)} candidate(s) as large or larger follow, "
                f"smallest first")
            extra = run_rung(larger, steps[-1], train, threshold, log, deadline)
            final.trained.update(extra.trained)
            final.skipped += extra.skipped
    return Search(threshold, rungs, _best_passing(final.trained, threshold), stopped)


def exhaustive(cands: Sequence[Candidate], steps: int, train: Trainer, threshold: float) -> Search:
    """Every candidate at the full budget (the reference the search is measured against)."""
    rung = Rung(steps, trained=train(_order(cands), steps))
    return Search(threshold, [rung], _best_passing(rung.trained, threshold))
