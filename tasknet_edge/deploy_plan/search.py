"""Successive halving over the feasible candidates, smallest messages first, stopping as soon as the
smallest message within the accuracy budget is established.

Rungs train at growing budgets (optimizer steps; the last is the full one); the sweep trainer runs a short
rung as the first steps of the full budget's schedule and resumes a promoted point from there, so a point is
never trained twice.  A short rung counts its steps after the reconstruction-only warm-up: during the
warm-up a codec trained from scratch sits at chance, so a rung that ends there ranks noise.

Within a rung, candidates train in waves in order of message bytes.  At the full budget, once one *passes*
(its validation score reaches the threshold) every larger message is dropped: more training rarely makes a
point worse, so a larger message can no longer be the answer.  A short rung first trains its yardsticks, the
largest message of each family (cut and kind), then goes smallest first and stops at the first size that
*looks good* (past chance and within the allowed drop of the rung's best: a short budget under-trains every
point); a family whose largest message is at chance there trains no smaller one (unless every family is at
chance).  Between rungs the looking-good candidates of the smallest such size stay, and the best-scoring
smaller messages past chance fill the rest of the 1/eta that continue; nothing larger could be promoted, so
nothing larger trains.  At the full budget the smallest passing candidate is the choice.  When none passes,
the candidates as large or larger that no rung has ruled out (at chance, or smaller than the size that
looked good and not promoted) go through another pass of the same halving, so the fallback costs rungs,
not a sweep.

Scores are "higher is better" (accuracy, or minus the task loss); the threshold is f's validation score
less the allowed drop; ``floor`` is the score of a point that learned nothing (a classifier's stuck level).
A STUCK point never passes and never continues.  The trainer is any callable, so a test can give known
accuracies; the plan's trains sweep points (:class:`tasknet_edge.deploy_plan.trainer.SweepTrainer`).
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
    (it never passes nor continues), and what it cost."""

    score: float | None
    train_seconds: float
    steps: int
    stuck: bool = False
    run_dir: str | None = None
    reused: bool = False  # trained this far already (an earlier plan or rung): no training now
    metrics: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    cpu_seconds: float = 0.0
    wire: dict[str, Any] | None = field(default=None, compare=False)  # bytes measured after training (.wire)


class Trainer(Protocol):
    slots: int

    def __call__(self, cands: list[Candidate], steps: int) -> dict[Candidate, Trained]: ...


@dataclass
class Rung:
    steps: int
    trained: dict[Candidate, Trained] = field(default_factory=dict)
    skipped: list[Candidate] = field(default_factory=list)  # larger than a passing (looking-good) message
    promoted: list[Candidate] = field(default_factory=list)
    ruled_out: list[Candidate] = field(default_factory=list)  # at chance, or judged here and not promoted


@dataclass(frozen=True)
class Bar:
    """What a point is judged against: the passing ``threshold``, the allowed drop ``margin`` (score units),
    ``eta`` and the ``floor`` below which a score is chance (None: the task has no such level)."""

    threshold: float
    margin: float
    eta: float = 3.0
    floor: float | None = None


@dataclass
class Search:
    threshold: float
    rungs: list[Rung]
    choice: Candidate | None
    stopped: str | None = None  # why the search ended before its last rung (the time budget)
    passes: int = 1  # halving passes (more than one: no survivor of the first passed)

    def final(self) -> dict[Candidate, Trained]:
        """What the deepest rung trained (the full budget unless the search was stopped early)."""
        return self.rungs[-1].trained if self.rungs else {}


def budgets(full_steps: int, rungs: int, eta: float, warmup: int = 0) -> list[int]:
    """``rungs`` budgets ending at ``full_steps``: the ``warmup`` steps, then each rung ``eta`` times the
    previous one's share of the steps after the warm-up (at least 1 step)."""
    after = max(0, full_steps - warmup)
    return [min(full_steps, warmup + max(1, round(after / eta ** (rungs - 1 - i)))) for i in range(rungs)]


def passes(t: Trained | None, threshold: float) -> bool:
    """Within the accuracy budget, and (bytes measured after training) still fitting the link."""
    fits = t is not None and (t.wire is None or t.wire["fits"])
    return fits and not t.stuck and t.score is not None and t.score >= threshold


def learned(t: Trained, floor: float | None) -> bool:
    """Past chance: not STUCK and scoring at least ``floor``."""
    return not t.stuck and t.score is not None and (floor is None or t.score >= floor)


def _order(cands: Sequence[Candidate]) -> list[Candidate]:
    return sorted(cands, key=lambda c: c.order)


def _family(c: Candidate) -> tuple[str, str]:
    return c.cut_name, c.message


def _best_passing(trained: dict[Candidate, Trained], threshold: float) -> Candidate | None:
    """The smallest passing message; among equal sizes the best score."""
    ok = [c for c, t in trained.items() if passes(t, threshold)]
    return min(ok, key=lambda c: (c.message_bytes, -(trained[c].score or 0.0), c.cut_name)) if ok else None


