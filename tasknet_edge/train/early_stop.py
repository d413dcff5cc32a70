"""Early stopping on the validation split: a point stops once its validation score has not improved for
``patience`` evaluations in a row, and the state of its best evaluation is what it keeps (not the last).

The score is what the codec is trained for: the validation accuracy, ties broken by the task loss (a
classifier), or the task loss alone (a regression); the reconstruction error for a reconstruction-only codec
(task-agnostic).  Only a strictly better score resets the count.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from torch import nn


def validation_score(val: dict[str, float]) -> tuple[float, ...]:
    """Higher is better: (accuracy, -task loss), or (0, -task loss) without an accuracy."""
    acc = val.get("accuracy")
    return (acc if acc is not None else 0.0, -val["task_loss"])


def reconstruction_score(val: dict[str, float]) -> tuple[float, ...]:
    """Higher is better: the negated reconstruction error (a codec trained to reconstruct only)."""
    return (-val["recon_loss"],)


class EarlyStopping:
    """The best validation score so far, the weights it was reached with, and whether to stop.

    ``patience`` None or 0: never stops and keeps no copy (the last state is the result)."""

    def __init__(self, patience: int | None, modules: dict[str, nn.Module],
                 score: Callable[[dict[str, float]], tuple[float, ...]] = validation_score):
        self.patience = patience or None
        self.modules = modules
        self.score = score
        self.best_score: tuple[float, ...] | None = None
        self.best_epoch = 0
        self.best_state: dict[str, dict[str, Any]] | None = None
        self.since_best = 0

    def update(self, epoch: int, val: dict[str, float]) -> bool:
        """Record the evaluation after ``epoch`` (1-based); True when the run should stop now."""
        if self.patience is None:
            return False
        score = self.score(val)
        if self.best_score is None or score > self.best_score:
            self.best_score, self.best_epoch, self.since_best = score, epoch, 0
            self.best_state = {k: copy.deepcopy(m.state_dict()) for k, m in self.modules.items()}
            return False
        self.since_best += 1
        return self.since_best >= self.patience

    def restore(self) -> None:
        """Load the best evaluation's state back into the modules (nothing without patience)."""
        if self.best_state is not None:
            for k, m in self.modules.items():
                m.load_state_dict(self.best_state[k])

    def state_dict(self) -> dict[str, Any]:
        return {"best_score": self.best_score, "best_epoch": self.best_epoch, "since_best": self.since_best,
                "best_state": self.best_state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        score = state.get("best_score")
        self.best_score = tuple(score) if score is not None else None
        self.best_epoch, self.since_best = int(state["best_epoch"]), int(state["since_best"])
        self.best_state = state["best_state"]

    def summary(self, epochs_run: int) -> dict[str, Any]:
        """What the metrics record: the patience, the best epoch, and whether the run stopped early."""
        return {"patience": self.patience, "best_epoch": self.best_epoch if self.patience is not None else None,
                "epochs_run": epochs_run}
