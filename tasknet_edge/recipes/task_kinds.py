"""What a task's results are read by: its metric columns and the quantity its plots show.

A recipe's ``task`` is "classification" or "regression"; every point's metrics name their
``task_metric``.  Tables, CSV files and plots take their metric columns from here, so a regression has
no "accuracy" column and a planner's table shows planning success, not a loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

TASKS = ("classification", "regression")


@dataclass(frozen=True)
class Metric:
    """Columns ``(key, heading)`` a table shows for this metric, and the plotted one: ``plot_key`` as
    ``plot_label``, in percent of failures (``1 - value``) when ``as_error`` else as it is."""

    columns: tuple[tuple[str, str], ...]
    plot_key: str
    plot_label: str
    as_error: bool


METRICS: dict[str, Metric] = {
    "accuracy": Metric((("test_accuracy", "accuracy"),), "test_accuracy", "test error (%)", True),
    "task_loss": Metric((), "task_loss", "test task loss", False),
    # a planner: success rate (feasible, collision-free paths) per test split, cost relative to the expert
    "planning_success": Metric((("success_seen", "success seen"), ("success_unseen", "success unseen"),
                                ("success_ood", "success ood"), ("cost_ratio_unseen", "cost/expert")),
                               "success_unseen", "planning failures, unseen test (%)", True),
}


def check_task(task: str, where: str = "recipe") -> str:
    from tasknet_edge.errors import UserError

    if task not in TASKS:
        raise UserError(f"{where}: task {task!r} is not known; valid: {', '.join(TASKS)}")
    return task


def metric_of(results: list[dict[str, Any]]) -> Metric:
    """The metric a set of results is read by: the one its points name (a point with an accuracy and no
    name: a classifier's, recorded before points named it)."""
    names = [r.get("task_metric") for r in results if r.get("task_metric") in METRICS]
    if names:
        return METRICS[names[0]]
    if any(r.get("test_accuracy") is not None for r in results):
        return METRICS["accuracy"]
    return METRICS["task_loss"]


def metric_columns(results: list[dict[str, Any]]) -> list[tuple[str, str]]:
    return list(metric_of(results).columns)
