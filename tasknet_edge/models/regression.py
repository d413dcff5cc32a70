"""Pre-training a regression task network: what ``tasknet pretrain`` does when a recipe's task is
"regression" (a network that predicts values, not classes).  Its metric is the mean squared error
(per output value) on a split, recorded as ``valid_task_loss``/``test_task_loss``; there is no accuracy.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from tasknet_edge.models.inference import predict_logits


@torch.no_grad()
def mse(model: nn.Module, x: np.ndarray, y: np.ndarray, batch_size: int = 512) -> float:
    """Mean squared error per output value of ``model`` on (x, y)."""
    pred = predict_logits(model, x, batch_size)
    return float((pred - torch.as_tensor(y, dtype=pred.dtype).reshape(pred.shape)).pow(2).mean())


def fit_regressor(model: nn.Module, data, *, epochs: int, lr: float = 3e-3, batch_size: int = 128,
                  weight_decay: float = 1e-4, seed: int = 0, progress: bool = True, log=print,
                  **ignored: Any) -> dict[str, Any]:
    """MSE pre-training (:func:`~tasknet_edge.models.fitting.fit`, as classifiers pre-train); the history has
    the validation MSE after each epoch.  Classifier-only options (augment, label smoothing) are ignored."""
    from tasknet_edge.models.fitting import fit

    x = torch.as_tensor(data.train.x)
    y = torch.as_tensor(data.train.y, dtype=torch.float32)

    def batch_loss(idx: torch.Tensor, _gen: torch.Generator) -> torch.Tensor:
        pred = model(x[idx])
        return (pred - y[idx].reshape(pred.shape)).pow(2).mean()

    def validate(mean_loss: float) -> tuple[dict[str, float], str]:
        va = mse(model, data.valid.x, data.valid.y)
        return {"valid_task_loss": va}, f"train MSE {mean_loss:.4g}, valid MSE {va:.4g}"

    return fit(model, len(x), batch_loss, validate, epochs=epochs, lr=lr, batch_size=batch_size,
               weight_decay=weight_decay, seed=seed, progress=progress, log=log)


def describe_metric(info: dict[str, Any], split: str) -> str:
    """"valid accuracy 0.9912" or "valid MSE 0.0123": a stored task model's metric on a split, in words."""
    acc = info.get(f"{split}_accuracy")
    if acc is not None:
        return f"{split} accuracy {acc:.4f}"
    loss = info.get(f"{split}_task_loss")
    return f"{split} MSE {loss:.4g}" if loss is not None else f"{split}: not measured"
