"""The linear recipe (paper Section II-C, Theorem 1, appendix gradients): math, solvers and train_point."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tasknet_edge.codec import linear as lin
from tasknet_edge.errors import UserError
from tasknet_edge.recipes.linear import RECIPE


@pytest.fixture(scope="module")
def prob() -> lin.LinearProblem:
    return lin.make_problem()


# --- Theorem 1 -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n,m,rank", [(6, 3, 3), (8, 4, 2), (5, 5, 5), (7, 2, 1)])
def test_theorem1_zero_task_loss_for_any_x(n: int, m: int, rank: int) -> None:
    p = lin.make_problem(n=n, m=m, rank=rank, seed=3, n_samples=200)
    A, B = lin.analytic_task_aware(p.K, rank)
    assert A.shape == (rank, n) and B.shape == (n, rank)
    np.testing.assert_allclose(p.K @ B @ A, p.K, atol=1e-12)  # K B A = K: exact for every x
    x_any = np.random.default_rng(1).standard_normal((100, n)) * 100  # far outside the data distribution
    task, _ = lin.losses(p.K, A, B, x_any)
    assert task < 1e-20 * np.mean(np.sum((x_any @ p.K.T) ** 2, axis=1))
    assert lin.losses(p.K, A, B, p.x_test)[0] < 1e-10


def test_no_zero_task_loss_below_rank(prob: lin.LinearProblem) -> None:
    K, r = prob.K, lin.rank_of(prob.K)
    z = r - 1
    A, B = lin.analytic_task_aware(K, z, prob.x_train)
    gd = lin.weighted_gd(K, prob.x_train, z, 0.0, seed=1)
    rnd = lin._init(np.random.default_rng(2), prob.n, z)
    for a, b in ((A, B), (gd.A, gd.B), rnd):  # the rank argument: rank(K B A) <= Z < r
        assert np.linalg.matrix_rank(K @ b @ a) <= z < r
    _, _, opt = lin.weighted_optimum(K, prob.x_train, z, 0.0)
    assert opt > 0.5  # the global minimum over all rank-(r-1) codecs is far from zero
    assert lin.objective(K, A, B, prob.x_train, 0.0) == pytest.approx(opt, rel=1e-9)
    assert gd.objective >= opt - 1e-9 and gd.objective == pytest.approx(opt, rel=1e-6)
    assert lin.losses(K, A, B, prob.x_test)[0] > 0.5 and lin.losses(K, gd.A, gd.B, prob.x_test)[0] > 0.5
    # data-free truncation: task loss on isotropic x is the dropped singular value squared
    A0, B0 = lin.analytic_task_aware(K, z)
    s = np.linalg.svd(K, compute_uv=False)
    assert np.linalg.norm(K - K @ B0 @ A0, "fro") ** 2 == pytest.approx(np.sum(s[z:r] ** 2), rel=1e-9)


def test_padding_above_rank(prob: lin.LinearProblem) -> None:
    K, r = prob.K, lin.rank_of(prob.K)
    Ap, Bp = lin.analytic_task_aware(K, r + 2, prob.x_train)
    Az, Bz = lin.analytic_task_aware(K, r + 2, prob.x_train, pad="zeros")
    np.testing.assert_allclose(Ap @ Ap.T, np.eye(r + 2), atol=1e-12)
    tp, rp = lin.losses(K, Ap, Bp, prob.x_test)
    tz, rz = lin.losses(K, Az, Bz, prob.x_test)
    assert tp < 1e-20 and tz < 1e-20 and rp < rz  # spare dimensions spent on reconstruction


# --- gradients and line search ---------------------------------------------------------------------------

def test_analytic_gradients_match_finite_differences(prob: lin.LinearProblem) -> None:
    rng = np.random.default_rng(0)
    X = prob.x_train[:50]
    A, B = rng.standard_normal((2, 6)), rng.standard_normal((6, 2))
    lam, h = 0.3, 1e-6
    gA, gB = lin.gradients(prob.K, A, B, X, lam)
    for M, G in ((A, gA), (B, gB)):
        fd = np.zeros_like(M)
        for idx in np.ndindex(M.shape):
            old = M[idx]
            M[idx] = old + h
            fp = lin.objective(prob.K, A, B, X, lam)
            M[idx] = old - h
            fm = lin.objective(prob.K, A, B, X, lam)
            M[idx] = old
            fd[idx] = (fp - fm) / (2 * h)
        np.testing.assert_allclose(G, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    # the solver's sufficient-statistics form is the same function and gradient
    q = lin._Quadratic(prob.K, X, lam)
    qA, qB, qv = q.grads(A, B)
    np.testing.assert_allclose(qA, gA, rtol=1e-10)
    np.testing.assert_allclose(qB, gB, rtol=1e-10)
    assert qv == pytest.approx(lin.objective(prob.K, A, B, X, lam), rel=1e-12)


def test_exact_line_search_is_the_minimum_along_the_ray(prob: lin.LinearProblem) -> None:
    rng = np.random.default_rng(4)
    q = lin._Quadratic(prob.K, prob.x_train, 0.1)
    A, B = rng.standard_normal((3, 6)) / 3, rng.standard_normal((6, 3)) / 3
    gA, gB, _ = q.grads(A, B)
    t, ft = q.exact_step(A, B, gA, gB)
    assert t > 0 and ft == pytest.approx(q.value(A - t * gA, B - t * gB), rel=1e-9)
    grid = np.linspace(0, 3 * t, 301)
    assert ft <= min(q.value(A - s * gA, B - s * gB) for s in grid) + 1e-12


def test_cubic_roots_match_numpy() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        c = rng.standard_normal(4)
        ours = sorted(lin._cubic_real_roots(*c))
        ref = sorted(r.real for r in np.roots(c) if abs(r.imag) < 1e-9)
        assert len(ours) == len(ref)
        np.testing.assert_allclose(ours, ref, rtol=1e-7, atol=1e-9)


# --- solvers ---------------------------------------------------------------------------------------------

def test_gd_reaches_zero_task_loss_at_rank(prob: lin.LinearProblem) -> None:
    r = lin.rank_of(prob.K)
    res = lin.weighted_gd(prob.K, prob.x_train, r, 0.0, seed=0)
    assert res.history[0] > 1.0  # a random start, not the analytic answer
    assert res.converged and res.iterations < 5000
    assert lin.losses(prob.K, res.A, res.B, prob.x_test)[0] < 1e-10


def test_weighted_gd_trades_a_little_task_loss_for_reconstruction(prob: lin.LinearProblem) -> None:
    K, r, lam = prob.K, lin.rank_of(prob.K), RECIPE.default_lam
    A, B = lin.analytic_task_aware(K, r, prob.x_train)
    ta_task, ta_recon = lin.losses(K, A, B, prob.x_test)
    res = lin.weighted_gd(K, prob.x_train, r, lam, seed=0)
    w_task, w_recon = lin.losses(K, res.A, res.B, prob.x_test)
    nothing = np.mean(np.sum((prob.x_test @ K.T) ** 2, axis=1))
    assert res.converged
    assert w_recon < 0.6 * ta_recon  # much better reconstruction than Theorem 1's B = V ...
    assert w_task < 0.02 * nothing  # ... for a task loss still ~1% of sending nothing
    _, _, opt = lin.weighted_optimum(K, prob.x_train, r, lam)
    assert res.objective == pytest.approx(opt, rel=1e-6)  # the global minimum (Eckart-Young)
    for method in ("scaled-gd", "als"):
        other = lin.weighted_gd(K, prob.x_train, r, lam, seed=1, method=method)
        assert other.converged and other.objective == pytest.approx(opt, rel=1e-8)


def test_pca_task_loss_far_above_task_aware(prob: lin.LinearProblem) -> None:
    r = lin.rank_of(prob.K)
    A, B = lin.pca_codec(prob.x_train, r)
    pca_task, pca_recon = lin.losses(prob.K, A, B, prob.x_test)
    At, Bt = lin.analytic_task_aware(prob.K, r, prob.x_train)
    ta_task, ta_recon = lin.losses(prob.K, At, Bt, prob.x_test)
    assert pca_task > 1.0 and pca_task > 1e6 * ta_task
    assert pca_recon < ta_recon  # PCA is the reconstruction optimum
    assert lin.objective(prob.K, A, B, prob.x_train, 1e9) / 1e9 == pytest.approx(
        lin.weighted_optimum(prob.K, prob.x_train, r, 1e9)[2] / 1e9, rel=1e-4)


def test_end_to_end_runs_and_decreases(prob: lin.LinearProblem) -> None:
    res = lin.end_to_end(prob.K, prob.x_train, 2, 0.1, seed=0, max_iter=400)
    assert res.K_server is not None and res.K_server.shape == prob.K.shape
    task, recon = lin.losses(prob.K, res.A, res.B, prob.x_test, K_server=res.K_server)
    assert np.isfinite(task) and np.isfinite(recon) and res.iterations > 0
    assert all(b <= a + 1e-12 for a, b in zip(res.history, res.history[1:], strict=False))
    assert res.objective < 0.5 * res.history[0]
    # trainable K' cannot beat the fixed-K optimum: that is already Eckart-Young's bound
    assert res.objective >= lin.weighted_optimum(prob.K, prob.x_train, 2, 0.1)[2] - 1e-9


# --- data and recipe -------------------------------------------------------------------------------------

def test_make_problem_deterministic_and_validated() -> None:
    a, b = lin.make_problem(seed=7, n_samples=50), lin.make_problem(seed=7, n_samples=50)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.x_test, b.x_test)
    assert not np.allclose(a.x_train, a.x_test)
    assert lin.rank_of(a.K) == 3
    for bad in ({"rank": 4}, {"rank": 0}, {"n": 2.5}, {"mixing": 2.0}, {"n_samples": 0}):
        with pytest.raises(UserError):
            lin.make_problem(**bad)
    with pytest.raises(UserError):
        lin.weighted_gd(a.K, a.x_train, 7, 0.1)
    with pytest.raises(UserError):
        lin.weighted_gd(a.K, a.x_train, 2, -1.0)
    with pytest.raises(UserError):
        lin.weighted_gd(a.K, a.x_train[:, :4], 2, 0.1)


REQUIRED = {"recipe", "scheme", "z", "lam", "cut", "test_accuracy", "uncompressed_test_accuracy", "task_metric",
            "task_loss", "recon_loss", "payload_bytes", "payload_bytes_float32", "train_seconds", "rank_K", "n", "m"}
EXTRA = {"tasknet": {"iterations", "converged"}, "task-aware": {"gd_task_loss", "gd_iterations", "gd_converged"},
         "end-to-end": {"iterations", "converged", "task_loss_original_K"}, "task-agnostic": set(),
         "uncompressed": set()}


@pytest.mark.parametrize("scheme", list(EXTRA))
def test_train_point_keys(scheme: str, tmp_path) -> None:
    d = RECIPE.train_point(scheme, 3, RECIPE.default_lam, None, tmp_path, 0, max_iter=300, sweep_only_opt=1)
    assert REQUIRED | EXTRA[scheme] <= set(d)
    json.dumps(d)  # plain Python types only
    assert d["recipe"] == "linear" and d["scheme"] == scheme and d["cut"] is None and d["test_accuracy"] is None
    assert d["task_metric"] == "task_loss" and d["rank_K"] == 3 and (d["n"], d["m"]) == (6, 3)
    assert d["payload_bytes"] == d["z"] and d["payload_bytes_float32"] == 4 * d["z"]
    assert d["z"] == (6 if scheme == "uncompressed" else 3) and d["ignored_opts"] == ["sweep_only_opt"]
    assert np.isfinite(d["task_loss"]) and np.isfinite(d["recon_loss"])
    assert list(tmp_path.iterdir()) == []  # the caller writes metrics.json, not the recipe
    if scheme == "task-aware":
        assert d["lam"] == 0.0 and d["task_loss"] < 1e-10


def test_train_point_rejects_bad_input() -> None:
    for args in (("bogus", 3, 0.1, None), ("tasknet", 3, 0.0, None), ("tasknet", 0, 0.1, None),
                 ("tasknet", 7, 0.1, None), ("task-aware", 3, 0.0, "layer1"), ("task-aware", None, 0.0, None)):
        with pytest.raises(UserError):
            RECIPE.train_point(*args, run_dir=None, seed=0)
    with pytest.raises(UserError):
        RECIPE.train_point("tasknet", 3, 0.1, None, None, 0, method="newton")


def test_load_data_splits() -> None:
    s = RECIPE.load_data()
    K = np.array(s.info["K"])
    assert s.train.x.shape == (1000, 6) and s.test.y.shape == (1000, 3) and s.train.x.dtype == np.float64
    np.testing.assert_allclose(s.valid.y, s.valid.x @ K.T)
    assert len(s.sha256) == 64 and s.sha256 == RECIPE.load_data().sha256
    assert RECIPE.cuts() == [] and RECIPE.name == "linear" and RECIPE.task == "regression"
    assert RECIPE.default_zs == [1, 2, 3, 4, 5, 6]