def _alive(trained: dict[Candidate, Trained], floor: float | None) -> dict[Candidate, float]:
    """The scores past chance; every score when none is (nothing else to rank)."""
    scores = {c: t.score for c, t in trained.items() if t.score is not None}
    alive = {c: v for c, v in scores.items() if learned(trained[c], floor)}
    return alive or scores


def _best(trained: dict[Candidate, Trained], floor: float | None) -> float:
    return max(_alive(trained, floor).values(), default=-math.inf)


def looks_good(trained: dict[Candidate, Trained], bar: Bar, best: float = -math.inf) -> list[Candidate]:
    """The points of a short rung within the allowed drop of its best (``best``: the best an earlier pass saw
    at this budget, when higher; when none is within the drop of that, of this rung's own), or passing."""
    scores = _alive(trained, bar.floor)
    if not scores:
        return []
    top = max(scores.values())
    for ref in (max(top, best), top):
        looks = [c for c, v in scores.items() if v >= min(bar.threshold, ref - bar.margin)]
        if looks:
            return looks
    return []


def _bound(trained: dict[Candidate, Trained], bar: Bar, short: bool, best: float = -math.inf) -> float:
    """The smallest size that passes (the full budget) or looks good (a short rung)."""
    if not short:
        first = _best_passing(trained, bar.threshold)
        return first.message_bytes if first is not None else math.inf
    return min((c.message_bytes for c in looks_good(trained, bar, best)), default=math.inf)


def _train(rung: Rung, wave: list[Candidate], train: Trainer, known: dict[Candidate, Trained]) -> None:
    """Train ``wave`` into ``rung``; what an earlier pass trained at this budget is taken as it is."""
    rung.trained.update({c: known[c] for c in wave if c in known})
    new = [c for c in wave if c not in known]
    if new:
        rung.trained.update(train(new, rung.steps))


def _yardsticks(rung: Rung, todo: list[Candidate], train: Trainer, bar: Bar, known: dict[Candidate, Trained],
                log: Callable[[str], None]) -> list[Candidate]:
    """A short rung's first wave: the largest message of each family; returns what is left to train (the
    families whose largest message is at chance are ruled out, unless every family is)."""
    refs = _order(list({_family(c): c for c in todo}.values()))  # todo ascends: the last of a family is its largest
    _train(rung, refs, train, known)
    dead = {_family(c) for c in refs if not learned(rung.trained[c], bar.floor)}
    if len(dead) == len(refs):
        dead = set()
    out = [c for c in todo if _family(c) in dead and c not in rung.trained]
    if out:
        log(f"  {len(out)} candidate(s) not trained at {rung.steps} steps: the largest message of their cut and "
            f"kind is at chance there")
        rung.ruled_out += out + [c for c in refs if _family(c) in dead]
    return [c for c in todo if c not in rung.trained and _family(c) not in dead]


def run_rung(active: list[Candidate], steps: int, train: Trainer, bar: Bar, log: Callable[[str], None],
             deadline: float | None = None, *, short: bool = False,
             known: dict[Candidate, Trained] | None = None) -> Rung:
    """Train ``active`` at ``steps`` in waves of ``train.slots``, smallest first (a ``short`` rung: after its
    yardsticks); stop at the first size that passes (looks good; the rest of that size still trains, so ties
    are compared).  ``known``: points trained at this budget by an earlier pass, not trained again."""
    rung, known = Rung(steps), known or {}
    best = _best(known, bar.floor)
    todo = _order(active)
    if short and todo and (deadline is None or time.time() <= deadline):
        todo = _yardsticks(rung, todo, train, bar, known, log)
    bound = math.inf
    while True:
        found = _bound(rung.trained, bar, short, best)
        if found < bound:
            bound = found
            dropped = [c for c in todo if c.message_bytes > bound]
            if dropped:
                log(f"  a {bound} B message {'looks good' if short else 'passes'} at {steps} steps: "
                    f"{len(dropped)} larger candidate(s) dropped")
            rung.skipped += dropped
            todo = [c for c in todo if c.message_bytes <= bound]
        if not todo:
            return rung
        if deadline is not None and time.time() > deadline:
            rung.skipped += todo
            return rung
        size = todo[0].message_bytes
        wave = [c for c in todo if c.message_bytes == size][: max(1, train.slots)]
        wave += [c for c in todo if c not in wave][: max(0, train.slots - len(wave))]
        todo = [c for c in todo if c not in wave]
        _train(rung, wave, train, known)


