"""The loss of one optimizer step of Algorithm 1, for one batch of training indices: the codec's message
straight-through (any Z), or, for one categorical byte, every one of its 256 codes decoded and scored
(the expected code, exact)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from tasknet_edge.codec.codec import Codec, MessagePrior
from tasknet_edge.codec.message import CATEGORICAL, CODES
from tasknet_edge.codec.schemes import (
    Scheme,
    expected_code_objective,
    objective,
    pairwise_recon,
    pairwise_task_loss,
    trains_on_expected_code,
)

from .context import TrainingContext
from .hardware import channels_last, use_bf16
from .options import TrainOptions
from .points import KL_WARMUP_EPOCHS


def codec_step(ctx: TrainingContext, scheme: Scheme, z: int, lam: float, opts: TrainOptions, codec: Codec,
               task_net: nn.Module, prior: MessagePrior | None, *, warmup: int,
               steps_per_epoch: int) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """``step(idx, global_step)``: the objective of the training samples ``idx`` (what run_epochs calls)."""
    x_all, y_all = ctx.inputs["train"], ctx.targets["train"]
    labels_all = torch.as_tensor(ctx.data.train.y)
    bf16 = use_bf16(opts.precision)
    expected = trains_on_expected_code(scheme, z, codec.message)  # one categorical byte: all 256 codes scored
    code_book = torch.eye(CODES)

    def expected_step(x: torch.Tensor, idx: torch.Tensor, warm: bool) -> torch.Tensor:
        """Every code decoded and read by f once per batch; each input's loss against each code."""
        logits = codec.encoder.forward_stats(x)[0].float().view(len(x), CODES)
        probs, sent = codec.code_probs(logits), logits.argmax(1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            x_codes = codec.decoder(code_book)
            y_codes = None if warm else task_net(x_codes)
        losses = pairwise_recon(x, x_codes.float())
        if not warm:
            labels = labels_all[idx] if opts.targets == "labels" else None
            losses = pairwise_task_loss(ctx.recipe.task, y_all[idx], y_codes.float(), labels, opts.temperature) \
                + lam * losses
        loss = expected_code_objective(losses, probs, sent)
        if prior is not None:  # a rate term
            hard = nn.functional.one_hot(sent, CODES).to(probs.dtype)
            loss = loss + opts.rate_weight * prior.bits(hard + probs - probs.detach(), CATEGORICAL.name).mean()
        return loss

    def step(idx: torch.Tensor, global_step: int) -> torch.Tensor:
        bidx = idx.numpy()
        if isinstance(x_all, np.memmap):  # sorted reads are sequential on disk
            bidx = np.sort(bidx)
        x, idx = channels_last(torch.as_tensor(np.asarray(x_all[bidx]))), torch.as_tensor(bidx)
        # A schedule against the collapse of small bottlenecks: the first steps fit reconstruction only
        # (cheap: f is not run), so the task loss starts from images f can read.
        warm = scheme.uses_task and not scheme.trains_task and global_step < warmup
        if expected:
            return expected_step(x, idx, warm)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            x_hat, z_sent, kl = codec(x)
            y_hat = task_net(x_hat) if scheme.uses_task and not warm else None
        x_hat, y_hat = x_hat.float(), (y_hat.float() if y_hat is not None else None)
        rate = prior.bits(z_sent, codec.message) if prior is not None else None
        return objective(scheme, ctx.recipe.task, lam, x=x, x_hat=x_hat, y=y_all[idx], y_hat=y_hat,
                         rate=rate, rate_weight=opts.rate_weight,
                         kl=kl * min(1.0, (global_step + 1) / (KL_WARMUP_EPOCHS * steps_per_epoch)),
                         labels=labels_all[idx] if opts.targets == "labels" else None,
                         temperature=opts.temperature)

    return step
