"""When a trained point is not accepted, and what the next attempt changes.

Small bottlenecks can get stuck near chance accuracy.  A point is retried with a new seed and half the
learning rate when (a) it is stuck: a classifier's validation accuracy near chance once the first
``STUCK_AFTER`` of its epochs are done, or (b) it breaks monotonicity: its validation accuracy falls more
than ``FLOOR_MARGIN`` below a smaller Z of the same scheme (the floor).  Every rule reads the validation
split; the metrics record each reason.
"""

from __future__ import annotations

import math

STUCK_AFTER = 0.3  # share of the epochs after which a near-chance point counts as stuck
# A reconstruction-only codec (task-agnostic) is judged on its own objective: it is collapsed when its
# reconstruction is no better than sending nothing (the data mean), the VAE's posterior collapse.  Its
# accuracy is not a sign of being stuck: a weak baseline at small Z is a result, not a failure.
COLLAPSE_RATIO = 0.97
FLOOR_MARGIN = 0.005  # accuracy a larger Z may lose against a smaller Z of its chain before a restart


def chance_threshold(num_classes: int) -> float:
    """Validation accuracy below which a classifier's codec counts as stuck: 3x chance, at most 0.5."""
    return min(0.5, 3.0 / max(num_classes, 2))


def judged_after(epochs: int) -> int:
    """The first epoch (1-based) at which a run may be declared stuck: earlier, a hard point (terrain cut
    2b, Z = 8: 17-24% after epoch 1 of 10, chance 12.5%) is still in its learning-rate warm-up."""
    return math.ceil(STUCK_AFTER * epochs)


def is_stuck(valid_accuracy: float | None, num_classes: int, epoch: int, epochs: int) -> bool:
    """Whether a classifier that reached ``valid_accuracy`` after ``epoch`` of ``epochs`` is stuck."""
    if valid_accuracy is None or epoch < judged_after(epochs):
        return False
    return valid_accuracy < chance_threshold(num_classes)


def is_collapsed(recon_loss: float, mean_mse: float, epoch: int, epochs: int) -> bool:
    """Whether a reconstruction-only codec sends nothing useful: its reconstruction error after ``epoch``
    is at least ``COLLAPSE_RATIO`` of predicting the mean."""
    return epoch >= judged_after(epochs) and mean_mse > 0 and recon_loss >= COLLAPSE_RATIO * mean_mse


def rules_for(uses_task: bool, classification: bool) -> list[str]:
    """The restart rules a point of this kind is judged by (recorded in its metrics)."""
    if not classification:
        return ["collapse"] if not uses_task else []
    return ["stuck-near-chance", "floor"] if uses_task else ["collapse"]


def restart_reason(valid_accuracy: float | None, *, stuck: bool, floor: float | None,
                   collapsed: bool = False) -> str | None:
    """Why a finished attempt is not accepted (None: it is)."""
    if collapsed:
        return "collapsed: its reconstruction is no better than the data mean (the message carries nothing)"
    if stuck:
        return f"stuck near chance (valid accuracy {valid_accuracy:.3f})"
    if floor is not None and valid_accuracy is not None and valid_accuracy < floor - FLOOR_MARGIN:
        return (f"valid accuracy {valid_accuracy:.4f} below a smaller Z's {floor:.4f} by more than "
                f"{100 * FLOOR_MARGIN:g} points")
    return None


def attempt_settings(seed: int, lr: float, attempt: int) -> tuple[int, float]:
    """(seed, learning rate) of attempt number ``attempt`` (0 = the first)."""
    return (seed + 1000 * attempt) % 2**32, lr / (2 ** attempt)  # stays a valid seed near the top of the range