def promote(rung: Rung, threshold: float, margin: float, eta: float, floor: float | None = None,
            best: float = -math.inf) -> list[Candidate]:
    """Who trains at the next budget: at most 1/eta of the rung.  Short budgets under-train every point, so
    a candidate past chance *looks* good when it is within ``margin`` (the allowed drop) of the rung's best
    score (``best``: an earlier pass's at this budget, when higher) or passes outright; the smallest such size
    bounds the search, its candidates stay, and the places left go to the best-scoring smaller messages past
    chance (at chance: only when every point is)."""
    bar = Bar(threshold, margin, eta, floor)
    scores = _alive(rung.trained, floor)
    looks = looks_good(rung.trained, bar, best)
    if not looks:
        return []
    bound = min(c.message_bytes for c in looks)
    room = max(1, math.ceil(len(rung.trained) / eta))
    keep = sorted((c for c in looks if c.message_bytes == bound), key=lambda c: -scores[c])[:room]
    rest = sorted((c for c in scores if c.message_bytes < bound), key=lambda c: (-scores[c], c.order))
    return _order(keep + rest[: room - len(keep)])


def _judged(rung: Rung, bar: Bar, best: float) -> list[Candidate]:
    """What a short rung rules out: its points at chance and its smaller messages not promoted (larger ones
    trained only as yardsticks, and those of the looking-good size, are not judged)."""
    scores = _alive(rung.trained, bar.floor)
    bound = min((c.message_bytes for c in looks_good(rung.trained, bar, best)), default=math.inf)
    return [c for c in rung.trained if c not in rung.promoted and (c not in scores or c.message_bytes < bound)]


def _merge(into: Rung, rung: Rung) -> None:
    into.trained.update(rung.trained)
    for name in ("skipped", "promoted", "ruled_out"):
        getattr(into, name).extend(c for c in getattr(rung, name) if c not in getattr(into, name))


def halving_pass(cands: list[Candidate], steps: Sequence[int], train: Trainer, bar: Bar, rungs: list[Rung],
                 log: Callable[[str], None], deadline: float | None = None) -> str | None:
    """One pass of successive halving over ``cands``, merged into ``rungs`` (one per budget, what earlier
    passes trained there reused); returns why it stopped early (the time budget) or None."""
    active = cands
    for i, s in enumerate(steps):
        short = i < len(steps) - 1
        log(f"rung {i + 1}/{len(steps)}: {len(active)} candidate(s) at {s} steps")
        best = _best(rungs[i].trained, bar.floor)
        rung = run_rung(active, s, train, bar, log, deadline, short=short, known=rungs[i].trained)
        if short:
            if rung.trained and not any(learned(t, bar.floor) for t in rung.trained.values()):
                log(f"  every point is at chance at {s} steps: this rung ranks by noise; a longer shortest rung "
                    f"(more --steps or fewer --rungs) would tell them apart")
            rung.promoted = promote(rung, bar.threshold, bar.margin, bar.eta, bar.floor, best)
            rung.ruled_out += _judged(rung, bar, best)
            active = rung.promoted
        _merge(rungs[i], rung)
        if deadline is not None and time.time() > deadline and (short or rung.skipped):
            return f"the time budget ran out in rung {i + 1} of {len(steps)} ({s} steps)"
    return None


def successive_halving(cands: Sequence[Candidate], steps: Sequence[int], train: Trainer, threshold: float, *,
                       margin: float, eta: float = 3.0, log: Callable[[str], None] = print,
                       deadline: float | None = None, floor: float | None = None) -> Search:
    """The search of the module docstring over ``cands`` at the budgets ``steps`` (increasing); ``margin``:
    the allowed drop below f, in score units; ``floor``: a score of chance (None: no such level)."""
    bar = Bar(threshold, margin, eta, floor)
    rungs = [Rung(s) for s in steps]
    left, stopped, n = _order(cands), None, 0
    while left and stopped is None:
        n += 1
        before = len(rungs[-1].trained)
        stopped = halving_pass(left, steps, train, bar, rungs, log, deadline)
        final = rungs[-1]
        if stopped or _best_passing(final.trained, threshold) is not None or len(final.trained) == before:
            break
        top = max(c.message_bytes for c in final.trained)
        out = {c for r in rungs for c in r.ruled_out}
        # the same size too: a candidate of the largest size tried there (another cut or kind) may pass
        left = [c for c in _order(cands) if c.message_bytes >= top and c not in final.trained and c not in out]
        if left:
            log(f"no survivor passes at {steps[-1]} steps: {len(left)} candidate(s) as large or larger follow, "
                f"another pass of successive halving")
    kept = [r for r in rungs if r.trained or r.skipped]
    return Search(threshold, kept, _best_passing(kept[-1].trained, threshold) if kept else None, stopped, n)


def exhaustive(cands: Sequence[Candidate], steps: int, train: Trainer, threshold: float) -> Search:
    """Every candidate at the full budget (the reference the search is measured against)."""
    rung = Rung(steps, trained=train(_order(cands), steps))
    return Search(threshold, [rung], _best_passing(rung.trained, threshold))
