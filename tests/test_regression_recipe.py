"""A regression TOML recipe (task = "regression") end to end: npz float targets, MSE pre-training, a
codec sweep whose table and CSV carry the task loss and no accuracy column (seconds)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner
from tasknet_edge.cli.main import main

NET = """
from torch import nn


def mlp(inputs: int, outputs: int):
    return nn.Sequential(nn.Flatten(), nn.Linear(inputs, 32), nn.ReLU(), nn.Linear(32, 16), nn.ReLU(), nn.Linear(16, outputs))
"""

TOML = """
[recipe]
name = "projectile"
task = "regression"
summary = "range and peak height of a projectile from speed, angle and launch height"

[model]
build = "net.py:mlp"
args = { inputs = 6, outputs = 2 }
cuts = []

[data]
format = "npz"
path = "throws.npz"
input_shape = [6, 1, 1]  # the codec reads (C, H, W): six channels of one value
normalize = "standardize"

[pretrain]
epochs = 3
lr = 0.01
batch_size = 64

[train]
epochs = 1

[sweep]
z = [2]
lam = 0.01
"""


def _throws(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ballistics without drag: range and peak height of a throw (speed, angle, height and 3 distractors)."""
    rng = np.random.default_rng(seed)
    v, ang, h = rng.uniform(5, 20, n), rng.uniform(0.2, 1.3, n), rng.uniform(0, 3, n)
    vy, vx, g = v * np.sin(ang), v * np.cos(ang), 9.81
    t = (vy + np.sqrt(vy**2 + 2 * g * h)) / g
    x = np.stack([v, ang, h, *rng.normal(size=(3, n))], 1)
    return x.astype(np.float32), np.stack([vx * t, h + vy**2 / (2 * g)], 1).astype(np.float32)


@pytest.fixture()
def recipe_dir(tmp_path, monkeypatch):
    (tmp_path / "net.py").write_text(NET)
    (tmp_path / "r.toml").write_text(TOML)
    x, y = _throws(600)
    np.savez(tmp_path / "throws.npz", x=x[:, :, None, None], y=y)
    monkeypatch.setenv("TASKNET_HOME", str(tmp_path / "home"))
    return tmp_path


def test_regression_toml_runs_end_to_end(recipe_dir):
    run = lambda *a: CliRunner().invoke(main, list(a), catch_exceptions=False)  # noqa: E731
    r = run("pretrain", str(recipe_dir / "r.toml"))
    assert r.exit_code == 0, r.output
    assert "valid MSE" in r.output and "accuracy" not in r.output
    rec = json.loads(next((recipe_dir / "home" / "models" / "projectile").glob("*/task_model.json")).read_text())
    assert rec["test_accuracy"] is None and rec["task"] == "regression" and rec["test_task_loss"] > 0
    out = recipe_dir / "runs"
    r = run("train", str(recipe_dir / "r.toml"), "--scheme", "tasknet,task-agnostic", "--jobs", "1", "--out", str(out))
    # one epoch on 480 throws: the reconstruction-only baseline may still send nothing (STUCK, exit 3); the
    # table and the files are written either way, and tasknet is never the stuck one
    assert r.exit_code in (0, 3), r.output
    assert r.exit_code == 0 or "task-agnostic" in r.output.splitlines()[-1] and "tasknet_z" not in r.output.splitlines()[-1]
    table = r.output.split("results:")[0]
    assert "task loss" in table and "accuracy" not in table
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {row["scheme"] for row in rows} == {"tasknet", "task-agnostic"}
    assert all(float(row["task_loss"]) >= 0 for row in rows)
    m = json.loads((out / "tasknet_z2_lam0.01" / "metrics.json").read_text())
    assert m["task_metric"] == "task_loss" and m["test_accuracy"] is None


def test_regression_toml_refuses_class_data_formats(tmp_path):
    (tmp_path / "net.py").write_text(NET)
    (tmp_path / "r.toml").write_text(TOML.replace('format = "npz"', 'format = "idx"'))
    r = CliRunner().invoke(main, ["recipes", "show", str(tmp_path / "r.toml")])
    assert r.exit_code == 2 and "npz" in r.output and "Traceback" not in r.output
