"""The one training loop: shuffled mini-batches, a step that returns a loss, an optimiser and a per-step
schedule, a callback after each epoch.  Pre-training a task network and training a codec (Algorithm 1)
differ only in their step and their epoch callback, so both run this loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from tasknet_edge.errors import UserError


class NonFiniteLoss(UserError):
    """The loss became NaN or infinite: the run has diverged (its weights are garbage from here on)."""


def run_epochs(step: Callable[[torch.Tensor, int], torch.Tensor], *, n: int, batch_size: int, epochs: int,
               opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LRScheduler, gen: torch.Generator,
               start_epoch: int = 0, begin_epoch: Callable[[int], None] | None = None,
               end_epoch: Callable[[int, float], bool] | None = None, desc: str = "epoch",
               progress: bool = True) -> int:
    """Train ``epochs - start_epoch`` epochs; return the number of the last epoch run.

    ``step(idx, global_step)`` gets the indices of one batch (a fresh permutation from ``gen`` each epoch)
    and returns its loss; the loop does backward, the optimiser and scheduler steps.  ``end_epoch(epoch,
    mean_loss)`` returns True to stop early (a stuck run).  The order of random draws is part of the
    contract: the same seed gives the same weights.
    """
    from tqdm import tqdm

    from tasknet_edge.train.progress import bars_shown

    steps_per_epoch = (n + batch_size - 1) // batch_size
    epoch = start_epoch
    for epoch in range(start_epoch, epochs):
        if begin_epoch is not None:
            begin_epoch(epoch)
        perm = torch.randperm(n, generator=gen)
        bar = tqdm(range(0, n, batch_size), desc=f"{desc} {epoch + 1}/{epochs}", leave=False,
                   disable=not bars_shown(progress), unit="batch")
        total = 0.0
        for i in bar:
            idx = perm[i : i + batch_size]
            if len(idx) == 1 and i:  # a batch of one breaks batch norm in training; its sample is in the next epoch's
                continue
            loss = step(idx, epoch * steps_per_epoch + i // batch_size)
            value = float(loss.detach())
            if not math.isfinite(value):  # checked before the step: one NaN update spoils every weight
                raise NonFiniteLoss(f"the loss became {value} at epoch {epoch + 1}, batch {i // batch_size + 1} "
                                    f"(the run diverged; a lower learning rate or other data may help)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += value * len(idx)
            bar.set_postfix(loss=f"{value:.4f}")
        if end_epoch is not None and end_epoch(epoch, total / n):
            return epoch + 1
    return epoch + 1 if epochs > start_epoch else start_epoch
