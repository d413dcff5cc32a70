"""The paper's central claim on tiny data, the restart rules themselves, and self-describing checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tasknet_edge.train import restarts
from tasknet_edge.train.context import build_context
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.point import train_point


@pytest.fixture(scope="session")
def small(mnist_home):
    """1,000 training digits: the slice the restart tests train on (train_point trains on its context's
    slice; the ``limit`` of the options it is given does not cut it again)."""
    return build_context("mnist", opts=TrainOptions(limit=1000, test_limit=300), home=mnist_home,
                         log=lambda *_: None)


@pytest.mark.slow
def test_tasknet_at_z2_beats_chance_and_the_task_agnostic_codec(mnist_home, tmp_path):
    """Algorithm 1's claim on a slice, seeded: two task-aware bytes carry the class, two reconstruction-
    trained values do not (6,000 digits, 2 epochs each at twice the default peak rate: measured 0.51 for tasknet,
    0.09 for task-agnostic; 4 epochs at the default rate gave 0.80 in twice the time)."""
    ctx = build_context("mnist", opts=TrainOptions(limit=6000, test_limit=1000), home=mnist_home,
                        log=lambda *_: None)
    opts = TrainOptions(epochs=2, limit=6000, batch_size=32, lr=6e-3, max_restarts=0, progress=False,
                        warmup_steps=0, temperature=4.0)
    tn = train_point(ctx, "tasknet", 2, 0.01, tmp_path / "tn", opts, log=lambda *_: None)
    ag = train_point(ctx, "task-agnostic", 2, 0.01, tmp_path / "ag", opts, log=lambda *_: None)
    assert ctx.task_info["test_accuracy"] > 0.9
    # The baseline learned its own objective, so beating it means something: no attempt collapsed, and its
    # test reconstruction is clearly below sending nothing (the training mean; measured 0.81 of it, where the
    # collapse rule draws the line at 0.97).
    x_train, x_test = (np.asarray(ctx.inputs[s], dtype=np.float64) for s in ("train", "test"))
    mean_mse = float(((x_test - x_train.mean(axis=0)) ** 2).mean())
    assert not ag["restart_reasons"], ag["restart_reasons"]
    assert ag["recon_loss"] < 0.9 * mean_mse, (ag["recon_loss"], mean_mse)
    assert tn["test_accuracy"] > 0.35, tn["test_accuracy"]  # chance is 0.1
    assert tn["test_accuracy"] > ag["test_accuracy"] + 0.15, (tn["test_accuracy"], ag["test_accuracy"])
    assert tn["agreement_with_f"] > ag["agreement_with_f"]


def test_chance_threshold_and_when_it_is_judged():
    assert restarts.chance_threshold(10) == pytest.approx(0.3)  # 3x chance
    assert restarts.chance_threshold(2) == 0.5  # capped: 3x chance would be 1.5
    assert restarts.judged_after(10) == 3 and restarts.judged_after(4) == 2 and restarts.judged_after(1) == 1
    assert not restarts.is_stuck(0.05, 10, epoch=2, epochs=10)  # still in its warm-up
    assert restarts.is_stuck(0.05, 10, epoch=3, epochs=10)
    assert not restarts.is_stuck(0.31, 10, epoch=3, epochs=10)
    assert not restarts.is_stuck(None, 10, epoch=9, epochs=10)  # no accuracy (a regressor): never stuck


def test_floor_rule():
    assert restarts.restart_reason(0.970, stuck=False, floor=0.974) is None  # within 0.5 points
    why = restarts.restart_reason(0.968, stuck=False, floor=0.974)
    assert why is not None and "below a smaller Z's 0.9740" in why
    assert restarts.restart_reason(0.1, stuck=False, floor=None) is None
    assert "stuck" in restarts.restart_reason(0.1, stuck=True, floor=None)
    assert restarts.attempt_settings(7, 4e-3, 0) == (7, 4e-3)
    assert restarts.attempt_settings(7, 4e-3, 2) == (2007, 1e-3)


def test_restart_rules_at_their_boundaries():
    assert restarts.chance_threshold(1) == 0.5 and restarts.chance_threshold(6) == 0.5
    assert restarts.chance_threshold(7) == pytest.approx(3 / 7) and restarts.chance_threshold(100) == pytest.approx(0.03)
    assert [restarts.judged_after(e) for e in (1, 2, 3, 4, 10, 11, 20)] == [1, 1, 1, 2, 3, 4, 6]
    assert restarts.is_stuck(0.29, 10, epoch=1, epochs=1) and not restarts.is_stuck(0.3, 10, epoch=1, epochs=1)
    assert restarts.is_stuck(0.49, 2, epoch=2, epochs=4) and not restarts.is_stuck(0.49, 2, epoch=1, epochs=4)
    # collapsed from COLLAPSE_RATIO of the mean's error on, once judged; never without a mean to compare with
    assert restarts.is_collapsed(0.97, 1.0, epoch=3, epochs=10) and not restarts.is_collapsed(0.969, 1.0, 3, 10)
    assert not restarts.is_collapsed(2.0, 1.0, epoch=2, epochs=10) and not restarts.is_collapsed(1.0, 0.0, 3, 10)
    assert restarts.rules_for(True, True) == ["stuck-near-chance", "floor"] and restarts.rules_for(True, False) == []
    assert restarts.rules_for(False, False) == ["collapse"]
    # the floor: exactly FLOOR_MARGIN below is accepted, a hair more is not; collapse, then stuck, take precedence
    assert restarts.restart_reason(0.969, stuck=False, floor=0.974) is None
    assert restarts.restart_reason(0.9689, stuck=False, floor=0.974) == (
        "valid accuracy 0.9689 below a smaller Z's 0.9740 by more than 0.5 points")
    assert restarts.restart_reason(None, stuck=False, floor=0.974) is None  # a regressor has no floor
    assert restarts.restart_reason(0.1, stuck=True, floor=0.9) == "stuck near chance (valid accuracy 0.100)"
    assert restarts.restart_reason(0.1, stuck=True, floor=0.9, collapsed=True).startswith("collapsed: ")
    assert restarts.attempt_settings(2**32 - 1, 1e-3, 1) == (999, 5e-4)  # the seed wraps, the rate halves
    assert restarts.attempt_settings(5, 8e-3, 3) == (3005, 1e-3)


def test_a_point_below_its_floor_is_restarted_and_says_why(small, tmp_path, monkeypatch):
    """The floor rule in train_point: an impossible floor forces every attempt; the best one is kept."""
    monkeypatch.setattr(restarts, "chance_threshold", lambda _n: 0.0)  # never stuck: the floor alone decides
    opts = TrainOptions(epochs=1, limit=1000, max_restarts=1, progress=False)
    m = train_point(small, "task-aware", 3, 0.0, tmp_path, opts, floor_accuracy=1.5, log=lambda *_: None)
    assert m["restarts"] == 1 and not m["recovered"]
    assert all("below a smaller Z's 1.5000" in r for r in m["restart_reasons"]) and len(m["restart_reasons"]) == 2
    assert [a["seed"] for a in m["attempts"]] == [0, 1000]
    valid = [a["valid"]["accuracy"] for a in m["attempts"]]
    assert m["chosen_attempt"] == int(np.argmax(valid))


def test_a_collapsed_task_agnostic_codec_is_restarted_and_says_why(small, tmp_path, monkeypatch):
    """The reconstruction-only codec is judged too, on its own objective: a message that carries nothing
    (reconstruction no better than the data mean) is a collapse, restarted and recorded."""
    import tasknet_edge.train.point as training

    assert restarts.is_collapsed(0.99, 1.0, epoch=1, epochs=1) and not restarts.is_collapsed(0.5, 1.0, 1, 1)
    assert restarts.rules_for(False, True) == ["collapse"]
    monkeypatch.setattr(training, "is_collapsed", lambda *a: True)  # as if every attempt collapsed
    opts = TrainOptions(epochs=1, limit=1000, max_restarts=1, progress=False)
    m = train_point(small, "task-agnostic", 2, 0.0, tmp_path, opts, log=lambda *_: None)
    assert m["restarts"] == 1 and m["restart_rules"] == ["collapse"]
    assert all(r.startswith("collapsed") for r in m["restart_reasons"]) and len(m["restart_reasons"]) == 2


def test_codec_checkpoint_describes_its_architecture(mnist_home, tmp_path, monkeypatch):
    """load_run rebuilds a codec from what it was built with, not from today's factory defaults."""
    import tasknet_edge.train.context as context
    from tasknet_edge.store.runs import load_run
    from tasknet_edge.train.sweep import sweep

    sweep("mnist", ["tasknet"], [4], [0.01], tmp_path, opts=TrainOptions(epochs=1, limit=600, test_limit=100,
          max_restarts=0, progress=False), home=mnist_home, log=lambda *_: None)
    ckpt = torch.load(tmp_path / "tasknet_z4_lam0.01" / "codec.pt", weights_only=True)
    assert ckpt["codec_config"]["z"] == 4 and ckpt["codec_config"]["in_shape"] == [1, 28, 28]

    def changed_factory(*a, **k):
        raise AssertionError("a self-describing checkpoint must not go through today's codec factory")

    monkeypatch.setattr(context, "build_codec", changed_factory)
    run = load_run(tmp_path / "tasknet_z4_lam0.01", load_data=False, home=mnist_home)
    assert run.codec.config == ckpt["codec_config"]
    assert json.loads((tmp_path / "tasknet_z4_lam0.01" / "metrics.json").read_text())["z"] == 4


