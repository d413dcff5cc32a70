"""The expert planner: exact shortest collision-free paths in 2-D.

For a point robot among axis-aligned boxes the shortest path bends only at box corners, so the
visibility graph over the corners (plus start and goal) with Dijkstra gives the optimum.  The boxes are
inflated by ``margin`` so the expert keeps that clearance (its cost is optimal for the inflated boxes,
within about ``margin`` per bend of the true optimum), and every edge is checked against the inflated
boxes with the exact segment test of :mod:`.geometry`.  A stronger expert than MPNet's RRT*: optimal,
deterministic and fast (one environment's corner graph is built once, for all its start/goal pairs).
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from .envs import BOUND, Environment
from .geometry import points_collide, segments_collide

MARGIN = 0.1


class Expert:
    """Shortest paths in one environment; ``plan(start, goal)`` -> (K, 2) waypoints or None."""

    def __init__(self, env: Environment, margin: float = MARGIN):
        self.lo, self.hi = env.lo - margin, env.hi + margin
        lo, hi = self.lo, self.hi
        corners = np.concatenate([lo, hi, np.stack([lo[:, 0], hi[:, 1]], 1), np.stack([hi[:, 0], lo[:, 1]], 1)])
        keep = np.all(np.abs(corners) <= BOUND, axis=1) & ~points_collide(corners, lo[None], hi[None])
        self.corners = np.unique(corners[keep], axis=0)
        n = len(self.corners)
        self.graph = nx.Graph()
        self.graph.add_nodes_from(range(n))
        i, j = np.triu_indices(n, 1)
        ok = ~self._blocked(self.corners[i], self.corners[j])
        w = np.linalg.norm(self.corners[i] - self.corners[j], axis=1)
        self.graph.add_weighted_edges_from(zip(i[ok].tolist(), j[ok].tolist(), w[ok].tolist(), strict=True))

    def _blocked(self, a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
        out = np.zeros(len(a), dtype=bool)
        for s in range(0, len(a), chunk):  # bounded memory: (chunk, boxes, 2) at a time
            aa, bb = a[s : s + chunk], b[s : s + chunk]
            out[s : s + chunk] = segments_collide(aa, bb, np.broadcast_to(self.lo, (len(aa), *self.lo.shape)),
                                                  np.broadcast_to(self.hi, (len(aa), *self.hi.shape)))
        return out

    def plan(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        """The shortest path start -> goal (start and goal included), None when there is none."""
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        if points_collide(np.stack([start, goal]), self.lo[None], self.hi[None]).any():
            return None
        if not self._blocked(start[None], goal[None])[0]:
            return np.stack([start, goal])
        n, g = len(self.corners), self.graph
        for node, p in ((n, start), (n + 1, goal)):
            free = ~self._blocked(np.broadcast_to(p, self.corners.shape), self.corners)
            d = np.linalg.norm(self.corners - p, axis=1)
            g.add_weighted_edges_from((node, int(k), float(d[k])) for k in np.nonzero(free)[0])
        try:
            nodes = nx.dijkstra_path(g, n, n + 1)
        except nx.NetworkXNoPath:
            return None
        finally:  # the corner graph is shared by every query in this environment
            g.remove_nodes_from((n, n + 1))
        pts = np.concatenate([self.corners, start[None], goal[None]])
        return pts[nodes]
