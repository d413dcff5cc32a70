"""MPNet's data, generated: environments, expert paths and the splits, cached by hash.

MPNet's splits: **train** (expert paths in the training environments), **valid** (new environments,
which select), **seen** test (new start/goal
pairs in those same environments) and **unseen** test (new environments); here also **ood** (the
SYNTHETIC Mars-like steep-slope clouds of :func:`.envs.mars`) and a set of extra environment clouds that
only pre-train the obstacle auto-encoder (it needs no paths).  Each split is a disjoint seed range.  A
build is cached under ``$TASKNET_HOME/cache/mpnet2d/`` keyed by the sha256 of its configuration and
the generator version, written atomically, and read back as plain arrays (no pickle).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tasknet_edge.store.artifacts import atomic_path

from . import envs
from .expert import Expert
from .geometry import densify, path_collides

SPLITS = ("train", "valid", "seen", "unseen", "ood")
SEED_BASE = {"train": 0, "unseen": 1_000_000, "cae": 2_000_000, "valid": 3_000_000, "ood": 0}


@dataclass(frozen=True)
class PlanningConfig:
    """Sizes of a build.  The defaults are the ``mpnet2d`` recipe's (generation ~1 min on one core)."""

    # many environments, few paths each: the planner must learn to read the code of environments it has not
    # seen, and what generalises is the number of distinct environments, not of paths in each
    train_envs: int = 3000
    train_paths: int = 4  # per training environment
    seen_envs: int = 1000  # the first training environments, with new start/goal pairs
    seen_paths: int = 1  # per seen environment
    valid_envs: int = 40  # new environments that select epochs and codecs (the test splits only report)
    valid_paths: int = 10
    unseen_envs: int = 50
    unseen_paths: int = 20
    ood_envs: int = 25
    ood_paths: int = 20
    cae_envs: int = 2000  # extra clouds for the obstacle auto-encoder
    seed: int = 0
    # only problems whose straight line start -> goal collides: the others need no planner (over half of
    # random pairs among 7 boxes), and a success rate over them measures the line-of-sight check
    blocked_only: bool = True

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if k not in ("seed", "blocked_only") and (not isinstance(v, int) or v < 1):
                raise ValueError(f"planning config {k} must be a positive integer, got {v!r}")
        if self.seen_envs > self.train_envs:
            raise ValueError(f"planning config seen_envs ({self.seen_envs}) must be at most train_envs "
                             f"({self.train_envs}): the seen test is in training environments")

    def sha256(self) -> str:
        cfg = {**asdict(self), "generator_version": envs.GENERATOR_VERSION}
        return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


@dataclass
class PlanningSplit:
    """Problems in environments: ``clouds`` (E, 1400, 2), padded boxes ``lo``/``hi`` (E, B, 2); per
    problem ``env`` (P,) index, ``start``/``goal`` (P, 2) and the expert's ``cost`` (P,); the expert
    paths flattened as ``waypoints`` (W, 2) with ``path_start`` (P + 1,) offsets."""

    clouds: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    env: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    cost: np.ndarray
    waypoints: np.ndarray
    path_start: np.ndarray

    def __len__(self) -> int:
        return len(self.env)

    def path(self, i: int) -> np.ndarray:
        return self.waypoints[self.path_start[i] : self.path_start[i + 1]]

    def head(self, n: int) -> PlanningSplit:
        """The first ``n`` problems (all environments kept)."""
        n = min(n, len(self))
        w = self.path_start[n]
        return PlanningSplit(self.clouds, self.lo, self.hi, self.env[:n], self.start[:n], self.goal[:n],
                             self.cost[:n], self.waypoints[:w], self.path_start[: n + 1])

    def steps(self, spacing: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """MPNet's training samples: (env, current, goal, next) for every step of every expert path, in
        both directions (the bidirectional planner grows paths from the goal too).  ``spacing``: each
        edge cut into equal steps at most that long, so the next waypoint is a local move the obstacles
        decide, not a far corner (an exact path's edges run corner to corner)."""
        env, cur, goal, nxt = [], [], [], []
        for i in range(len(self)):
            p = self.path(i) if spacing is None else densify(self.path(i), spacing)
            for q in (p, p[::-1]):
                k = len(q) - 1
                env.append(np.full(k, self.env[i]))
                cur.append(q[:-1])
                goal.append(np.broadcast_to(q[-1], (k, 2)))
                nxt.append(q[1:])
        return np.concatenate(env), np.concatenate(cur), np.concatenate(goal), np.concatenate(nxt)


def _pad(envs_: list[envs.Environment]) -> tuple[np.ndarray, np.ndarray]:
    from .geometry import pad_boxes

    n = max(1, max(len(e.lo) for e in envs_))
    pairs = [pad_boxes(e.lo, e.hi, n) for e in envs_]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def build_split(kind: str, seeds: list[int], paths_per_env: int, rng: np.random.Generator,
                skip: dict[int, set[tuple]] | None = None, blocked_only: bool = True) -> PlanningSplit:
    """``paths_per_env`` expert problems in each environment of ``seeds``: random collision-free start/goal
    pairs (pairs the expert cannot connect are drawn again, and with ``blocked_only`` pairs that see each
    other; ``skip``: pairs of another split to avoid)."""
    env_list = [envs.make(kind, s) for s in seeds]
    env_idx, starts, goals, costs, wps, offs = [], [], [], [], [], [0]
    for e_i, env in enumerate(env_list):
        expert = Expert(env)
        taken = skip.get(env.seed, set()) if skip else set()
        got = 0
        for _ in range(200 * paths_per_env):
            if got == paths_per_env:
                break
            s, g = envs.sample_free(env, 2, rng)
            if np.linalg.norm(s - g) < 1.0 or (tuple(s), tuple(g)) in taken:
                continue
            if blocked_only and not path_collides(np.stack([s, g]), env.lo, env.hi):
                continue
            p = expert.plan(s, g)
            if p is None:
                continue
            env_idx.append(e_i)
            starts.append(s)
            goals.append(g)
            costs.append(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()))
            wps.append(p)
            offs.append(offs[-1] + len(p))
            got += 1
    lo, hi = _pad(env_list)
    return PlanningSplit(np.stack([e.cloud for e in env_list]).astype(np.float32), lo, hi,
                         np.array(env_idx, dtype=np.int64), np.array(starts).reshape(-1, 2),
                         np.array(goals).reshape(-1, 2), np.array(costs), np.concatenate(wps).reshape(-1, 2),
                         np.array(offs, dtype=np.int64))


