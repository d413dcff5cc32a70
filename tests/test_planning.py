"""The planning package: seeded environments, exact collision checks, the optimal expert, the batched
neural planner's success metric (known cases, seconds)."""

from __future__ import annotations

import numpy as np
import pytest

from tasknet_edge.planning import envs
from tasknet_edge.planning.dataset import PlanningConfig, densify, generate, load
from tasknet_edge.planning.expert import MARGIN, Expert
from tasknet_edge.planning.geometry import path_collides, path_length, points_collide, segments_collide
from tasknet_edge.planning.planner import Loop, contract, metrics, plan_batch

ONE_BOX = envs.Environment("simple2d", 0, np.array([[-2.5, -2.5]]), np.array([[2.5, 2.5]]), np.zeros((1400, 2)))


def _seg(a, b, env=ONE_BOX):
    a, b = np.array(a, float), np.array(b, float)
    return bool(segments_collide(a[None], b[None], env.lo[None], env.hi[None])[0])


def test_generator_is_seeded_and_shaped():
    a, b, c = envs.simple2d(3), envs.simple2d(3), envs.simple2d(4)
    assert np.array_equal(a.cloud, b.cloud) and np.array_equal(a.lo, b.lo)
    assert not np.array_equal(a.lo, c.lo)
    assert a.cloud.shape == (1400, 2) and a.lo.shape == (7, 2)
    assert np.allclose(a.hi - a.lo, 5.0) and np.all(np.abs(a.cloud) <= 20)
    # every cloud point lies in a box (on or inside it), 200 per box in box order
    for k in range(7):
        pts = a.cloud[200 * k : 200 * (k + 1)]
        assert np.all((pts >= a.lo[k]) & (pts <= a.hi[k]))
    m1, m2 = envs.mars(2), envs.mars(2)
    assert np.array_equal(m1.cloud, m2.cloud) and m1.cloud.shape == (1400, 2) and len(m1.lo) > 10
    steep = envs.steep_cells(envs.height_field(2))
    assert steep.sum() == len(m1.lo)


def test_collision_checks_known_cases():
    assert _seg((-10, 0), (10, 0))  # straight through the box
    assert not _seg((-10, 2.5), (10, 2.5))  # along its top edge: touching is free
    assert not _seg((-10, 3), (10, 3))  # above it
    assert _seg((-3, -3), (3, 3))  # through the diagonal
    assert not _seg((2.5, 2.5), (5, 5))  # from a corner outwards
    assert _seg((0, 0), (1, 1))  # wholly inside
    assert not _seg((-3, 0), (-3, 0.5))  # a short segment beside it
    assert _seg((-2.4, -10), (-2.4, 10))  # vertical, just inside the left edge
    p = np.array([[0, 0], [2.5, 0], [3, 0], [2.4, 2.4]], float)
    assert points_collide(p, ONE_BOX.lo[None], ONE_BOX.hi[None]).tolist() == [True, False, False, True]


def test_expert_is_optimal_and_collision_free_on_known_cases():
    ex = Expert(ONE_BOX)
    p = ex.plan(np.array([-10.0, 0.0]), np.array([10.0, 0.0]))
    h = 2.5 + MARGIN
    assert path_length(p) == pytest.approx(2 * np.hypot(10 - h, h) + 2 * h)  # around the box by two corners
    assert not path_collides(p, ONE_BOX.lo, ONE_BOX.hi)
    q = ex.plan(np.array([-10.0, 5.0]), np.array([10.0, 5.0]))
    assert len(q) == 2 and path_length(q) == pytest.approx(20.0)  # it sees the goal: a straight line
    assert ex.plan(np.array([0.0, 0.0]), np.array([10.0, 0.0])) is None  # a start inside an obstacle
    env = envs.simple2d(7)
    rng = np.random.default_rng(0)
    exp = Expert(env)
    pts = envs.sample_free(env, 40, rng)
    for s, g in zip(pts[::2], pts[1::2], strict=True):
        path = exp.plan(s, g)
        assert path is not None and not path_collides(path, env.lo, env.hi)
        assert path_length(path) >= np.linalg.norm(g - s) - 1e-9


def _greedy(rng):
    def step(z, cur, goal):
        d = goal - cur
        n = np.linalg.norm(d, axis=1, keepdims=True) + 1e-9
        return cur + d / n * np.minimum(n, 3.0) + rng.normal(0, 1.5, cur.shape)
    return step


def test_planner_counts_a_colliding_path_as_failure():
    start, goal = np.array([[-10.0, 0.0]]), np.array([[10.0, 0.0]])
    lo, hi = ONE_BOX.lo[None], ONE_BOX.hi[None]

    def straight(z, cur, goal):  # always steps onto the goal: the only path crosses the box
        return goal.copy()
    r = plan_batch(straight, np.zeros((1, 28)), start, goal, lo, hi, Loop(max_steps=4, replans=3))
    assert not r.success[0] and np.isnan(r.cost[0])
    assert metrics(r, np.array([20.0]))["success_rate"] == 0.0
    r = plan_batch(_greedy(np.random.default_rng(1)), np.zeros((1, 28)), start, goal, lo, hi)
    assert r.success[0] and not path_collides(r.paths[0], ONE_BOX.lo, ONE_BOX.hi)
    assert r.cost[0] >= 2 * np.hypot(7.5, 2.5) + 5 - 1e-9  # never shorter than the true optimum


