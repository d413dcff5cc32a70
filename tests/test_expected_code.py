"""One categorical byte trained on its expected loss over the 256 codes, and fixed training views (augment)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasknet_edge.codec.codec import Codec
from tasknet_edge.codec.schemes import (
    expected_code_objective,
    get_scheme,
    pairwise_recon,
    pairwise_task_loss,
    recon_loss_sum,
    task_loss,
    trains_on_expected_code,
)
from tasknet_edge.data.splits import ArraySplit
from tasknet_edge.errors import UserError
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.points import point_config, train_options


@pytest.mark.parametrize("task,labels,t", [("classification", False, 4.0), ("classification", True, 4.0),
                                           ("regression", False, 1.0), ("regression", True, 1.0)])
def test_pairwise_losses_equal_the_batch_losses_of_each_pair(task, labels, t):
    g = torch.Generator().manual_seed(0)
    y, y_codes = torch.randn(5, 4, generator=g) * 3, torch.randn(7, 4, generator=g) * 3
    lab = (torch.randint(0, 4, (5,), generator=g) if task == "classification" else torch.randn(5, 4, generator=g)) \
        if labels else None
    pair = pairwise_task_loss(task, y, y_codes, lab, t)
    assert pair.shape == (5, 7)
    for n in range(5):
        for c in range(7):
            one = task_loss(task, y[n:n + 1], y_codes[c:c + 1], lab[n:n + 1] if labels else None, t)
            assert float(pair[n, c]) == pytest.approx(float(one), rel=1e-4, abs=1e-4)
    x, xc = torch.rand(3, 1, 4, 4, generator=g), torch.rand(6, 1, 4, 4, generator=g)
    rec = pairwise_recon(x, xc)
    assert float(rec[2, 5]) == pytest.approx(float(recon_loss_sum(x[2:3], xc[5:6])), rel=1e-5)


def test_the_encoder_gets_the_exact_gradient_of_the_expected_loss_and_the_decoder_the_sent_code():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(4, 6, generator=g, requires_grad=True)
    code_loss = torch.rand(6, generator=g, requires_grad=True)  # what the decoder controls, per code
    losses = code_loss[None].expand(4, 6) + torch.rand(4, 6, generator=g)
    probs = torch.softmax(logits, -1)
    sent = logits.argmax(1)
    expected_code_objective(losses, probs, sent).backward()
    p, lv = probs.detach(), losses.detach()
    analytic = p * (lv - (p * lv).sum(1, keepdim=True)) / 4  # d/dlogits of the mean expected loss
    assert torch.allclose(logits.grad, analytic, atol=1e-6)
    sent_counts = torch.bincount(sent, minlength=6).float() / 4
    assert torch.allclose(code_loss.grad, sent_counts)  # only the codes sent, as often as they are sent


def test_only_one_task_trained_categorical_byte_trains_on_expected_code():
    tn, ag, e2e = get_scheme("tasknet"), get_scheme("task-agnostic"), get_scheme("end-to-end")
    assert trains_on_expected_code(tn, 1, "categorical") and trains_on_expected_code(get_scheme("task-aware"), 1,
                                                                                     "categorical")
    assert not trains_on_expected_code(tn, 2, "categorical") and not trains_on_expected_code(tn, 1, "scalar")
    assert not trains_on_expected_code(ag, 1, "categorical") and not trains_on_expected_code(e2e, 1, "categorical")
    opts = train_options("mnist")
    assert point_config("mnist", "tasknet", 1, 0.01, None, opts)["code_training"] == "expected"
    assert "code_training" not in point_config("mnist", "tasknet", 2, 0.01, None, opts)  # as before
    assert "code_training" not in point_config("mnist", "tasknet", 1, 0.01, None, TrainOptions(message="scalar"))


def test_the_gain_is_stored_with_the_codec_and_does_not_change_what_is_sent():
    c = Codec((1, 8, 8), 1, channels=(8,), hidden=16, message="categorical", softmax_gain=True).eval()
    assert c.config["softmax_gain"] is True
    again = Codec.from_config(c.config)
    again.load_state_dict(c.state_dict())
    x = torch.rand(5, 1, 8, 8)
    with torch.no_grad():
        before = c(x)[1]
        c.log_gain.fill_(3.0)
        assert torch.equal(c(x)[1], before)  # argmax codes: the gain only shapes the training softmax
    assert "softmax_gain" not in Codec((1, 8, 8), 1, channels=(8,), message="categorical").config
    with pytest.raises(ValueError, match="categorical"):
        Codec((1, 8, 8), 2, channels=(8,), softmax_gain=True)


@pytest.mark.slow
def test_one_byte_trained_on_the_expected_code_carries_the_digit(mnist_home, tmp_path):
    """The path end to end on a slice, seeded: two epochs of 6,000 digits in batches of 64 already carry the
    class in one byte well above chance (measured 0.44 on the shipped net, 188 steps; batches of 32 gave 0.66 in
    twice the steps; straight-through on such a slice stays near chance), and the gain and the code-training
    kind are stored with the codec."""
    from tasknet_edge.store.artifacts import load_checkpoint
    from tasknet_edge.train.context import build_context
    from tasknet_edge.train.point import train_point

    opts = TrainOptions(epochs=2, limit=6000, batch_size=64, lr=1e-2, max_restarts=0, progress=False, warmup_steps=0,
                        temperature=4.0)
    ctx = build_context("mnist", opts=TrainOptions(limit=6000, test_limit=1000), home=mnist_home,
                        log=lambda *_: None)
    m = train_point(ctx, "tasknet", 1, 0.01, tmp_path / "z1", opts, log=lambda *_: None)
    assert m["message"] == "categorical"
    assert m["test_accuracy"] > 0.25, m["test_accuracy"]  # chance is 0.1
    ckpt = load_checkpoint(tmp_path / "z1" / "codec.pt", "codec")
    assert ckpt["codec_config"]["softmax_gain"] is True
    assert float(ckpt["codec"]["log_gain"]) > 0.1  # the training softmax grew surer


def test_flipped_views_and_their_refusals():
    x = np.arange(2 * 3 * 2 * 3, dtype=np.float32).reshape(2, 3, 2, 3)
    s = ArraySplit(x, np.array([4, 7])).augmented("flips")
    assert s.x.shape == (8, 3, 2, 3) and s.y.tolist() == [4, 7] * 4
    assert np.array_equal(s.x[2], x[0][..., ::-1]) and np.array_equal(s.x[5], x[1][..., ::-1, :])
    assert np.array_equal(s.x[7], x[1][..., ::-1, ::-1])
    plain = ArraySplit(x, np.array([4, 7]))
    assert plain.augmented("none") is plain
    with pytest.raises(UserError, match="needs images"):
        ArraySplit(np.zeros((3, 5), np.float32), np.zeros(3)).augmented("flips")
    with pytest.raises(UserError, match="unknown augment"):
        TrainOptions(augment="rot").validate()
    terrain = train_options("terrain")
    assert terrain.augment == "flips"
    assert point_config("terrain", "task-aware", 128, 0.0, "5c", terrain)["augment"] == "flips"
    assert point_config("mnist", "tasknet", 3, 0.01, None, train_options("mnist"))["augment"] == "none"


def test_augmented_training_views_get_their_own_cache(mnist_home):
    """A slice with its flipped views has as many rows as a 4x larger slice without: the cache key must
    still tell them apart (flips of digits are not digits)."""
    from tasknet_edge.train.context import build_context

    quiet = {"home": mnist_home, "log": lambda *_: None}
    flipped = build_context("mnist", opts=TrainOptions(limit=500, augment="flips", progress=False), **quiet)
    plain = build_context("mnist", opts=TrainOptions(limit=2000, progress=False), **quiet)
    assert len(flipped.inputs["train"]) == len(plain.inputs["train"]) == 2000
    assert np.array_equal(np.asarray(flipped.inputs["train"][500]), np.asarray(plain.inputs["train"][0])[..., ::-1])
    assert not np.array_equal(np.asarray(flipped.targets["train"][500:]), np.asarray(plain.targets["train"][500:]))
