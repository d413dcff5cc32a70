"""The schemes' losses on hand-computed values: Eq. 1's terms, lambda's rules, the expected-code objective,
and which points train on the expected code or refine a one-byte codec."""

from __future__ import annotations

import math

import pytest
import torch

from tasknet_edge.codec.schemes import (
    SCHEMES,
    effective_lam,
    expected_code_objective,
    get_scheme,
    objective,
    pairwise_recon,
    pairwise_task_loss,
    recon_loss_sum,
    refines_one_byte,
    task_loss,
    trains_on_expected_code,
)
from tasknet_edge.errors import UserError


def test_the_schemes_and_their_flags():
    flags = {n: (s.uses_task, s.trains_task, s.variational, s.fixed_lam, s.trains_codec) for n, s in SCHEMES.items()}
    assert flags == {"tasknet": (True, False, False, None, True), "task-aware": (True, False, False, 0.0, True),
                     "task-agnostic": (False, False, True, None, True), "end-to-end": (True, True, False, None, True),
                     "uncompressed": (False, False, False, None, False)}
    with pytest.raises(UserError, match="unknown scheme 'tasknt'; valid: end-to-end, task-agnostic, task-aware, "
                                        "tasknet, uncompressed"):
        get_scheme("tasknt")


def test_lambda_rules():
    assert effective_lam(get_scheme("tasknet"), 0.01) == 0.01
    assert effective_lam(get_scheme("task-aware"), 0.5) == 0.0  # the scheme defines lambda
    assert effective_lam(get_scheme("task-agnostic"), 0.0) == 0.0 and effective_lam(get_scheme("end-to-end"), 0.0) == 0.0
    with pytest.raises(UserError, match="needs lambda > 0"):
        effective_lam(get_scheme("tasknet"), 0.0)
    for scheme in ("tasknet", "task-aware"):
        with pytest.raises(UserError, match="lambda must be >= 0, got -0.1"):
            effective_lam(get_scheme(scheme), -0.1)


def test_task_losses_on_hand_computed_values():
    y, y_hat = torch.tensor([[0.0, math.log(3.0)]]), torch.tensor([[0.0, 0.0]])
    # KL(p || q) with p = (1/4, 3/4), q = (1/2, 1/2)
    kl = 0.25 * math.log(0.5) + 0.75 * math.log(1.5)
    assert float(task_loss("classification", y, y_hat)) == pytest.approx(kl, rel=1e-6)
    # at T = 2: p = softmax(y / 2) = (1/(1+sqrt 3), sqrt 3/(1+sqrt 3)), times T^2
    p1 = 1 / (1 + math.sqrt(3))
    soft = p1 * math.log(2 * p1) + (1 - p1) * math.log(2 * (1 - p1))
    assert float(task_loss("classification", y, y_hat, temperature=2.0)) == pytest.approx(4 * soft, rel=1e-5)
    labels = torch.tensor([1])
    assert float(task_loss("classification", y, y_hat, labels, temperature=2.0)) == pytest.approx(math.log(2))
    two = torch.tensor([[1.0, 2.0], [3.0, 5.0]])
    assert float(task_loss("regression", two, torch.zeros(2, 2))) == pytest.approx((1 + 4 + 9 + 25) / 4)
    assert float(task_loss("regression", two, torch.zeros(2, 2), torch.ones(2, 2))) == pytest.approx(1.0)
    batch = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]])
    assert float(task_loss("classification", batch, torch.zeros(2, 2))) == pytest.approx(kl / 2, rel=1e-6)
    with pytest.raises(UserError, match="unknown task type 'ranking'"):
        task_loss("ranking", y, y_hat)


def test_reconstruction_sums_over_an_input_and_averages_over_the_batch():
    x = torch.zeros(2, 1, 2, 2)
    x_hat = torch.tensor([[[[1.0, 1.0], [1.0, 1.0]]], [[[2.0, 0.0], [0.0, 0.0]]]])
    assert float(recon_loss_sum(x, x_hat)) == pytest.approx((4 + 4) / 2)
    codes = torch.stack([x_hat[0], x_hat[1], torch.zeros(1, 2, 2)])
    assert pairwise_recon(x[:1], codes).tolist() == [[4.0, 4.0, 0.0]]


