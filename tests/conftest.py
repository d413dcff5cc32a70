"""Shared fixtures: a task-model home with a small MNIST task net, trained once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# Small test models gain nothing from two threads, and on a shared 2-core machine OpenMP spinning
# between threads makes them many times slower.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def mnist_home(tmp_path_factory) -> Path:
    """TASKNET_HOME with an MNIST task net pre-trained on a 10,000-image slice for 2 epochs (about 95% test
    accuracy: good enough for the paper's claim in test_claims, and one pre-training for the whole suite)."""
    home = tmp_path_factory.mktemp("tasknet_home")
    old = os.environ.get("TASKNET_HOME")
    os.environ["TASKNET_HOME"] = str(home)
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.task_models import pretrain

    pretrain(get_recipe("mnist"), home=home, epochs=2, limit=10000, progress=False, log=lambda *_: None)
    yield home
    if old is None:
        os.environ.pop("TASKNET_HOME", None)
    else:
        os.environ["TASKNET_HOME"] = old