def test_a_sweep_gives_each_larger_z_the_floor_of_its_smaller_z(mnist_home, tmp_path, monkeypatch):
    """The floor reaches train_point through the sweep (``sweep.floor_for``), not handed in: with a margin
    that refuses every point below its floor + 1, Z = 3 is restarted against Z = 2's chosen validation
    accuracy (capped by f's own), and Z = 2, with no smaller Z, is not."""
    from tasknet_edge.train.sweep import sweep

    monkeypatch.setattr(restarts, "FLOOR_MARGIN", -1.0)
    monkeypatch.setattr(restarts, "chance_threshold", lambda _n: 0.0)  # never stuck: the floor alone decides
    opts = TrainOptions(epochs=1, limit=600, test_limit=200, max_restarts=1, progress=False, message="scalar")
    res = sweep("mnist", ["tasknet"], [2, 3], [0.01], tmp_path, opts=opts, home=mnist_home, log=lambda *_: None)
    z2, z3 = res
    assert (z2["z"], z3["z"]) == (2, 3) and z2["restarts"] == 0, z2["restart_reasons"]
    own = build_context("mnist", opts=opts, home=mnist_home, log=lambda *_: None).task_info["valid_accuracy"]
    floor = min(z2["attempts"][z2["chosen_attempt"]]["valid"]["accuracy"], own)
    assert z3["restarts"] == 1 and len(z3["restart_reasons"]) == 2
    assert all(f"below a smaller Z's {floor:.4f}" in r for r in z3["restart_reasons"]), (floor, z3["restart_reasons"])