def test_first_plan_success_is_before_replanning():
    start, goal = np.array([[-10.0, 0.0]] * 8), np.array([[10.0, 0.0]] * 8)
    lo, hi = np.repeat(ONE_BOX.lo[None], 8, 0), np.repeat(ONE_BOX.hi[None], 8, 0)
    greedy, calls = _greedy(np.random.default_rng(2)), []

    def step(z, cur, tgt):  # the first plan jumps onto the goal through the box; the replans step around
        calls.append(1)
        return tgt.copy() if len(calls) == 1 else greedy(z, cur, tgt)
    r = plan_batch(step, np.zeros((8, 28)), start, goal, lo, hi)
    m = metrics(r, np.full(8, 20.0))
    assert not r.first_success.any() and m["first_plan_success"] == 0.0 and m["success_rate"] > 0
    none = plan_batch(greedy, np.zeros((8, 28)), start, goal, lo, hi, Loop(replans=0))
    assert (none.success == none.first_success).all()


def test_problems_need_a_planner_and_steps_are_short():
    cfg = PlanningConfig(train_envs=3, train_paths=4, seen_envs=3, seen_paths=1, valid_envs=1, valid_paths=2, unseen_envs=1,
                         unseen_paths=2, ood_envs=1, ood_paths=2, cae_envs=1)
    splits, _ = generate(cfg)
    for sp in splits.values():  # blocked_only: no start sees its goal, so every expert path bends
        assert all(len(sp.path(i)) >= 3 for i in range(len(sp)))
        assert segments_collide(sp.start, sp.goal, sp.lo[sp.env], sp.hi[sp.env]).all()
    tr = splits["train"]
    path = tr.path(0)
    dense = densify(path, 2.0)
    assert np.allclose(dense[[0, -1]], path[[0, -1]]) and np.linalg.norm(np.diff(dense, axis=0), axis=1).max() <= 2.0
    assert path_length(dense) == pytest.approx(path_length(path))  # the same path, cut into steps
    assert all(any(np.allclose(c, d) for d in dense) for c in path)  # corners kept
    e, cur, goal, nxt = tr.steps(2.0)
    assert np.linalg.norm(nxt - cur, axis=1).max() <= 2.0 + 1e-9 and len(e) > len(tr.steps()[0])


def test_contraction_keeps_endpoints_and_removes_detours():
    path = np.array([[-10, 5], [-5, 8], [0, 6], [5, 9], [10, 5]], float)
    c = contract(path, ONE_BOX.lo, ONE_BOX.hi)
    assert np.array_equal(c, path[[0, -1]])


def test_splits_are_seeded_disjoint_and_cached(tmp_path):
    cfg = PlanningConfig(train_envs=4, train_paths=3, seen_envs=4, seen_paths=2, valid_envs=1, valid_paths=2, unseen_envs=2, unseen_paths=2, ood_envs=1,
                         ood_paths=2, cae_envs=3)
    a, cae = load(cfg, tmp_path, log=lambda _m: None)
    b, _ = load(cfg, tmp_path, log=lambda _m: None)  # from the cache
    c, _ = generate(cfg)
    for s in a:
        assert np.array_equal(a[s].start, b[s].start) and np.array_equal(a[s].start, c[s].start)
    assert len(a["train"]) == 12 and len(a["seen"]) == 8 and len(a["unseen"]) == 4 and cae.shape == (3, 1400, 2)
    train_pairs = {(tuple(s), tuple(g)) for s, g in zip(a["train"].start, a["train"].goal, strict=True)}
    assert not train_pairs & {(tuple(s), tuple(g)) for s, g in zip(a["seen"].start, a["seen"].goal, strict=True)}
    assert np.array_equal(a["seen"].clouds, a["train"].clouds)  # seen: the training environments
    assert not np.isin(a["unseen"].clouds[:, 0, 0], a["train"].clouds[:, 0, 0]).any()
    e, cur, goal, nxt = a["train"].steps()
    assert len(e) == 2 * sum(len(a["train"].path(i)) - 1 for i in range(12))


def test_code_probes_replace_the_code_and_turns_weigh_more():
    import torch

    from tasknet_edge.planning.train import probe_embeddings, step_weights

    e = torch.arange(12.0).reshape(4, 3)
    codes = probe_embeddings(e)
    assert torch.equal(codes["own"], e) and not codes["zero"].any()
    # every environment gets another environment's code, none its own
    assert all(not torch.equal(codes["shuffled"][i], e[i]) for i in range(4))
    assert sorted(codes["shuffled"].tolist()) == sorted(e.tolist())
    cur, goal = torch.zeros(2, 2), torch.tensor([[10.0, 0.0], [10.0, 0.0]])
    nxt = torch.tensor([[4.0, 0.0], [0.0, 4.0]])  # straight for the goal; a right-angle turn
    w = step_weights(cur, goal, nxt, turn_weight=8.0)
    assert w.mean().item() == pytest.approx(1.0) and w[1] / w[0] == pytest.approx(9.0)
    assert torch.allclose(step_weights(cur, goal, nxt, 0.0), torch.ones(2))


