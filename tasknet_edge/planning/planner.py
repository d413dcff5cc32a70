"""MPNet's neural planning, batched over many problems, and its metrics.

:func:`plan_batch` runs MPNet's algorithm for B problems at once (one network call per step for all
problems still open):

1. **Bidirectional neural planning** (at most ``max_steps`` = 80 steps): a path grows from the start
   and one from the goal, the network predicting each next waypoint towards the other path's end; the
   two alternate, and planning stops as soon as their ends see each other (a collision-free edge).
2. **Lazy vertex contraction**: waypoints are skipped wherever an earlier one sees a later one directly.
3. **Feasibility and replanning** (at most ``replans`` rounds): waypoints inside obstacles are dropped
   and every colliding edge is planned again by step 1 between its ends (dropout stays on, so a replan
   samples another path; :attr:`Loop.explore` adds Gaussian noise to the replans' proposals), then
   contracted again.
4. **Shortcutting** (:attr:`Loop.shortcut`, ours, not MPNet's): a successful path's edges are cut into
   points that far apart and the shortest chain of mutually visible points in path order is kept
   (:func:`shortcut`): contraction at the vertices alone keeps a detour's corners.  Then
   :attr:`Loop.pull` rounds of **string pulling** (:func:`pull`, ours): each inner vertex moves towards
   the line of its neighbours as far as its two edges stay free, which takes it onto the box corner.
5. **Best of K** (:attr:`Loop.samples`, ours, not MPNet's): steps 1-4 run K times per problem, K
   independent dropout samples batched (one network call per step for all K x B problems), and the
   shortest successful path is kept: which side of a box a path goes round is a sample's choice.

Every edge is collision-checked exactly (:mod:`.geometry`) and each problem's checks are counted.  A
problem succeeds only when its final path joins start to goal with no colliding edge; there is no
classical-planner fallback (MPNet's RRT* fallback would hide the network's failures).  ``step`` is any
function (z, current, goal) -> next for batches, so a deployed server (ONNX) plans with the same code as
PyTorch, and every planner (uncompressed, tasknet, task-agnostic, no code at all) with the same loop.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .geometry import densify, path_length, points_collide, segments_collide

Step = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # (z, current, goal) -> next, batched


@dataclass(frozen=True)
class Loop:
    """The planning loop's settings, the same for every planner that is compared."""

    max_steps: int = 80  # bidirectional steps per (re)plan
    replans: int = 10  # replanning rounds
    explore: float = 0.0  # std (workspace units) of Gaussian noise on the replans' proposals
    shortcut: float | None = None  # spacing of the points a successful path is shortcut over (None: off)
    pull: int = 0  # string-pulling rounds after the shortcut
    samples: int = 1  # K: plans per problem, the shortest successful one kept
    seed: int = 0  # the exploration noise

    def __post_init__(self) -> None:
        if self.samples < 1 or self.pull < 0 or self.max_steps < 1 or self.replans < 0:
            raise ValueError(f"a planning loop needs samples >= 1, pull >= 0, max_steps >= 1, replans >= 0: {self}")


MPNET_LOOP = Loop()  # MPNet's own loop: no exploration noise, no shortcut, one plan per problem


def _sees(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, checks: np.ndarray | None = None,
          who: np.ndarray | int | None = None) -> np.ndarray:
    """Whether each segment a -> b is free; counts one check per segment into ``checks[who]``."""
    if checks is not None:
        np.add.at(checks, np.arange(len(a)) if who is None else who, 1)
    return ~segments_collide(a, b, lo, hi)