def test_the_floor_comes_from_the_same_chain_capped_by_f_and_only_for_task_trained_points(mnist_home, tmp_path,
                                                                                          monkeypatch):
    """``sweep.floor_for`` in a split sweep of three chains, each point's chosen validation accuracy fixed so
    every floor is known: task-aware Z = 3 gets Z = 2's 0.70 capped by f's own (set to 0.60); tasknet Z = 3
    its own chain's 0.30, not the 0.70 of the chain trained before it; task-agnostic (reconstruction only)
    no floor at all.  A margin that refuses every point below its floor + 1 makes each floor show in the
    restart reasons (none collapses, so none is restarted for another reason)."""
    import tasknet_edge.train.point as point_mod
    import tasknet_edge.train.sweep as sweep_mod

    fixed = {("task-aware", 2): 0.70, ("tasknet", 2): 0.30, ("task-agnostic", 2): 0.90}

    def chosen(m):  # what the floor reads of a finished point
        return fixed.get((m["scheme"], m["z"]), 0.0)

    def context(*a, **k):
        ctx = build_context(*a, **k)
        ctx.task_info["valid_accuracy"] = 0.60  # f's own: the cap
        return ctx

    monkeypatch.setattr(sweep_mod, "chosen_valid_accuracy", chosen)
    monkeypatch.setattr(sweep_mod, "build_context", context)
    monkeypatch.setattr(restarts, "FLOOR_MARGIN", -1.0)
    monkeypatch.setattr(restarts, "chance_threshold", lambda _n: 0.0)  # never stuck: the floor alone decides
    monkeypatch.setattr(point_mod, "is_collapsed", lambda *a: False)  # nor collapsed, which would hide a floor
    opts = TrainOptions(epochs=1, limit=300, test_limit=100, max_restarts=1, progress=False, message="scalar")
    res = sweep_mod.sweep("mnist", ["task-aware", "tasknet", "task-agnostic"], [2, 3], [0.01], tmp_path,
                          cut="stage1", opts=opts, home=mnist_home, log=lambda *_: None)
    by = {(m["scheme"], m["z"]): m for m in res}
    assert set(by) == {(s, z) for s in ("task-aware", "tasknet", "task-agnostic") for z in (2, 3)}
    for key, floor in ((("task-aware", 3), 0.60), (("tasknet", 3), 0.30)):
        reasons = by[key]["restart_reasons"]
        assert len(reasons) == 2 and all(f"below a smaller Z's {floor:.4f}" in r for r in reasons), (key, reasons)
    for key in (("task-aware", 2), ("tasknet", 2), ("task-agnostic", 2), ("task-agnostic", 3)):
        assert by[key]["restarts"] == 0, (key, by[key]["restart_reasons"])
