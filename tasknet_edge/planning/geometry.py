"""Axis-aligned boxes and exact, vectorised collision checks for a point robot.

An obstacle set is two arrays ``lo``, ``hi`` of shape (..., B, 2) (lower-left and upper-right corners).
A point collides when it lies strictly inside a box; a segment collides when some part of it does
(touching a box's boundary is free, so a path may run along an edge).  Sets of different sizes are
padded with :data:`EMPTY` boxes, which nothing hits, so that many environments check in one call.
"""

from __future__ import annotations

import numpy as np

EMPTY = 1e9  # a padding box at (EMPTY, EMPTY)-(EMPTY, EMPTY): no point or segment in the workspace hits it


def pad_boxes(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2) box arrays padded with empty boxes to (n, 2)."""
    if len(lo) > n:
        raise ValueError(f"{len(lo)} boxes do not fit in {n}")
    pad = np.full((n - len(lo), 2), EMPTY)
    return np.concatenate([lo, pad]), np.concatenate([hi, pad])


def points_collide(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each point (..., 2) is strictly inside any box of its set (..., B, 2): a bool (...)."""
    p = p[..., None, :]
    return np.any(np.all((p > lo) & (p < hi), axis=-1), axis=-1)


def segments_collide(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Whether each segment a -> b (..., 2) passes through the open interior of any box (..., B, 2).

    The slab test (Liang-Barsky): the segment's parameter interval inside each slab, intersected over
    both axes; a collision is a non-empty open overlap with [0, 1].  Exact, unlike checking points
    every 0.01 along the edge as MPNet does.  ``eps`` keeps a segment along a box edge free."""
    a = a[..., None, :]
    d = b[..., None, :] - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - a) / d
        t2 = (hi - a) / d
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    # an axis the segment does not move along: inside that slab for all t (strictly), or never
    flat = d == 0
    inside = (a > lo) & (a < hi)
    tmin = np.where(flat, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(flat, np.where(inside, np.inf, -np.inf), tmax)
    enter = np.maximum(np.max(tmin, axis=-1), 0.0)
    leave = np.minimum(np.min(tmax, axis=-1), 1.0)
    # a positive-length overlap, and one that is really inside (not a corner graze by rounding)
    length = np.linalg.norm(d[..., 0, :], axis=-1)[..., None]
    with np.errstate(invalid="ignore"):  # a point (zero length) collides when strictly inside
        hit = np.where(length > 0, (leave - enter) * length > eps, leave > enter)
    return np.any(hit, axis=-1)


def path_collides(path: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether any edge of a path (K, 2) collides with the boxes (B, 2)."""
    if len(path) < 2:
        return bool(points_collide(path, lo[None], hi[None]).any())
    n = len(path) - 1
    return bool(segments_collide(path[:-1], path[1:], np.broadcast_to(lo, (n, *lo.shape)),
                                 np.broadcast_to(hi, (n, *hi.shape))).any())


def path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def densify(path: np.ndarray, spacing: float) -> np.ndarray:
    """``path`` (K, 2) with every edge cut into equal pieces at most ``spacing`` long (corners kept)."""
    pieces = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        pieces.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(pieces)
