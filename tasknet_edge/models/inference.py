"""A task network's outputs on a whole split, in batches (classifiers' logits, regressors' values)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


@torch.no_grad()
def predict_logits(model: nn.Module, x: np.ndarray | torch.Tensor, batch_size: int = 512) -> torch.Tensor:
    model.eval()
    xs = torch.as_tensor(x)
    return torch.cat([model(xs[i : i + batch_size]) for i in range(0, len(xs), batch_size)]) if len(xs) else \
        torch.empty(0)