def test_shortcut_keeps_a_path_free_and_never_lengthens_it():
    from tasknet_edge.planning.planner import shortcut

    detour = np.array([[-10.0, 0.0], [-10.0, 10.0], [10.0, 10.0], [10.0, 0.0]])  # around the box, far out
    checks = np.zeros(1, dtype=np.int64)
    short = shortcut(detour, ONE_BOX.lo, ONE_BOX.hi, 1.0, checks)
    assert np.allclose(short[[0, -1]], detour[[0, -1]]) and not path_collides(short, ONE_BOX.lo, ONE_BOX.hi)
    h = 2.5 + MARGIN
    assert 2 * np.hypot(10 - h, h) + 2 * h - 1e-9 <= path_length(short) < 0.8 * path_length(detour)
    assert checks[0] == len(densify(detour, 1.0)) * (len(densify(detour, 1.0)) - 1) // 2  # every pair checked


def test_exploration_changes_the_replans_only_and_checks_are_counted():
    start, goal = np.array([[-10.0, 0.0]] * 8), np.array([[10.0, 0.0]] * 8)
    lo, hi = np.repeat(ONE_BOX.lo[None], 8, 0), np.repeat(ONE_BOX.hi[None], 8, 0)
    runs = [plan_batch(_greedy(np.random.default_rng(3)), np.zeros((8, 28)), start, goal, lo, hi,
                       Loop(explore=e, replans=r)) for e, r in ((0.0, 0), (3.0, 0), (3.0, 10))]
    assert all((r.first_success == runs[0].first_success).all() for r in runs)  # the first plan is the step's own
    assert (runs[0].checks == runs[1].checks).all() and (runs[2].checks >= runs[0].checks).all()
    assert runs[0].checks.min() > 0 and runs[2].success.sum() >= runs[0].success.sum()


def test_pulling_takes_a_path_onto_the_box_corners_and_never_lengthens_it():
    from tasknet_edge.planning.planner import pull

    around = np.array([[-10.0, 0.0], [-5.0, 4.0], [0.0, 6.0], [5.0, 4.0], [10.0, 0.0]])
    checks = np.zeros(3, dtype=np.int64)
    lengths = [path_length(around)]
    for rounds in (1, 5, 40):
        (p,) = pull([around], ONE_BOX.lo[None], ONE_BOX.hi[None], rounds, checks, np.array([2]))
        assert np.array_equal(p[[0, -1]], around[[0, -1]]) and not path_collides(p, ONE_BOX.lo, ONE_BOX.hi)
        lengths.append(path_length(p))
    assert lengths == sorted(lengths, reverse=True) and checks[2] > 0 and not checks[:2].any()
    optimum = 2 * np.hypot(7.5, 2.5) + 5  # over the two top corners (touching is free)
    assert optimum - 1e-9 <= lengths[-1] <= 1.005 * optimum < lengths[1]


def test_best_of_k_keeps_each_problems_shortest_successful_sample():
    start, goal = np.array([[-10.0, 0.0]] * 6), np.array([[10.0, 0.0]] * 6)
    lo, hi = np.repeat(ONE_BOX.lo[None], 6, 0), np.repeat(ONE_BOX.hi[None], 6, 0)
    loop = Loop(replans=1, shortcut=1.0, pull=3)
    best = plan_batch(_greedy(np.random.default_rng(4)), np.zeros((6, 28)), start, goal, lo, hi,
                      Loop(replans=1, shortcut=1.0, pull=3, samples=4))
    # the same draws, planned as one batch of 4 x 6 problems with K = 1: copy k of problem i at row 6k + i
    rep = lambda a: np.concatenate([a] * 4)  # noqa: E731
    each = plan_batch(_greedy(np.random.default_rng(4)), rep(np.zeros((6, 28))), rep(start), rep(goal), rep(lo),
                      rep(hi), loop)
    ok, cost = each.success.reshape(4, 6), np.where(each.success, each.cost, np.inf).reshape(4, 6)
    assert 0 < ok.sum() < 24  # some samples fail: a problem succeeds when any of its samples does
    assert (best.success == ok.any(0)).all() and (best.first_success == each.first_success.reshape(4, 6).any(0)).all()
    assert np.allclose(best.cost[best.success], cost.min(0)[best.success]) and np.isnan(best.cost[~best.success]).all()
    assert (best.checks == each.checks.reshape(4, 6).sum(0)).all()
    for i in np.nonzero(best.success)[0]:
        assert not path_collides(best.paths[i], ONE_BOX.lo, ONE_BOX.hi)
        assert path_length(best.paths[i]) == pytest.approx(best.cost[i])
