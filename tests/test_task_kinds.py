"""Which metric columns a set of results is read by (tables, CSV, plots)."""

from __future__ import annotations

import pytest

from tasknet_edge.bench.report import table
from tasknet_edge.errors import UserError
from tasknet_edge.recipes.task_kinds import check_task, metric_columns


def test_metric_columns_follow_the_task():
    cls = [{"scheme": "tasknet", "z": 1, "test_accuracy": 0.9, "task_loss": 0.1, "recon_loss": 1.0}]
    reg = [{"scheme": "tasknet", "z": 1, "test_accuracy": None, "task_metric": "task_loss", "task_loss": 0.1,
            "recon_loss": 1.0}]
    plan = [{**reg[0], "task_metric": "planning_success", "success_seen": 0.9, "success_unseen": 0.8,
             "success_ood": 0.7, "cost_ratio_unseen": 1.05}]
    assert metric_columns(cls) == [("test_accuracy", "accuracy")]  # recorded before points named their metric
    assert metric_columns(reg) == []
    assert [k for k, _ in metric_columns(plan)][:3] == ["success_seen", "success_unseen", "success_ood"]
    assert "accuracy" in table(cls).splitlines()[0]
    assert "accuracy" not in table(reg).splitlines()[0] and "task loss" in table(reg).splitlines()[0]
    head = table(plan).splitlines()[0]
    assert "success unseen" in head and "accuracy" not in head


def test_unknown_task_is_one_clear_error():
    with pytest.raises(UserError, match="valid: classification, regression"):
        check_task("ranking")
