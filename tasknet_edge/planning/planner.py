"""MPNet's neural planning, batched over many problems, and its metrics.

:func:`plan_batch` runs MPNet's algorithm for B problems at once (one network call per step for all
problems still open):

1. **Bidirectional neural planning** (at most ``max_steps`` = 80 steps): a path grows from the start
   and one from the goal, the network predicting each next waypoint towards the other path's end; the
   two alternate, and planning stops as soon as their ends see each other (a collision-free edge).
2. **Lazy vertex contraction**: waypoints are skipped wherever an earlier one sees a later one directly.
3. **Feasibility and replanning** (at most ``replans`` rounds): waypoints inside obstacles are dropped
   and every colliding edge is planned again by step 1 between its ends (dropout stays on, so a replan
   samples another path), then contracted again.

Every edge is collision-checked exactly (:mod:`.geometry`).  A problem succeeds only when its final
path joins start to goal with no colliding edge; there is no classical-planner fallback (MPNet's RRT*
fallback would hide the network's failures).  ``step`` is any function (z, current, goal) -> next for
batches, so a deployed server (ONNX) plans with the same code as PyTorch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .geometry import path_length, points_collide, segments_collide

Step = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # (z, current, goal) -> next, batched


def _sees(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return ~segments_collide(a, b, lo, hi)


def bidirectional(step: Step, z: np.ndarray, start: np.ndarray, goal: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, max_steps: int = 80) -> list[np.ndarray | None]:
    """Step 1 for B problems: a path (K, 2) from start to goal per problem, None where the trees did not
    meet within ``max_steps`` (the waypoints themselves are not checked here; step 3 does that)."""
    b = len(start)
    trees = [np.zeros((b, max_steps + 2, 2)), np.zeros((b, max_steps + 2, 2))]
    trees[0][:, 0], trees[1][:, 0] = start, goal
    size = [np.ones(b, dtype=np.int64), np.ones(b, dtype=np.int64)]
    open_ = ~_sees(start, goal, lo, hi)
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
        met = _sees(new, tgt, lo[idx], hi[idx])
        open_[idx[met]] = False
    out: list[np.ndarray | None] = []
    for i in range(b):
        if open_[i]:
            out.append(None)
        else:
            out.append(np.concatenate([trees[0][i, : size[0][i]], trees[1][i, : size[1][i]][::-1]]))
    return out


def contract(path: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Lazy vertex contraction: from each kept waypoint jump to the farthest later one it sees."""
    keep = [0]
    i = 0
    n = len(path)
    while i < n - 1:
        later = np.arange(i + 1, n)
        ok = _sees(np.broadcast_to(path[i], (len(later), 2)), path[later], np.broadcast_to(lo, (len(later), *lo.shape)),
                   np.broadcast_to(hi, (len(later), *hi.shape)))
        i = int(later[ok][-1]) if ok.any() else i + 1
        keep.append(i)
    return path[keep]


def _bad_edges(path: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    n = len(path) - 1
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


def _succeeded(paths: list[np.ndarray | None], start: np.ndarray, goal: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> np.ndarray:
    return np.array([p is not None and len(p) >= 2 and not _bad_edges(p, lo[i], hi[i]).any()
                     and np.allclose(p[0], start[i]) and np.allclose(p[-1], goal[i])
                     for i, p in enumerate(paths)], dtype=bool)


def plan_batch(step: Step, z: np.ndarray, start: np.ndarray, goal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               max_steps: int = 80, replans: int = 10) -> PlanResult:
    """MPNet's planning (steps 1-3 of the module docstring) for B problems; ``z`` (B, E) the obstacle
    embedding each problem's planner reads, ``lo``/``hi`` (B, boxes, 2) the obstacles it is checked on."""
    b = len(start)
    paths = bidirectional(step, z, start, goal, lo, hi, max_steps)
    paths = [None if p is None else contract(p, lo[i], hi[i]) for i, p in enumerate(paths)]
    first = _succeeded(paths, start, goal, lo, hi)
    used = np.zeros(b, dtype=np.int64)
    for _round in range(replans):
        edges: list[tuple[int, int]] = []  # (problem, edge index) to plan again
        for i, p in enumerate(paths):
            if p is None:
                continue
            p = _drop_colliding_waypoints(p, lo[i], hi[i])
            paths[i] = p
            edges += [(i, int(k)) for k in np.nonzero(_bad_edges(p, lo[i], hi[i]))[0]]
        if not edges:
            break
        who = np.array([i for i, _ in edges])
        a = np.stack([paths[i][k] for i, k in edges])
        c = np.stack([paths[i][k + 1] for i, k in edges])
        sub = bidirectional(step, z[who], a, c, lo[who], hi[who], max_steps)
        by_problem: dict[int, dict[int, np.ndarray]] = {}
        for (i, k), s in zip(edges, sub, strict=True):
            if s is not None:
                by_problem.setdefault(i, {})[k] = s
        for i in set(who.tolist()):
            used[i] += 1
            fixes = by_problem.get(i, {})
            p = paths[i]
            parts = [p[:1]]
            for k in range(len(p) - 1):
                parts.append(fixes[k][1:] if k in fixes else p[k + 1 : k + 2])
            paths[i] = contract(np.concatenate(parts), lo[i], hi[i])
    success = _succeeded(paths, start, goal, lo, hi)
    cost = np.array([path_length(p) if ok else np.nan for p, ok in zip(paths, success, strict=True)])
    return PlanResult(paths, success, cost, used, first)


def metrics(result: PlanResult, expert_cost: np.ndarray) -> dict[str, Any]:
    """Success rate (final and first plans), and path cost relative to the expert's over the successful
    problems (mean ratio; None where none succeeded)."""
    ok = result.success
    ratio = result.cost[ok] / expert_cost[ok]
    return {"success_rate": float(ok.mean()) if len(ok) else 0.0,
            "first_plan_success": float(result.first_success.mean()) if len(ok) else 0.0,
            "cost_ratio": float(ratio.mean()) if ok.any() else None,
            "cost_ratio_p95": float(np.percentile(ratio, 95)) if ok.any() else None,
            "problems": int(len(ok)), "mean_replans": float(result.replans.mean()) if len(ok) else 0.0}


def ratio_text(ratio: float | None) -> str:
    """A cost ratio for a log line ("-" where no path succeeded)."""
    return "-" if ratio is None else f"{ratio:.4f}"
