"""Seeded planning environments: MPNet's simple-2D and out-of-domain (SYNTHETIC Mars-like) obstacles.

Every environment is a pure function of its integer seed (and the generator version), so splits are
disjoint seed ranges and any environment can be regenerated alone.

* **simple-2D** (MPNet's): 7 axis-aligned 5 x 5 boxes with centres uniform in the workspace
  [-20, 20]^2 (boxes may overlap, as in MPNet); the obstacle cloud is 200 points uniform in each box,
  box by box, 1,400 points = 2,800 network inputs.
* **mars** (out of domain, SYNTHETIC): a seeded Mars-like height field (fractal relief plus craters
  with raised rims, on a 40 x 40 grid of 1-unit cells); the obstacles are the cells steeper than
  30 degrees, and the cloud is 1,400 points uniform over those cells.  A different shape family from
  the training boxes: many small cells in curved, ring-like clusters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import points_collide

GENERATOR_VERSION = 1
BOUND = 20.0  # the workspace is [-BOUND, BOUND]^2
N_BOXES, BOX_SIZE, CLOUD_POINTS = 7, 5.0, 1400
GRID = 40  # mars height-field cells per side (1 unit each)
STEEP_DEGREES = 30.0
KINDS = ("simple2d", "mars")


@dataclass(frozen=True)
class Environment:
    """Obstacles as boxes ``lo``/``hi`` (B, 2) and the obstacle cloud the robot senses (CLOUD_POINTS, 2)."""

    kind: str
    seed: int
    lo: np.ndarray
    hi: np.ndarray
    cloud: np.ndarray


def _rng(kind: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([GENERATOR_VERSION, KINDS.index(kind), int(seed)])


def simple2d(seed: int) -> Environment:
    """MPNet's simple-2D environment number ``seed``."""
    rng = _rng("simple2d", seed)
    half = BOX_SIZE / 2
    centres = rng.uniform(-BOUND + half, BOUND - half, size=(N_BOXES, 2))
    lo, hi = centres - half, centres + half
    per = CLOUD_POINTS // N_BOXES
    cloud = (lo[:, None] + rng.uniform(0, BOX_SIZE, size=(N_BOXES, per, 2))).reshape(-1, 2)
    return Environment("simple2d", int(seed), lo, hi, cloud)


def height_field(seed: int) -> np.ndarray:
    """A Mars-like height field (GRID x GRID, in workspace units): smooth fractal relief plus craters
    (bowl and raised rim, power-law radii), the relief whose steep slopes become obstacles."""
    rng = _rng("mars", seed)
    f = np.fft.fftfreq(GRID)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    amp = np.where(f2 > 0, (f2 + 1e-12) ** -1.1, 0.0) * np.exp(-f2 / 0.02)
    spec = (rng.standard_normal(f2.shape) + 1j * rng.standard_normal(f2.shape)) * amp
    h = np.fft.ifft2(spec).real
    h *= rng.uniform(0.5, 1.2) / (h.std() + 1e-12)
    yy, xx = np.mgrid[0:GRID, 0:GRID] + 0.5
    for _ in range(rng.integers(3, 7)):
        r = 2.0 * (1 - rng.uniform()) ** -0.6  # power-law radii, 2 cells and up
        r = min(r, 7.0)
        cx, cy = rng.uniform(0, GRID, size=2)
        d = np.hypot(xx - cx, yy - cy) / r
        depth = rng.uniform(0.3, 0.6) * r
        h += depth * (np.where(d < 1, d ** 2 - 1, 0.0) + 0.35 * np.exp(-((d - 1) / 0.25) ** 2))
    return h


def steep_cells(h: np.ndarray, degrees: float = STEEP_DEGREES) -> np.ndarray:
    """Boolean (GRID, GRID): cells whose slope (central differences, 1-unit cells) exceeds ``degrees``."""
    gy, gx = np.gradient(h)
    return np.hypot(gx, gy) > np.tan(np.radians(degrees))


def mars(seed: int) -> Environment:
    """Out-of-domain environment number ``seed``: the steep cells of a seeded Mars-like height field."""
    steep = steep_cells(height_field(seed))
    iy, ix = np.nonzero(steep)
    lo = np.stack([ix, iy], axis=1).astype(np.float64) - BOUND
    hi = lo + 1.0
    rng = _rng("mars", seed + (1 << 40))
    if len(lo) == 0:
        return Environment("mars", int(seed), lo, hi, np.zeros((CLOUD_POINTS, 2)))
    pick = rng.integers(0, len(lo), size=CLOUD_POINTS)
    cloud = lo[pick] + rng.uniform(0, 1, size=(CLOUD_POINTS, 2))
    order = np.lexsort((cloud[:, 1], cloud[:, 0]))  # a fixed order, as the network reads positions
    return Environment("mars", int(seed), lo, hi, cloud[order])


def make(kind: str, seed: int) -> Environment:
    if kind not in KINDS:
        raise ValueError(f"unknown environment kind {kind!r}; valid: {', '.join(KINDS)}")
    return simple2d(seed) if kind == "simple2d" else mars(seed)


def sample_free(env: Environment, n: int, rng: np.random.Generator, clearance: float = 0.25) -> np.ndarray:
    """``n`` points uniform in the workspace at least ``clearance`` from every obstacle (rejection)."""
    out = np.zeros((0, 2))
    lo, hi = env.lo - clearance, env.hi + clearance
    while len(out) < n:
        p = rng.uniform(-BOUND, BOUND, size=(4 * n, 2))
        out = np.concatenate([out, p[~points_collide(p, lo[None], hi[None])]])
    return out[:n]
