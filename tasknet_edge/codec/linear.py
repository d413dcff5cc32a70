"""Section II-C of the paper: linear encoder A (Z x n), decoder B (n x Z), task matrix K (m x n).

Weighted loss (Eq. 2), averaged over samples x:  ||Kx - KBAx||^2 + lam ||x - BAx||^2.

* ``analytic_task_aware``: Theorem 1 (A = V^T, B = V from the compact SVD of K) for lam = 0.
* ``weighted_gd``: gradient descent on Eq. 2 with the appendix's analytic gradients.
* ``weighted_optimum``: the closed-form global minimum of Eq. 2 (Eckart-Young), used only as a
  check that gradient descent found the optimum, never as its starting point.
* ``pca_codec``: the task-agnostic baseline (what a reconstruction-only linear autoencoder learns).
* ``end_to_end``: the benchmark in which the task matrix is trainable too.

Everything is float64 numpy: the paper's target (task loss below 1e-10) is beneath float32's reach.
Gradient descent works on the second-moment matrix S = X^T X / N, a sufficient statistic of the
quadratic loss, so one iteration costs O(n^3) whatever the number of samples.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasknet_edge.errors import UserError

__all__ = [
    "LinearProblem", "GDResult", "make_problem", "analytic_task_aware", "weighted_optimum", "objective",
    "gradients", "weighted_gd", "pca_codec", "end_to_end", "losses", "rank_of",
]


@dataclass
class LinearProblem:
    """A task matrix and train/valid/test inputs (rows are samples x in R^n)."""

    K: np.ndarray  # (m, n), rank ``rank``
    x_train: np.ndarray  # (N, n)
    x_valid: np.ndarray
    x_test: np.ndarray
    cov: np.ndarray  # (n, n) the true covariance the samples were drawn from
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.K.shape[1]

    @property
    def m(self) -> int:
        return self.K.shape[0]


@dataclass
class GDResult:
    """What an iterative solver returns: the codec, the final training objective and how it stopped."""

    A: np.ndarray
    B: np.ndarray
    objective: float  # weighted training loss at the end
    iterations: int
    converged: bool
    history: list[float]  # training objective every ``record_every`` iterations (and the last)
    K_server: np.ndarray | None = None  # end-to-end only: the trained task matrix


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= int(value) <= hi:
        raise UserError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


MAX_LAM = 1e12  # beyond this lam * ||x||^2 swamps the task term below float64 resolution; 1e308 overflows


def _check_lam(lam: object) -> float:
    if isinstance(lam, bool):
        raise UserError(f"lam must be a number >= 0, got {lam!r}")
    try:
        lam_f = float(lam)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise UserError(f"lam must be a number >= 0, got {lam!r}") from None
    if not np.isfinite(lam_f) or lam_f < 0:
        raise UserError(f"lam must be a finite number >= 0, got {lam!r}")
    if lam_f > MAX_LAM:
        raise UserError(f"lam must be at most {MAX_LAM:g} (sqrt(lam) weighs x against K x in float64), got {lam!r}")
    return lam_f


def _check_x(X: np.ndarray, n: int) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != n or len(X) == 0:
        raise UserError(f"x must be a non-empty (N, {n}) array of samples, got shape {X.shape}")
    return X


def rank_of(K: np.ndarray) -> int:
    """Numerical rank (numpy's default SVD tolerance)."""
    return int(np.linalg.matrix_rank(K))


def _orthogonal(rng: np.random.Generator, k: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((k, k)))
    return q * np.sign(np.diag(r))  # Haar-distributed, deterministic given the generator


def make_problem(n: int = 6, m: int = 3, rank: int = 3, seed: int = 0, n_samples: int = 1000,
                 mixing: float = 0.4) -> LinearProblem:
    """A rank-``rank`` task K and Gaussian inputs whose variance lies mostly where K does not look.

    K = U diag(2 ... 1) V^T with random orthonormal U, V.  The input covariance has principal
    variances 9 ... 4 on "null-ish" axes (K's null space, tilted by ``mixing`` radians towards its
    row space) and 1 ... 0.25 on "row-ish" axes (the rest).  So PCA spends its first n - rank
    dimensions on directions K mostly ignores and keeps a large task loss, while Theorem 1 reaches
    zero task loss at Z = rank.  The tilt correlates the row-space coordinates with the null-space
    ones, so a decoder can predict part of what it was not sent: that is what the weighted scheme
    exploits to lower reconstruction loss beyond Theorem 1's B = V (mixing = 0 makes the two
    subspaces uncorrelated).  Train, valid and test are independent draws of ``n_samples`` each;
    everything is deterministic in ``seed``.
    """
    n = _check_int("n", n, 1, 10_000)
    m = _check_int("m", m, 1, 10_000)
    rank = _check_int("rank", rank, 1, min(m, n))
    seed = _check_int("seed", seed, 0, 2**63 - 1)
    n_samples = _check_int("n_samples", n_samples, 1, 10_000_000)
    try:
        mixing = float(mixing)
    except (TypeError, ValueError):
        raise UserError(f"mixing must be an angle in radians in [0, pi/4], got {mixing!r}") from None
    if not 0.0 <= mixing <= np.pi / 4:
        raise UserError(f"mixing must be an angle in radians in [0, pi/4], got {mixing!r}")
    rng = np.random.default_rng(seed)
    Q = _orthogonal(rng, n)
    V, Nn = Q[:, :rank], Q[:, rank:]  # row space of K, null space of K
    U = _orthogonal(rng, m)[:, :rank]
    s = np.linspace(2.0, 1.0, rank)
    K = (U * s) @ V.T
    Vr = V @ _orthogonal(rng, rank)  # principal axes inside the row space are not V's columns
    k = min(rank, n - rank)  # pairwise (Givens) tilt of the first k null axes towards row axes
    c, sn = np.cos(mixing), np.sin(mixing)
    E_null, E_row = Nn.copy(), Vr.copy()
    E_null[:, :k] = c * Nn[:, :k] + sn * Vr[:, :k]
    E_row[:, :k] = c * Vr[:, :k] - sn * Nn[:, :k]
    null_var = np.linspace(9.0, 4.0, n - rank)
    row_var = np.linspace(1.0, 0.25, rank)
    L = np.hstack([E_null * np.sqrt(null_var), E_row * np.sqrt(row_var)])  # cov = L L^T
    cov = L @ L.T
    xs = [rng.standard_normal((n_samples, n)) @ L.T for _ in range(3)]
    config = {"n": n, "m": m, "rank": rank, "seed": seed, "n_samples": n_samples, "mixing": mixing,
              "singular_values": s.tolist(), "row_axis_var": row_var.tolist(), "null_axis_var": null_var.tolist()}
    return LinearProblem(K=K, x_train=xs[0], x_valid=xs[1], x_test=xs[2], cov=cov, config=config)


def _second_moment(X: np.ndarray) -> np.ndarray:
    return X.T @ X / len(X)


def _stack(K: np.ndarray, lam: float) -> np.ndarray:
    """M with ||M v||^2 = ||K v||^2 + lam ||v||^2, so Eq. 2 is one quadratic ||M (I - BA) x||^2."""
    if lam == 0:
        return K
    return np.vstack([K, np.sqrt(lam) * np.eye(K.shape[1])])


def weighted_optimum(K: np.ndarray, X: np.ndarray, z: int, lam: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The global minimum of Eq. 2 over rank-Z codecs on samples X, in closed form: ``(A, B, objective)``.

    Eq. 2 is mean ||M (I - BA) x||^2 with M = [K; sqrt(lam) I].  M B A X^T can be any rank-Z matrix
    in M's column space, so by Eckart-Young the best is P M X^T with P the projection on the top-Z
    left singular vectors U_Z of M X^T; A = U_Z^T M, B = M^+ U_Z realise it.  For lam = 0 and Z < r
    this is the data-aware best rank-Z task codec (Theorem 1 says it cannot reach zero).
    """
    K = np.asarray(K, dtype=np.float64)
    X = _check_x(X, K.shape[1])
    z = _check_int("z", z, 1, K.shape[1])
    lam = _check_lam(lam)
    M = _stack(K, lam)
    w, U = np.linalg.eigh(M @ _second_moment(X) @ M.T)  # eigenvalues = sigma_i(M X^T / sqrt N)^2
    w, U = w[::-1], U[:, ::-1]
    k = min(z, int(np.sum(w > w[0] * 1e-14)) if w[0] > 0 else 0)
    Uz = U[:, :k]
    A0 = Uz.T @ M  # (k, n)
    # orthonormal encoder rows (a change of basis in z, BA unchanged), decoder absorbs the scale
    Ua, sa, Vta = np.linalg.svd(A0, full_matrices=False)
    A = Vta
    B = np.linalg.pinv(M) @ Uz @ (Ua * sa)
    if k < z:  # nothing left to gain: pad with zero rows/cols
        A = np.vstack([A, np.zeros((z - k, K.shape[1]))])
        B = np.hstack([B, np.zeros((K.shape[1], z - k))])
    return A, B, float(max(w[z:].sum(), 0.0)) if z < len(w) else 0.0


def analytic_task_aware(K: np.ndarray, z: int, X: np.ndarray | None = None,
                        pad: str = "principal") -> tuple[np.ndarray, np.ndarray]:
    """Theorem 1: with compact SVD K = U S V^T (rank r), A = V^T and B = V give K B A = K exactly.

    * Z = r: exactly the theorem; zero task loss for every x.
    * Z < r: zero is impossible (rank(KBA) <= Z < r).  Without data, the top-Z right singular
      vectors of K (best for isotropic x); with samples X, the exact minimiser of the empirical
      task loss (``weighted_optimum`` with lam = 0), which weights directions by the data.
    * Z > r: the task is already exact, so by default (``pad="principal"``) the spare Z - r
      dimensions carry orthonormal directions of K's null space: the top principal directions of
      the residual (I - V V^T) x when X is given, else null-space singular vectors of K.  That keeps
      zero task loss and lowers reconstruction loss for free, where zero rows (``pad="zeros"``)
      would be equally task-optimal but waste the bandwidth.  B = A^T in both cases.
    """
    K = np.asarray(K, dtype=np.float64)
    n = K.shape[1]
    z = _check_int("z", z, 1, n)
    if pad not in ("principal", "zeros"):
        raise UserError(f"unknown pad {pad!r}; valid: principal, zeros")
    r = rank_of(K)
    _, _, Vt = np.linalg.svd(K)
    V = Vt[:r].T
    if z < r:
        if X is not None:
            A, B, _ = weighted_optimum(K, X, z, 0.0)
            return A, B
        return V[:, :z].T.copy(), V[:, :z].copy()
    if z == r:
        return V.T.copy(), V.copy()
    if pad == "zeros":
        W = np.zeros((n, z - r))
    elif X is not None:
        X = _check_x(X, n)
        P = np.eye(n) - V @ V.T
        _, E = np.linalg.eigh(P @ _second_moment(X) @ P)
        W = E[:, ::-1][:, : z - r]
        W, _ = np.linalg.qr(W - V @ (V.T @ W))  # exactly orthogonal to row(K) despite round-off
    else:
        W = Vt[r:z].T
    Vz = np.hstack([V, W])
    return Vz.T.copy(), Vz.copy()


def pca_codec(X: np.ndarray, z: int) -> tuple[np.ndarray, np.ndarray]:
    """Task-agnostic baseline: A = W^T, B = W with W the top-Z principal directions of the training data.

    Uncentred (second moment, not covariance): the codec has no bias term, and this is then the
    exact minimiser of the reconstruction loss, i.e. what a linear autoencoder trained for
    reconstruction only converges to.  The data here are zero-mean, so both coincide anyway.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise UserError(f"x must be a non-empty (N, n) array, got shape {X.shape}")
    z = _check_int("z", z, 1, X.shape[1])
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    W = Vt[:z].T
    return W.T.copy(), W.copy()


def losses(K: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray,
           K_server: np.ndarray | None = None) -> tuple[float, float]:
    """(task loss, reconstruction loss): means over the samples X of ||Kx - K'BAx||^2 and ||x - BAx||^2.

    K' is the server's task matrix: K itself except for end-to-end, which trains its own.
    """
    K = np.asarray(K, dtype=np.float64)
    X = _check_x(X, K.shape[1])
    Ks = K if K_server is None else K_server
    Xh = X @ (B @ A).T
    task = np.mean(np.sum((X @ K.T - Xh @ Ks.T) ** 2, axis=1))
    recon = np.mean(np.sum((X - Xh) ** 2, axis=1))
    return float(task), float(recon)


def objective(K: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray, lam: float) -> float:
    """Eq. 2 averaged over samples X."""
    t, r = losses(K, A, B, X)
    return t + lam * r


def gradients(K: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray,
              lam: float) -> tuple[np.ndarray, np.ndarray]:
    """The appendix's analytic gradients of Eq. 2, averaged over the samples (rows of X):

    grad_A = -2 B^T K^T (Kx - KBAx) x^T - 2 lam B^T (x - BAx) x^T
    grad_B = -2 K^T (Kx - KBAx) x^T A^T - 2 lam (x - BAx) x^T A^T
    """
    X = _check_x(X, K.shape[1])
    Xt = X.T  # (n, N): columns are samples
    r_rec = Xt - B @ (A @ Xt)  # x - BAx
    r_task = K @ r_rec  # Kx - KBAx
    N = X.shape[0]
    outer = (K.T @ r_task + lam * r_rec) @ Xt.T / N  # mean of (K^T r_task + lam r_rec) x^T
    return -2 * B.T @ outer, -2 * outer @ A.T


def _cubic_real_roots(a: float, b: float, c: float, d: float) -> list[float]:
    """Real roots of a t^3 + b t^2 + c t + d (scalar closed form: np.roots costs 30x more per step)."""
    scale = max(abs(a), abs(b), abs(c), abs(d))
    if scale == 0:
        return []
    if abs(a) <= 1e-14 * scale:  # degenerate: quadratic or linear
        if abs(b) <= 1e-14 * scale:
            return [] if c == 0 else [-d / c]
        disc = c * c - 4 * b * d
        if disc < 0:
            return []
        sq = float(np.sqrt(disc))
        return [(-c + sq) / (2 * b), (-c - sq) / (2 * b)]
    b, c, d = b / a, c / a, d / a
    p = c - b * b / 3
    q = 2 * b**3 / 27 - b * c / 3 + d
    shift = -b / 3
    disc = (q / 2) ** 2 + (p / 3) ** 3
    if disc > 0:  # one real root (Cardano)
        sq = np.sqrt(disc)
        u = np.cbrt(-q / 2 + sq)
        v = np.cbrt(-q / 2 - sq)
        roots = [u + v + shift]
    elif p == 0:
        roots = [shift]
    else:  # three real roots (trigonometric form)
        r = 2 * np.sqrt(-p / 3)
        phi = np.arccos(np.clip(3 * q / (p * r), -1.0, 1.0))
        roots = [r * np.cos((phi - 2 * np.pi * k) / 3) + shift for k in range(3)]
    out = []
    for t in roots:  # one Newton polish each: the closed forms lose digits near double roots
        f, df = ((t + b) * t + c) * t + d, (3 * t + 2 * b) * t + c
        out.append(float(t - f / df) if df != 0 else float(t))
    return out


class _Quadratic:
    """Eq. 2 through sufficient statistics: f = tr((I-BA)^T Q (I-BA) S), Q = K^T K + lam I, S = E[x x^T].

    Identical values and gradients to ``objective``/``gradients`` (the mean of x x^T factors out),
    at O(n^3) per evaluation instead of O(n^2 N).
    """

    def __init__(self, K: np.ndarray, X: np.ndarray, lam: float):
        n = K.shape[1]
        self.Q = K.T @ K + lam * np.eye(n)
        self.S = _second_moment(X)
        self.eye = np.eye(n)

    def value(self, A: np.ndarray, B: np.ndarray) -> float:
        R = self.eye - B @ A
        return float(np.vdot(self.Q @ R, R @ self.S))

    def grads(self, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(grad_A, grad_B, value): the appendix's gradients, -2 B^T Q R S and -2 Q R S A^T."""
        R = self.eye - B @ A
        QR = self.Q @ R
        G = QR @ self.S
        return -2 * B.T @ G, -2 * G @ A.T, float(np.vdot(G, R))

    def exact_step(self, A: np.ndarray, B: np.ndarray, DA: np.ndarray, DB: np.ndarray) -> tuple[float, float]:
        """(t, f(t)) minimising f(A - t DA, B - t DB) over t > 0: f is a quartic in t, solved exactly.

        I - (B - t DB)(A - t DA) = R + t P - t^2 H with P = DB A + B DA, H = DB DA.
        """
        Q, S = self.Q, self.S
        R = self.eye - B @ A
        P = DB @ A + B @ DA
        H = DB @ DA
        QR, QP, QH = Q @ R, Q @ P, Q @ H
        PS, HS = P @ S, H @ S
        rr = float(np.vdot(QR, R @ S))
        rp, pp, rh = float(np.vdot(QR, PS)), float(np.vdot(QP, PS)), float(np.vdot(QR, HS))
        ph, hh = float(np.vdot(QP, HS)), float(np.vdot(QH, HS))
        # f(t) = rr + 2 rp t + (pp - 2 rh) t^2 - 2 ph t^3 + hh t^4
        c2 = pp - 2 * rh

        def f(t: float) -> float:
            return rr + t * (2 * rp + t * (c2 + t * (-2 * ph + t * hh)))

        best_t, best_f = 0.0, rr
        for t in _cubic_real_roots(4 * hh, -6 * ph, 2 * c2, 2 * rp):
            if t > 0 and f(t) < best_f:
                best_t, best_f = t, f(t)
        return best_t, max(best_f, 0.0)


def _init(rng: np.random.Generator, n: int, z: int) -> tuple[np.ndarray, np.ndarray]:
    """Random balanced start (A, B^T i.i.d. Gaussian, entries of variance 1/n): never the analytic answer."""
    return rng.standard_normal((z, n)) / np.sqrt(n), rng.standard_normal((n, z)) / np.sqrt(n)


METHODS = ("gd", "scaled-gd", "als")


def _damped_inv(M: np.ndarray, damping: float) -> np.ndarray:
    """(M + damping * ||M|| I)^-1 for a PSD M: a preconditioner that stays bounded when a factor loses rank."""
    return np.linalg.inv(M + (damping * max(np.linalg.norm(M, 2), 1e-300)) * np.eye(len(M)))


def _problem(K: np.ndarray, X: np.ndarray, z: int, lam: float, seed: int
             ) -> tuple[np.ndarray, np.ndarray, int, float, tuple[np.ndarray, np.ndarray]]:
    """The checked (K, X, z, lam) of an optimiser and its seeded random start (A, B)."""
    K = np.asarray(K, dtype=np.float64)
    n = K.shape[1]
    X = _check_x(X, n)
    z = _check_int("z", z, 1, n)
    return K, X, z, _check_lam(lam), _init(np.random.default_rng(seed), n, z)


Step = Callable[[tuple[np.ndarray, ...], float], tuple[tuple[np.ndarray, ...], float] | None]


def _descend(state: tuple[np.ndarray, ...], val: float, step: Step, *, max_iter: int, atol: float, rtol: float,
             record_every: int) -> tuple[tuple[np.ndarray, ...], float, int, bool, list[float]]:
    """Iterate ``step(state, objective)`` -> (next state, its objective), None at a stationary point, until
    the objective is below ``atol``, an iteration lowers it by less than ``rtol`` relative, or ``max_iter``
    iterations.  Returns (state, objective, iterations, converged, the objective every ``record_every``)."""
    history = [val]
    converged = False
    it = 0
    while it < max_iter:
        if val <= atol:
            converged = True
            break
        nxt = step(state, val)
        if nxt is None:
            converged = True
            break
        state, new = nxt
        it += 1
        decrease, val = val - new, new
        if it % record_every == 0:
            history.append(val)
        if decrease <= rtol * max(val, atol):
            converged = True
            break
    return state, val, it, bool(converged or val <= atol), history


def weighted_gd(K: np.ndarray, X: np.ndarray, z: int, lam: float, *, seed: int = 0, method: str = "gd",
                max_iter: int = 20_000, atol: float = 1e-14, rtol: float = 1e-10, record_every: int = 50,
                A0: np.ndarray | None = None, B0: np.ndarray | None = None, damping: float = 1e-3) -> GDResult:
    """Minimise Eq. 2 over (A, B) by descent along the appendix's analytic gradients.

    Start: random Gaussian A, B (seeded), never the analytic answer, unless A0/B0 are given.
    ``method``:
      * "gd": steepest descent, A -= t grad_A, B -= t grad_B.  The loss along that ray is a quartic
        in t, so t is its exact minimiser: monotone descent with no step size to tune.  Linear
        convergence at a rate set by the conditioning of Q = K^T K + lam I and S = E[x x^T]; that
        is fast for lam = 0 at Z = rank K but slow in the weak lam-weighted directions.
      * "scaled-gd": the same gradients preconditioned by the curvature of each factor,
        D_A = (B^T Q B + d)^-1 grad_A S^-1 and D_B = Q^+ grad_B (A S A^T + d)^-1 (descent directions;
        d = ``damping`` times the matrix's norm keeps them bounded when a factor nears rank loss,
        where undamped it stalls on saddles), with the same exact line search.  It removes that
        conditioning (Gauss-Newton-like): tens of iterations instead of thousands.
      * "als": alternating exact minimisation over B then A, a check of the other two.
    Stops (``converged``) when the training objective is below ``atol`` (a zero-loss optimum, e.g.
    lam = 0 at Z >= rank K) or an iteration lowers it by less than ``rtol`` relative, else after
    ``max_iter`` iterations.
    """
    K, X, z, lam, (A, B) = _problem(K, X, z, lam, seed)
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    f = _Quadratic(K, X, lam)
    if A0 is not None:
        A = np.array(A0, dtype=np.float64)
    if B0 is not None:
        B = np.array(B0, dtype=np.float64)
    S_inv = np.linalg.pinv(f.S)
    Q_pinv = np.linalg.pinv(f.Q)

    def step(state: tuple[np.ndarray, ...], _val: float) -> tuple[tuple[np.ndarray, ...], float] | None:
        A, B = state
        if method == "als":
            B = f.S @ A.T @ np.linalg.pinv(A @ f.S @ A.T)
            BQ = B.T @ f.Q
            A = np.linalg.pinv(BQ @ B) @ BQ
            return (A, B), f.value(A, B)
        gA, gB, _ = f.grads(A, B)
        if method == "scaled-gd":
            gA = _damped_inv(B.T @ f.Q @ B, damping) @ gA @ S_inv
            gB = Q_pinv @ gB @ _damped_inv(A @ f.S @ A.T, damping)
        t, new = f.exact_step(A, B, gA, gB)
        if t <= 0:  # no descent possible along the ray: a stationary point
            return None
        return (A - t * gA, B - t * gB), new

    (A, B), _, it, converged, history = _descend((A, B), f.value(A, B), step, max_iter=max_iter, atol=atol,
                                                 rtol=rtol, record_every=record_every)
    val = f.value(A, B)  # recompute, not the line search's polynomial value
    history.append(val)
    return GDResult(A=A, B=B, objective=val, iterations=it, converged=converged, history=history)


def end_to_end(K0: np.ndarray, X: np.ndarray, z: int, lam: float, *, seed: int = 0, max_iter: int = 20_000,
               atol: float = 1e-14, rtol: float = 1e-10, record_every: int = 50) -> GDResult:
    """The end-to-end benchmark: train A, B and the server's task matrix K' together (K' from K0).

    Loss: mean ||K0 x - K' B A x||^2 + lam ||x - BAx||^2; the target still uses the original K0,
    but nothing keeps K' = K0, so the codec is not guided by a fixed task module.  Analytic
    gradients (E = K0 - K'BA, R = I - BA, S = E[x x^T]):
      grad_K' = -2 E S A^T B^T,  grad_B = -2 K'^T E S A^T - 2 lam R S A^T,
      grad_A = -2 B^T K'^T E S - 2 lam B^T R S.
    Steepest descent on all three with an exact line search (the loss is a degree-6 polynomial
    along the ray), the same start and stopping rule as ``weighted_gd``'s "gd".
    """
    K0, X, z, lam, (A, B) = _problem(K0, X, z, lam, seed)
    S = _second_moment(X)
    eye = np.eye(K0.shape[1])

    def value(Ks: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
        BA = B @ A
        E = K0 - Ks @ BA
        R = eye - BA
        return float(np.vdot(E @ S, E) + lam * np.vdot(R @ S, R))

    deg = {k: np.add.outer(np.arange(k), np.arange(k)).ravel() for k in (3, 4)}

    def poly_sq(mats: np.ndarray) -> np.ndarray:
        """Coefficients (lowest first) of tr(M(t) S M(t)^T) for M(t) = sum_i t^i mats[i]."""
        G = np.einsum("imn,jmn->ij", mats @ S, mats)
        return np.bincount(deg[len(mats)], weights=G.ravel())

    def step(state: tuple[np.ndarray, ...], val: float) -> tuple[tuple[np.ndarray, ...], float] | None:
        Ks, A, B = state
        BA = B @ A
        E = K0 - Ks @ BA
        ES = E @ S
        RS = (eye - BA) @ S
        gK = -2 * ES @ BA.T
        gB = -2 * Ks.T @ ES @ A.T - 2 * lam * RS @ A.T
        gA = -2 * B.T @ Ks.T @ ES - 2 * lam * B.T @ RS
        # along the ray: BA(t) = P0 + t P1 + t^2 P2, K'(t) BA(t) cubic, so the loss has degree 6
        P1 = -(gB @ A + B @ gA)
        P2 = gB @ gA
        E_t = [E, -(Ks @ P1 - gK @ BA), -(Ks @ P2 - gK @ P1), gK @ P2]
        coef = poly_sq(np.stack(E_t))
        coef[:5] += lam * poly_sq(np.stack([eye - BA, -P1, -P2]))
        roots = np.roots(np.polyder(coef[::-1]))
        ts = [r.real for r in roots if abs(r.imag) <= 1e-8 * (1 + abs(r)) and r.real > 0]
        if not ts:
            return None
        t = min(ts, key=lambda r: float(np.polyval(coef[::-1], r)))
        nxt = (Ks - t * gK, A - t * gA, B - t * gB)
        new = value(*nxt)
        return None if new >= val else (nxt, new)  # new >= val: the round-off floor, nothing left to gain

    (Ks, A, B), val, it, converged, history = _descend((K0.copy(), A, B), value(K0, A, B), step,
                                                       max_iter=max_iter, atol=atol, rtol=rtol,
                                                       record_every=record_every)
    history.append(val)
    return GDResult(A=A, B=B, objective=float(val), iterations=it, converged=converged, history=history,
                    K_server=Ks)
