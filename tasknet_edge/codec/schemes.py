"""The training schemes of the paper, and the weighted loss they minimise (Eq. 1).

    L = L_task(f(x), f(x_hat)) + lambda * L_recon(x, x_hat)

``y = f(x)`` is the frozen task network's own output (Algorithm 1, line 5), so no labels are needed;
``--targets labels`` trains against the data's labels instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from tasknet_edge.errors import UserError, choices

from .message import kind, resolve_kind


@dataclass(frozen=True)
class Scheme:
    name: str
    summary: str
    uses_task: bool  # the task loss is part of the objective
    trains_task: bool  # f's parameters are updated too (end-to-end)
    variational: bool  # the codec is a VAE (reconstruction = MSE + KL)
    fixed_lam: float | None = None  # a scheme that defines lambda itself
    trains_codec: bool = True


SCHEMES: dict[str, Scheme] = {
    s.name: s
    for s in [
        Scheme("tasknet", "task-aware weighted: L_task + lambda * L_recon, lambda > 0, f frozen", True, False, False),
        Scheme("task-aware", "fully task-aware: lambda = 0, f frozen", True, False, False, fixed_lam=0.0),
        Scheme("task-agnostic", "a VAE trained on reconstruction alone (MSE + KL), then f on its output", False,
               False, True),
        Scheme("end-to-end", "same codec, f trainable (initialised from the pre-trained weights)", True, True, False),
        Scheme("uncompressed", "reference: f on the original input, nothing compressed", False, False, False,
               trains_codec=False),
    ]
}


def get_scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise choices("scheme", name, list(SCHEMES))
    return SCHEMES[name]


def effective_lam(scheme: Scheme, lam: float) -> float:
    if lam < 0:
        raise UserError(f"lambda must be >= 0, got {lam}")
    if scheme.fixed_lam is not None:
        return scheme.fixed_lam
    if scheme.name == "tasknet" and lam == 0:
        raise UserError("scheme 'tasknet' needs lambda > 0 (lambda = 0 is the 'task-aware' scheme)")
    return lam


def task_loss(task: str, y: torch.Tensor, y_hat: torch.Tensor, labels: torch.Tensor | None = None,
              temperature: float = 1.0) -> torch.Tensor:
    """Compare f(x) with f(x_hat): KL divergence between the classifier's output distributions (equal, up to
    a constant, to cross-entropy against f's soft predictions), or MSE for a regressor.  With ``labels``,
    cross-entropy against the data's labels.

    ``temperature`` T > 1 compares the distributions softened by T (knowledge distillation), times T^2 so
    gradients keep their scale: a confident f gives near one-hot targets at T = 1, while at T = 4 they also
    say which classes f finds close, a richer signal that trains a small bottleneck in fewer epochs."""
    if task == "classification":
        if labels is not None:
            return F.cross_entropy(y_hat, labels)
        t = float(temperature)
        return F.kl_div(F.log_softmax(y_hat / t, 1), F.log_softmax(y / t, 1), log_target=True,
                        reduction="batchmean") * (t * t)
    if task == "regression":
        return F.mse_loss(y_hat, labels if labels is not None else y)
    raise UserError(f"unknown task type {task!r}; valid: classification, regression")


def trains_on_expected_code(scheme: Scheme, z: int | None, message: str) -> bool:
    """Whether a point's one categorical byte trains on its expected loss over all 256 codes
    (:func:`expected_code_objective`) instead of straight-through: one byte, a task loss, f frozen."""
    return kind(message).learned_codes and z == 1 and scheme.uses_task and not scheme.trains_task


def refines_one_byte(scheme: Scheme, z: int | None, message: str) -> bool:
    """Whether a categorical point at Z >= 2 can start from its chain's one-byte point (:meth:`Codec.refine`):
    that point trains on the exact expected-code loss, so its byte is the better first byte (MNIST, 3 seeds:
    one such byte 98.61-98.78%, three straight-through bytes from scratch 98.14-98.33%).  ``message``: the
    ``--message`` choice (auto or a kind), resolved at Z and at Z = 1."""
    if z is None or z < 2 or not kind(resolve_kind(message, z, scheme.variational)).learned_codes:
        return False
    return trains_on_expected_code(scheme, 1, resolve_kind(message, 1, scheme.variational))


def pairwise_task_loss(task: str, y: torch.Tensor, y_codes: torch.Tensor, labels: torch.Tensor | None = None,
                       temperature: float = 1.0) -> torch.Tensor:
    """:func:`task_loss` of every (input, code) pair: [N, C] from f(x) ``y`` [N, K] and f's outputs on the
    decoded codes ``y_codes`` [C, K]; entry (n, c) equals ``task_loss`` of the batch of one (y[n], y_codes[c])."""
    if task == "classification":
        t = float(temperature)
        logq = F.log_softmax(y_codes / (1.0 if labels is not None else t), 1)  # [C, K]
        if labels is not None:
            return -logq.T[labels]  # cross-entropy against the labels
        logp = F.log_softmax(y / t, 1)
        return (t * t) * ((logp.exp() * logp).sum(1, keepdim=True) - logp.exp() @ logq.T)
    if task == "regression":
        ref = labels if labels is not None else y
        return (ref.pow(2).sum(1, keepdim=True) - 2 * ref @ y_codes.T + y_codes.pow(2).sum(1)[None]) / ref.shape[1]
    raise UserError(f"unknown task type {task!r}; valid: classification, regression")


def pairwise_recon(x: torch.Tensor, x_codes: torch.Tensor) -> torch.Tensor:
    """:func:`recon_loss_sum` of every (input, decoded code) pair: [N, C]."""
    xf, cf = x.flatten(1), x_codes.flatten(1)
    return xf.pow(2).sum(1, keepdim=True) - 2 * xf @ cf.T + cf.pow(2).sum(1)[None]


def expected_code_objective(losses: torch.Tensor, probs: torch.Tensor, sent: torch.Tensor) -> torch.Tensor:
    """The objective of one categorical byte from the loss of every (input, code) pair ``losses`` [N, 256]:
    the decoder (and its code book) learns from the code actually sent (``sent`` [N], the argmax), the
    encoder from the exact gradient of the expected loss under its softmax ``probs`` [N, 256] --
    probs_c (loss_c - expected loss): towards the codes f reads best, measured, not the straight-through
    guess.  With Z = 1 the 256 codes are one batch through the decoder and f, so the sum is exact."""
    return losses.gather(1, sent[:, None]).mean() + (probs * losses.detach()).sum(1).mean()


def recon_loss_sum(x: torch.Tensor, x_hat: torch.Tensor) -> torch.Tensor:
    """Squared error summed over an input's elements, averaged over the batch: the VAE convention, which
    keeps lambda meaningful whatever the input size."""
    return (x_hat - x).pow(2).flatten(1).sum(1).mean()


def objective(scheme: Scheme, task: str, lam: float, *, x, x_hat, y, y_hat, kl, labels=None,
              temperature: float = 1.0, rate: torch.Tensor | None = None, rate_weight: float = 0.0) -> torch.Tensor:
    """Eq. 1, plus ``rate_weight`` times the mean bits per message (``rate``, [N]) when that is > 0: the
    rate + task + lambda x reconstruction objective of entropy-coded payloads."""
    recon = recon_loss_sum(x, x_hat)
    if scheme.variational:
        recon = recon + kl
    extra = rate_weight * rate.mean() if rate is not None and rate_weight > 0 else 0.0
    if not scheme.uses_task or y_hat is None:  # task-agnostic, or a reconstruction warm-up step
        return recon + extra
    return task_loss(task, y, y_hat, labels, temperature) + lam * recon + extra