def bidirectional(step: Step, z: np.ndarray, start: np.ndarray, goal: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, max_steps: int = 80, checks: np.ndarray | None = None) -> list[np.ndarray | None]:
    """Step 1 for B problems: a path (K, 2) from start to goal per problem, None where the trees did not
    meet within ``max_steps`` (the waypoints themselves are not checked here; step 3 does that).
    ``checks`` (B,) counts each problem's collision checks."""
    b = len(start)
    trees = [np.zeros((b, max_steps + 2, 2)), np.zeros((b, max_steps + 2, 2))]
    trees[0][:, 0], trees[1][:, 0] = start, goal
    size = [np.ones(b, dtype=np.int64), np.ones(b, dtype=np.int64)]
    open_ = ~_sees(start, goal, lo, hi, checks)
    rows = np.arange(b)
    for t in range(max_steps):
        idx = rows[open_]
        if len(idx) == 0:
            break
        grow, other = trees[t % 2], trees[1 - t % 2]
        n_grow, n_other = size[t % 2], size[1 - t % 2]
        cur, tgt = grow[idx, n_grow[idx] - 1], other[idx, n_other[idx] - 1]
        new = np.asarray(step(z[idx], cur, tgt), dtype=np.float64)
        grow[idx, n_grow[idx]] = new
        n_grow[idx] += 1
        met = _sees(new, tgt, lo[idx], hi[idx], checks, idx)
        open_[idx[met]] = False
    out: list[np.ndarray | None] = []
    for i in range(b):
        if open_[i]:
            out.append(None)
        else:
            out.append(np.concatenate([trees[0][i, : size[0][i]], trees[1][i, : size[1][i]][::-1]]))
    return out


def contract(path: np.ndarray, lo: np.ndarray, hi: np.ndarray, checks: np.ndarray | None = None,
             who: int = 0) -> np.ndarray:
    """Lazy vertex contraction: from each kept waypoint jump to the farthest later one it sees (its
    collision checks counted into ``checks[who]``)."""
    keep = [0]
    i = 0
    n = len(path)
    while i < n - 1:
        later = np.arange(i + 1, n)
        ok = _sees(np.broadcast_to(path[i], (len(later), 2)), path[later], np.broadcast_to(lo, (len(later), *lo.shape)),
                   np.broadcast_to(hi, (len(later), *hi.shape)), checks, np.full(len(later), who))
        i = int(later[ok][-1]) if ok.any() else i + 1
        keep.append(i)
    return path[keep]


def shortcut(path: np.ndarray, lo: np.ndarray, hi: np.ndarray, spacing: float, checks: np.ndarray | None = None,
             who: int = 0) -> np.ndarray:
    """The shortest path through ``path``'s points every ``spacing`` units, taken in order, whose edges
    are all free: a shortest path over the visibility DAG of those points (every pair checked)."""
    pts = densify(path, spacing)
    n = len(pts)
    i, j = np.triu_indices(n, 1)
    free = _sees(pts[i], pts[j], np.broadcast_to(lo, (len(i), *lo.shape)), np.broadcast_to(hi, (len(i), *hi.shape)),
                 checks, np.full(len(i), who))
    w = np.full((n, n), np.inf)
    w[i[free], j[free]] = np.linalg.norm(pts[j[free]] - pts[i[free]], axis=1)
    dist, prev = np.full(n, np.inf), np.zeros(n, dtype=np.int64)
    dist[0] = 0.0
    for k in range(1, n):  # points in path order: every edge goes forwards, so one pass is exact
        c = dist[:k] + w[:k, k]
        prev[k] = int(np.argmin(c))
        dist[k] = c[prev[k]]
    keep = [n - 1]
    while keep[-1] != 0:
        keep.append(int(prev[keep[-1]]))
    return pts[keep[::-1]]


PULL_FRACTIONS = (1.0, 0.5, 0.25, 0.125)  # of the way to the neighbours' line a vertex tries to move