def test_objective_of_each_scheme():
    x, x_hat = torch.zeros(2, 1, 1, 2), torch.ones(2, 1, 1, 2)  # recon 2
    y, y_hat = torch.tensor([[0.0, math.log(3.0)]] * 2), torch.zeros(2, 2)
    kl_task = 0.25 * math.log(0.5) + 0.75 * math.log(1.5)
    kw = dict(x=x, x_hat=x_hat, y=y, y_hat=y_hat, kl=torch.tensor(0.5))
    assert float(objective(get_scheme("tasknet"), "classification", 0.1, **kw)) == pytest.approx(kl_task + 0.2)
    assert float(objective(get_scheme("task-aware"), "classification", 0.0, **kw)) == pytest.approx(kl_task)
    assert float(objective(get_scheme("task-agnostic"), "classification", 0.1, **kw)) == pytest.approx(2.5)
    assert float(objective(get_scheme("tasknet"), "classification", 0.1, **{**kw, "y_hat": None})) == pytest.approx(2.0)
    rate = torch.tensor([8.0, 16.0])
    assert float(objective(get_scheme("tasknet"), "classification", 0.1, rate=rate, rate_weight=0.5, **kw)) \
        == pytest.approx(kl_task + 0.2 + 6.0)
    assert float(objective(get_scheme("task-agnostic"), "classification", 0.1, rate=rate, rate_weight=0.5, **kw)) \
        == pytest.approx(2.5 + 6.0)
    assert float(objective(get_scheme("tasknet"), "classification", 0.1, rate=rate, rate_weight=0.0, **kw)) \
        == pytest.approx(kl_task + 0.2)


def test_pairwise_task_loss_on_hand_computed_values():
    y = torch.tensor([[0.0, math.log(3.0)]])
    codes = torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]])
    kl = 0.25 * math.log(0.5) + 0.75 * math.log(1.5)
    assert pairwise_task_loss("classification", y, codes).flatten().tolist() == pytest.approx([kl, 0.0], abs=1e-6)
    assert pairwise_task_loss("classification", y, codes, torch.tensor([1])).flatten().tolist() == \
        pytest.approx([math.log(2), -math.log(0.75)], rel=1e-6)
    reg = pairwise_task_loss("regression", torch.tensor([[1.0, 3.0]]), torch.tensor([[0.0, 0.0], [1.0, 1.0]]))
    assert reg.flatten().tolist() == pytest.approx([5.0, 2.0])
    with pytest.raises(UserError, match="unknown task type"):
        pairwise_task_loss("ranking", y, codes)


def test_expected_code_objective_on_hand_computed_values():
    losses = torch.tensor([[1.0, 3.0], [2.0, 6.0]])
    probs = torch.tensor([[0.5, 0.5], [0.25, 0.75]], requires_grad=True)
    sent = torch.tensor([1, 0])
    got = expected_code_objective(losses, probs, sent)
    # the sent codes' losses (3, 2) averaged, plus the expected losses (2, 5) averaged
    assert float(got.detach()) == pytest.approx(2.5 + 3.5)
    got.backward()
    assert probs.grad.tolist() == [[0.5, 1.5], [1.0, 3.0]]  # each input's losses over the batch size


def test_which_points_train_on_the_expected_code_or_refine():
    tn, e2e, agn = get_scheme("tasknet"), get_scheme("end-to-end"), get_scheme("task-agnostic")
    assert trains_on_expected_code(tn, 1, "categorical") and trains_on_expected_code(get_scheme("task-aware"), 1,
                                                                                     "categorical")
    assert not trains_on_expected_code(tn, 2, "categorical") and not trains_on_expected_code(tn, 1, "scalar")
    assert not trains_on_expected_code(e2e, 1, "categorical") and not trains_on_expected_code(agn, 1, "categorical")
    assert refines_one_byte(tn, 2, "auto") and refines_one_byte(tn, 3, "auto") and refines_one_byte(tn, 8, "categorical")
    assert not refines_one_byte(tn, 4, "auto")  # scalar bytes above AUTO_CATEGORICAL_MAX_Z
    assert not refines_one_byte(tn, 1, "auto") and not refines_one_byte(tn, None, "auto")
    assert not refines_one_byte(tn, 3, "scalar") and not refines_one_byte(e2e, 3, "auto")
    assert not refines_one_byte(agn, 3, "categorical")  # the VAE sends scalars whatever is asked
