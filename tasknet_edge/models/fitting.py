"""The loop every task network pre-trains with, whatever its task: AdamW over the training split with a
one-cycle schedule, the validation metric after each epoch.  Classifiers and regressors differ only in a
batch's loss and in that metric."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from tasknet_edge.train.loop import run_epochs


def fit(model: nn.Module, n: int, batch_loss: Callable[[torch.Tensor, torch.Generator], torch.Tensor],
        validate: Callable[[float], tuple[dict[str, float], str]], *, epochs: int, lr: float, batch_size: int,
        weight_decay: float, seed: int, progress: bool, log: Callable[[str], None]) -> dict[str, Any]:
    """Train ``model`` on ``n`` training samples for ``epochs``; ``batch_loss(idx, gen)`` is the loss of the
    samples ``idx`` (``gen``: the seeded generator, for augmentation), ``validate(mean_train_loss)`` gives
    the epoch's history fields and its log words.  Returns ``{"history": [...]}``."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    # parameters a recipe froze for fine-tuning (requires_grad False) are left out of the optimiser
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=weight_decay)
    steps = epochs * ((n + batch_size - 1) // batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1), pct_start=0.2)
    history: list[dict[str, Any]] = []

    def end_epoch(epoch: int, mean_loss: float) -> bool:
        fields, words = validate(mean_loss)
        history.append({"epoch": epoch + 1, "train_loss": mean_loss, **fields})
        log(f"pretrain epoch {epoch + 1}/{epochs}: {words}")
        return False

    run_epochs(lambda idx, _step: batch_loss(idx, gen), n=n, batch_size=batch_size, epochs=epochs, opt=opt,
               sched=sched, gen=gen, begin_epoch=lambda _e: model.train(), end_epoch=end_epoch,
               desc="pretrain epoch", progress=progress)
    return {"history": history}
