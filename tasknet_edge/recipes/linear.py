"""The linear recipe: the paper's Section II-C toy (Theorem 1) as a sweep domain.

No torch: the task module is a matrix K, the codec a pair of matrices, and every point of the
sweep is solved in milliseconds by :mod:`tasknet_edge.codec.linear`.  ``train_point`` returns the
point's metrics; the training core writes them.
"""

from __future__ import annotations

import hashlib
import json
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.codec import linear as lin
from tasknet_edge.data.splits import ArraySplit, Splits
from tasknet_edge.errors import UserError, choices
from tasknet_edge.recipes.base import Recipe

SCHEMES = ("tasknet", "task-aware", "task-agnostic", "end-to-end", "uncompressed")
PROBLEM_OPTS = ("n", "m", "rank", "problem_seed", "n_samples", "mixing")
SOLVER_OPTS = ("method", "max_iter", "atol", "rtol")


def _plain(v: Any) -> Any:
    """JSON-ready: numpy scalars to Python numbers (metrics.json is written with the json module)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


@lru_cache(maxsize=8)
def _problem(n: int, m: int, rank: int, problem_seed: int, n_samples: int, mixing: float) -> lin.LinearProblem:
    return lin.make_problem(n=n, m=m, rank=rank, seed=problem_seed, n_samples=n_samples, mixing=mixing)


class LinearRecipe(Recipe):
    """n = 6 inputs, m = 3 outputs, rank(K) = 3: Theorem 1 sends 3 numbers for zero task loss."""

    name = "linear"
    summary = ("Section II-C toy: linear task K (n=6, m=3, rank 3), analytic SVD codec vs weighted GD, PCA, "
               "end-to-end; synthetic Gaussian data, numpy only")
    task = "regression"
    num_classes = 0
    input_shape = (6,)
    schemes = SCHEMES
    default_zs = [1, 2, 3, 4, 5, 6]
    # lam = 0.1 keeps tasknet's task loss at Z = rank K about 1% of E||Kx||^2 (two orders of magnitude
    # below PCA) while cutting the reconstruction loss of Theorem 1's codec by more than half, and
    # plain gradient descent converges there within its iteration budget (at lam = 0.01 the recon
    # directions are 10x weaker and steepest descent needs far more iterations).
    default_lam = 0.1
    problem_defaults: dict[str, Any] = {"n": 6, "m": 3, "rank": 3, "problem_seed": 0, "n_samples": 1000,
                                        "mixing": 0.4}

    def problem(self, **opts: Any) -> lin.LinearProblem:
        """The (cached) problem for these options; defaults reproduce the paper's n = 6, m = 3."""
        cfg = {**self.problem_defaults, **{k: v for k, v in opts.items() if k in PROBLEM_OPTS and v is not None}}
        return _problem(cfg["n"], cfg["m"], cfg["rank"], cfg["problem_seed"], cfg["n_samples"], cfg["mixing"])

    def load_data(self, data_dir: str | Path | None = None, **opts: Any) -> Splits:
        """Generated splits: x (N, n) float64 (float32 cannot show the 1e-10 losses), y = K x (N, m)."""
        if data_dir:
            raise UserError("the linear recipe generates its data; it takes no --data-dir")
        p = self.problem(**opts)
        sp = {k: ArraySplit(x, x @ p.K.T) for k, x in (("train", p.x_train), ("valid", p.x_valid),
                                                        ("test", p.x_test))}
        h = hashlib.sha256(json.dumps(p.config, sort_keys=True).encode())
        for a in (p.K, p.x_train, p.x_valid, p.x_test):
            h.update(np.ascontiguousarray(a).tobytes())
        return Splits(train=sp["train"], valid=sp["valid"], test=sp["test"],
                      source=f"generated: tasknet_edge.codec.linear.make_problem({p.config['n']}, {p.config['m']}, "
                             f"rank={p.config['rank']}, seed={p.config['seed']})",
                      sha256=h.hexdigest(), info={**p.config, "K": p.K.tolist()}, name="linear")

    def build_task_model(self, image_size: int | None = None):
        raise UserError("the linear recipe's task module is the matrix K (load_data().info['K']), not a network")

    def cuts(self, model=None) -> list[str]:
        return []

    def check_point(self, scheme: str, z: int | None, lam: float | None, cut: str | None = None,
                    seed: int = 0, **opts: Any) -> int:
        """Refuse a point :meth:`train_point` cannot solve, before a sweep writes anything; returns its Z."""
        if scheme not in SCHEMES:
            raise choices("scheme", scheme, SCHEMES)
        if cut is not None:
            raise UserError(f"the linear recipe has no cut points (got cut={cut!r}); leave the cut unset")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise UserError(f"seed must be a non-negative integer, got {seed!r}")
        n = self.problem(**opts).n
        if lam is not None and scheme in ("tasknet", "end-to-end"):
            lin._check_lam(lam)
        if scheme == "uncompressed":
            return n  # sending x itself; a requested Z is ignored
        if z is None or isinstance(z, bool) or not isinstance(z, int | np.integer) or not 1 <= z <= n:
            raise UserError(f"z must be an integer in [1, {n}] for scheme {scheme!r}, got {z!r}")
        return int(z)

    def train_point(self, scheme: str, z: int | None, lam: float | None, cut: str | None = None,
                    run_dir: Path | None = None, seed: int = 0, **opts: Any) -> dict[str, Any]:
        """Solve one (scheme, Z, lam) point and return its metrics (written by the caller as metrics.json).

        ``seed`` seeds the gradient-descent start; the problem itself is fixed by ``problem_seed``
        (default 0) so that points of a sweep share one K and one data set.  Options: n, m, rank,
        problem_seed, n_samples, mixing (the problem); method ("gd", "scaled-gd", "als"), max_iter,
        atol, rtol (the solvers).  Other options (generic sweep settings) are ignored and listed
        under ``ignored_opts``.  ``run_dir`` is not written to.
        """
        z = self.check_point(scheme, z, lam, cut, seed=seed, **opts)
        p = self.problem(**opts)
        K, Xtr, Xte = p.K, p.x_train, p.x_test
        n, m = p.n, p.m
        r = lin.rank_of(K)
        solver = {k: opts[k] for k in SOLVER_OPTS if k in opts and opts[k] is not None}
        if "max_iter" in solver and (not isinstance(solver["max_iter"], int) or solver["max_iter"] < 1):
            raise UserError(f"max_iter must be a positive integer, got {solver['max_iter']!r}")
        ignored = sorted(k for k in opts if k not in PROBLEM_OPTS + SOLVER_OPTS)
        extra: dict[str, Any] = {}
        K_server = None
        t0 = time.perf_counter()
        if scheme == "tasknet":
            lam = self.default_lam if lam is None else lin._check_lam(lam)
            if lam <= 0:
                raise UserError(f"tasknet needs a reconstruction weight lam > 0, got {lam!r} "
                                "(lam = 0 is the task-aware scheme)")
            res = lin.weighted_gd(K, Xtr, z, lam, seed=seed, **solver)
            A, B = res.A, res.B
            _, _, opt = lin.weighted_optimum(K, Xtr, z, lam)
            extra = {"method": solver.get("method", "gd"), "iterations": res.iterations,
                     "converged": res.converged, "train_objective": res.objective, "optimal_objective": opt,
                     "objective_gap": res.objective - opt}
        elif scheme == "task-aware":
            lam = 0.0
            A, B = lin.analytic_task_aware(K, z, Xtr)
            res = lin.weighted_gd(K, Xtr, z, 0.0, seed=seed, **solver)
            gd_task, gd_recon = lin.losses(K, res.A, res.B, Xte)
            extra = {"solution": "analytic (Theorem 1)", "gd_method": solver.get("method", "gd"),
                     "gd_task_loss": gd_task, "gd_recon_loss": gd_recon, "gd_iterations": res.iterations,
                     "gd_converged": res.converged, "gd_train_objective": res.objective,
                     "optimal_objective": lin.weighted_optimum(K, Xtr, z, 0.0)[2]}
        elif scheme == "task-agnostic":
            lam = None  # pure reconstruction: no task term to weigh against
            A, B = lin.pca_codec(Xtr, z)
            extra = {"solution": "PCA (top-Z principal directions of the training inputs)"}
        elif scheme == "end-to-end":
            lam = self.default_lam if lam is None else lin._check_lam(lam)
            e2e_solver = {k: v for k, v in solver.items() if k != "method"}
            res = lin.end_to_end(K, Xtr, z, lam, seed=seed, **e2e_solver)
            A, B, K_server = res.A, res.B, res.K_server
            assert K_server is not None
            extra = {"iterations": res.iterations, "converged": res.converged, "train_objective": res.objective,
                     "optimal_objective": lin.weighted_optimum(K, Xtr, z, lam)[2],
                     "task_loss_original_K": lin.losses(K, A, B, Xte)[0],
                     "server_K_drift": float(np.linalg.norm(K_server - K) / np.linalg.norm(K))}
        else:  # uncompressed
            lam = None
            A = B = np.eye(n)
        seconds = time.perf_counter() - t0
        task, recon = lin.losses(K, A, B, Xte, K_server=K_server)
        return _plain({
            "recipe": self.name, "scheme": scheme, "z": z, "lam": lam, "cut": None, "seed": int(seed),
            "test_accuracy": None, "uncompressed_test_accuracy": None,
            "task_metric": "task_loss", "task_loss": task, "recon_loss": recon,
            "zero_message_task_loss": float(np.mean(np.sum((Xte @ K.T) ** 2, axis=1))),
            "payload_bytes": z, "payload_bytes_float32": 4 * z, "compression_gain": n / z,
            "train_seconds": seconds, "rank_K": r, "n": n, "m": m, "problem": dict(p.config),
            **extra, "ignored_opts": ignored,
        })


RECIPE = LinearRecipe()
