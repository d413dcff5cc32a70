"""A training budget that fits the data: optimizer steps per point, with the epochs derived from the size
of the training split, so a few thousand images get a budget of the order MNIST's defaults give (5 epochs
of 422 batches: 2,110 steps) instead of the same number of passes (3 epochs of a 2,700-image split are 66
steps, which left every point at chance).  ``--epochs`` or ``--steps`` override it."""

from __future__ import annotations

import math

MAX_STEPS = 10_000_000
# A recipe file's defaults under its [train] table: a budget in steps (replaced by epochs given there), MNIST's
# task loss (T = 4, no reconstruction-only warm-up); against overfitting a split of a few thousand images,
# its flipped views (augment auto) and early stopping on the validation split.  1,200 steps, not MNIST's
# 2,100, so the first hour's sequence fits 10 minutes on 2 cores with the wider image codec
# (recipes.user.USER_IMAGE_CODEC).  Measured: docs/figures/first_hour.json and early_stopping.json.
USER_TRAIN_DEFAULTS = {"steps": 1200, "temperature": 4.0, "warmup_steps": 0, "augment": "auto", "patience": 8}


LR_RAMP = 0.15  # share of a budget over which the one-cycle learning rate rises to its peak


def recon_warmup(warmup_steps: int, budget_steps: int) -> int:
    """The reconstruction-only warm-up of a budget: ``warmup_steps``, never more than a quarter of it."""
    return min(warmup_steps, budget_steps // 4)


def slow_start(warmup_steps: int, budget_steps: int) -> int:
    """Steps of a budget before its task training runs at speed: the reconstruction-only warm-up or the
    learning rate's ramp, whichever is longer (a codec trained from scratch is at chance until then)."""
    return max(recon_warmup(warmup_steps, budget_steps), math.ceil(LR_RAMP * budget_steps))


def batches_per_epoch(n: int, batch_size: int) -> int:
    return max(1, math.ceil(n / batch_size))


def epochs_for_steps(steps: int, n: int, batch_size: int) -> int:
    """The epochs of an ``n``-sample split that give at least ``steps`` optimizer steps (at least 1)."""
    return max(1, math.ceil(steps / batches_per_epoch(n, batch_size)))


def user_train_defaults(train: dict) -> dict:
    """A recipe file's [train] table over :data:`USER_TRAIN_DEFAULTS`; epochs given there replace the steps."""
    base = dict(USER_TRAIN_DEFAULTS)
    if "epochs" in train:
        base.pop("steps")
    return {**base, **train}


def rise_fraction(rise_steps: int | None, total_steps: int) -> float:
    """The one-cycle schedule's ``pct_start``: LR_RAMP of the steps, or ``rise_steps`` of them (at most 90%)."""
    return LR_RAMP if rise_steps is None else min(rise_steps / max(total_steps, 1), 0.9)
