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
    """TASKNET_HOME with an MNIST task net pre-trained on a 3,000-image slice (seconds, not minutes)."""
    home = tmp_path_factory.mktemp("tasknet_home")
    old = os.environ.get("TASKNET_HOME")
    os.environ["TASKNET_HOME"] = str(home)
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.task_models import pretrain

    # 3 epochs: from the seeded initial weights, 1 epoch on this slice stays at chance (11%); 3 reach 78%
    pretrain(get_recipe("mnist"), home=home, epochs=3, limit=3000, progress=False, log=lambda *_: None)
    yield home
    if old is None:
        os.environ.pop("TASKNET_HOME", None)
    else:
        os.environ["TASKNET_HOME"] = old