def pull(paths: list[np.ndarray], lo: np.ndarray, hi: np.ndarray, rounds: int, checks: np.ndarray | None = None,
         who: np.ndarray | None = None) -> list[np.ndarray]:
    """String pulling of many paths at once (path j checked on ``lo[j]``/``hi[j]``, its checks counted
    into ``checks[who[j]]``): ``rounds`` times, every other inner vertex (odd, then even ones: no two
    moved together are neighbours) moves to the first free candidate of: the largest of
    :data:`PULL_FRACTIONS` of the way to its foot on the segment between its neighbours, else of the way
    along one of its edges towards a neighbour (which slides it round a box corner).  Every such move
    shortens the path (the length through a vertex is convex along the move and least at the foot; a
    slide along an edge shortens it by the triangle inequality)."""
    if not paths:
        return []
    sizes = np.array([len(q) for q in paths])
    p = np.concatenate(paths)
    pid = np.repeat(np.arange(len(paths)), sizes)
    pos = np.arange(len(p)) - np.repeat(np.cumsum(sizes) - sizes, sizes)  # index within its path
    inner = (pos > 0) & (pos < sizes[pid] - 1)
    owner = pid if who is None else np.asarray(who)[pid]
    for _ in range(rounds):
        for parity in (1, 0):
            idx = np.nonzero(inner & (pos % 2 == parity))[0]
            a, v, c = p[idx - 1], p[idx], p[idx + 1]
            d = c - a
            t = np.clip(np.einsum("ij,ij->i", v - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0, 1)
            left = np.ones(len(idx), dtype=bool)  # vertices still to move
            for target, f in itertools.product((a + t[:, None] * d, c, a), PULL_FRACTIONS):
                k = np.nonzero(left)[0]
                if not len(k):
                    break
                cand = v[k] + f * (target[k] - v[k])
                box = (lo[pid[idx[k]]], hi[pid[idx[k]]])
                ok = _sees(a[k], cand, *box, checks, owner[idx[k]]) & _sees(cand, c[k], *box, checks, owner[idx[k]])
                p[idx[k[ok]]] = cand[ok]
                left[k[ok]] = False
    return np.split(p, np.cumsum(sizes)[:-1])


def _bad_edges(path: np.ndarray, lo: np.ndarray, hi: np.ndarray, checks: np.ndarray | None = None,
               who: int = 0) -> np.ndarray:
    n = len(path) - 1
    if checks is not None:
        checks[who] += n
    return segments_collide(path[:-1], path[1:], np.broadcast_to(lo, (n, *lo.shape)), np.broadcast_to(hi, (n, *hi.shape)))


def _drop_colliding_waypoints(path: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    inside = points_collide(path, lo[None], hi[None])
    inside[[0, -1]] = False
    return path[~inside]


@dataclass
class PlanResult:
    paths: list[np.ndarray | None]  # the final path per problem (None: the bidirectional search never met)
    success: np.ndarray  # (B,) bool: a path start -> goal with no colliding edge
    cost: np.ndarray  # (B,) path length (nan where no success)
    replans: np.ndarray  # (B,) replanning rounds used
    first_success: np.ndarray  # (B,) bool: the first plan (contracted, before any replanning) succeeded
    checks: np.ndarray  # (B,) collision checks (one edge against the obstacle set) the problem used


def _succeeded(paths: list[np.ndarray | None], start: np.ndarray, goal: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> np.ndarray:
    return np.array([p is not None and len(p) >= 2 and not _bad_edges(p, lo[i], hi[i]).any()
                     and np.allclose(p[0], start[i]) and np.allclose(p[-1], goal[i])
                     for i, p in enumerate(paths)], dtype=bool)


def _explore(step: Step, sigma: float, seed: int) -> Step:
    """``step`` with Gaussian noise of std ``sigma`` on its proposals (the replans' exploration)."""
    if sigma <= 0:
        return step
    rng = np.random.default_rng(seed)
    return lambda z, cur, goal: np.asarray(step(z, cur, goal), dtype=np.float64) + sigma * rng.standard_normal(cur.shape)


def _replan_round(step: Step, z: np.ndarray, paths: list[np.ndarray | None], lo: np.ndarray, hi: np.ndarray,
                  max_steps: int, checks: np.ndarray) -> list[int]:
    """One round of step 3 over every open problem: drop waypoints inside obstacles, plan each colliding
    edge again between its ends, splice the new pieces in and contract.  Returns the problems replanned."""
    edges: list[tuple[int, int]] = []  # (problem, edge index) to plan again
    for i, p in enumerate(paths):
        if p is None:
            continue
        p = _drop_colliding_waypoints(p, lo[i], hi[i])
        paths[i] = p
        edges += [(i, int(k)) for k in np.nonzero(_bad_edges(p, lo[i], hi[i], checks, i))[0]]
    if not edges:
        return []
    who = np.array([i for i, _ in edges])
    a = np.stack([paths[i][k] for i, k in edges])
    c = np.stack([paths[i][k + 1] for i, k in edges])
    sub_checks = np.zeros(len(edges), dtype=np.int64)
    sub = bidirectional(step, z[who], a, c, lo[who], hi[who], max_steps, sub_checks)
    np.add.at(checks, who, sub_checks)
    by_problem: dict[int, dict[int, np.ndarray]] = {}
    for (i, k), s in zip(edges, sub, strict=True):
        if s is not None:
            by_problem.setdefault(i, {})[k] = s
    replanned = sorted(set(who.tolist()))
    for i in replanned:
        fixes = by_problem.get(i, {})
        p = paths[i]
        parts = [p[:1]]
        for k in range(len(p) - 1):
            parts.append(fixes[k][1:] if k in fixes else p[k + 1 : k + 2])
        paths[i] = contract(np.concatenate(parts), lo[i], hi[i], checks, i)
    return replanned


def _plan_once(step: Step, z: np.ndarray, start: np.ndarray, goal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               loop: Loop) -> PlanResult:
    """Steps 1-4 of the module docstring for B problems, one plan each."""
    b = len(start)
    checks = np.zeros(b, dtype=np.int64)
    paths = bidirectional(step, z, start, goal, lo, hi, loop.max_steps, checks)
    paths = [None if p is None else contract(p, lo[i], hi[i], checks, i) for i, p in enumerate(paths)]
    first = _succeeded(paths, start, goal, lo, hi)
    used = np.zeros(b, dtype=np.int64)
    replan_step = _explore(step, loop.explore, loop.seed)
    for _round in range(loop.replans):
        replanned = _replan_round(replan_step, z, paths, lo, hi, loop.max_steps, checks)
        if not replanned:
            break
        used[replanned] += 1
    success = _succeeded(paths, start, goal, lo, hi)
    done = np.nonzero(success)[0]
    if loop.shortcut:
        for i in done:
            paths[i] = shortcut(paths[i], lo[i], hi[i], loop.shortcut, checks, i)
    if loop.pull:
        for i, q in zip(done, pull([paths[i] for i in done], lo[done], hi[done], loop.pull, checks, done), strict=True):
            paths[i] = q
    cost = np.array([path_length(p) if ok else np.nan for p, ok in zip(paths, success, strict=True)])
    return PlanResult(paths, success, cost, used, first, checks)


def plan_batch(step: Step, z: np.ndarray, start: np.ndarray, goal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               loop: Loop = MPNET_LOOP) -> PlanResult:
    """MPNet's planning (steps 1-5 of the module docstring) for B problems; ``z`` (B, E) the obstacle
    embedding each problem's planner reads, ``lo``/``hi`` (B, boxes, 2) the obstacles it is checked on.
    With K = ``loop.samples`` > 1 the K copies of the batch plan as one batch of K x B (copy k of problem i
    at row k * B + i) and each problem keeps its shortest successful path; its first plan succeeds when any
    of its K first plans did, its checks are the K plans' sum and its replanning rounds their most."""
    k, b = loop.samples, len(start)
    if k == 1:
        return _plan_once(step, z, start, goal, lo, hi, loop)
    rep = lambda a: np.concatenate([a] * k)  # noqa: E731
    r = _plan_once(step, rep(z), rep(start), rep(goal), rep(lo), rep(hi), loop)
    cost = np.where(r.success, r.cost, np.inf).reshape(k, b)
    best = np.argmin(cost, axis=0)  # each problem's shortest successful copy (copy 0 where none succeeded)
    rows = best * b + np.arange(b)
    success = r.success.reshape(k, b).any(axis=0)
    return PlanResult([r.paths[j] for j in rows], success, np.where(success, r.cost[rows], np.nan),
                      r.replans.reshape(k, b).max(axis=0), r.first_success.reshape(k, b).any(axis=0),
                      r.checks.reshape(k, b).sum(axis=0))


def metrics(result: PlanResult, expert_cost: np.ndarray) -> dict[str, Any]:
    """Success rate (final and first plans), and path cost relative to the expert's over the successful
    problems (mean ratio; None where none succeeded)."""
    ok = result.success
    ratio = result.cost[ok] / expert_cost[ok]
    return {"success_rate": float(ok.mean()) if len(ok) else 0.0,
            "first_plan_success": float(result.first_success.mean()) if len(ok) else 0.0,
            "cost_ratio": float(ratio.mean()) if ok.any() else None,
            "cost_ratio_p95": float(np.percentile(ratio, 95)) if ok.any() else None,
            "problems": int(len(ok)), "mean_replans": float(result.replans.mean()) if len(ok) else 0.0,
            "mean_checks": float(result.checks.mean()) if len(ok) else 0.0}


def ratio_text(ratio: float | None) -> str:
    """A cost ratio for a log line ("-" where no path succeeded)."""
    return "-" if ratio is None else f"{ratio:.4f}"