def generate(cfg: PlanningConfig) -> tuple[dict[str, PlanningSplit], np.ndarray]:
    """Every split of ``cfg`` and the auto-encoder's extra clouds (N, 1400, 2)."""
    rng = np.random.default_rng([cfg.seed, envs.GENERATOR_VERSION])

    def split(kind: str, base: str, n_envs: int, paths: int, **kw) -> PlanningSplit:
        seeds = list(range(SEED_BASE[base], SEED_BASE[base] + n_envs))
        return build_split(kind, seeds, paths, rng, blocked_only=cfg.blocked_only, **kw)

    train = split("simple2d", "train", cfg.train_envs, cfg.train_paths)
    taken: dict[int, set[tuple]] = {}
    for i in range(len(train)):
        taken.setdefault(SEED_BASE["train"] + int(train.env[i]), set()).add((tuple(train.start[i]), tuple(train.goal[i])))
    out = {"train": train,
           "seen": split("simple2d", "train", cfg.seen_envs, cfg.seen_paths, skip=taken),
           "valid": split("simple2d", "valid", cfg.valid_envs, cfg.valid_paths),
           "unseen": split("simple2d", "unseen", cfg.unseen_envs, cfg.unseen_paths),
           "ood": split("mars", "ood", cfg.ood_envs, cfg.ood_paths)}
    cae = np.stack([envs.simple2d(s).cloud for s in range(SEED_BASE["cae"], SEED_BASE["cae"] + cfg.cae_envs)])
    return out, cae.astype(np.float32)


FIELDS = ("clouds", "lo", "hi", "env", "start", "goal", "cost", "waypoints", "path_start")


def load(cfg: PlanningConfig, cache_dir: Path, log=print) -> tuple[dict[str, PlanningSplit], np.ndarray]:
    """:func:`generate`, cached in ``cache_dir/planning-<sha256>.npz`` (rebuilt when missing or damaged)."""
    path = Path(cache_dir) / f"planning-{cfg.sha256()[:24]}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                splits = {s: PlanningSplit(*(np.array(f[f"{s}.{k}"]) for k in FIELDS)) for s in SPLITS}
                return splits, np.array(f["cae"])
        except (OSError, ValueError, KeyError) as e:
            log(f"planning data cache {path} is damaged ({type(e).__name__}); generating it again")
    import time

    t0 = time.process_time()
    splits, cae = generate(cfg)
    arrays = {f"{s}.{k}": getattr(sp, k) for s, sp in splits.items() for k in FIELDS}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, cae=cae, **arrays)
    log(f"planning data generated in {time.process_time() - t0:.1f} s of CPU: "
        + ", ".join(f"{s} {len(sp)} paths in {len(sp.clouds)} envs" for s, sp in splits.items())
        + f", {len(cae)} auto-encoder clouds -> {path}")
    return splits, cae
