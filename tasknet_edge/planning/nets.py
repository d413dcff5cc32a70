"""MPNet's networks (Qureshi et al., simple-2D): the obstacle encoder of a contractive auto-encoder and
the planning MLP, and the small codec that compresses the 28-value embedding at the cut.

Inputs are scaled by 1/20 (the workspace half-width) as in MPNet's code: a cloud of 1,400 points is
2,800 values in [-1, 1], a configuration 2.  ``width`` scales every hidden layer (1.0: MPNet's sizes)
so that tests and short runs can use the same layout small.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tasknet_edge.codec.codec import MESSAGE_SCALE, quantize_message, to_message

from .envs import BOUND, CLOUD_POINTS

EMBEDDING = 28
CLOUD_INPUTS = 2 * CLOUD_POINTS
ENCODER_HIDDEN = (512, 256, 128)
PLANNER_HIDDEN = (1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32)
CAE_LAMBDA = 1e-3  # MPNet's contractive penalty weight on the encoder's last layer


def _mlp(sizes: Sequence[int], dropout: float = 0.0, undropped_tail: int = 0) -> nn.Sequential:
    """Linear + PReLU between ``sizes``, no activation after the last; dropout after each hidden layer
    except the last ``undropped_tail`` (MPNet's planner keeps its narrowest layer free of dropout)."""
    layers: list[nn.Module] = []
    n_hidden = len(sizes) - 2
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < n_hidden:
            layers.append(nn.PReLU())
            if dropout > 0 and i < n_hidden - undropped_tail:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def _scaled(hidden: Sequence[int], width: float) -> list[int]:
    return [max(8, round(h * width)) for h in hidden]


class ObstacleEncoder(nn.Module):
    """Cloud (N, 2800) in workspace units -> embedding (N, 28): 2800-512-256-128-28, PReLU."""

    def __init__(self, width: float = 1.0, embedding: int = EMBEDDING):
        super().__init__()
        self.net = _mlp([CLOUD_INPUTS, *_scaled(ENCODER_HIDDEN, width), embedding])

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        return self.net(cloud / BOUND)


class ObstacleDecoder(nn.Module):
    """The auto-encoder's mirror, embedding -> cloud (pre-training only)."""

    def __init__(self, width: float = 1.0, embedding: int = EMBEDDING):
        super().__init__()
        self.net = _mlp([embedding, *_scaled(ENCODER_HIDDEN[::-1], width), CLOUD_INPUTS])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z) * BOUND


def contractive_penalty(encoder: ObstacleEncoder) -> torch.Tensor:
    """MPNet's regulariser: the sum of squared weights of the encoder's embedding layer (its code
    penalises that layer only; over all 1.6 M weights it would outweigh the reconstruction)."""
    return (encoder.net[-1].weight ** 2).sum()


class Planner(nn.Module):
    """[embedding, current, goal] -> next waypoint, all in workspace units (MPNet's planning MLP).

    ``move_scale`` given: the MLP predicts the move from ``current`` in units of ``move_scale`` (trained on
    steps at most that long) instead of MPNet's absolute waypoint, whose error under dropout was several
    units, more than the obstacles' effect on it."""

    def __init__(self, width: float = 1.0, dropout: float = 0.5, embedding: int = EMBEDDING,
                 move_scale: float | None = None):
        super().__init__()
        self.net = _mlp([embedding + 4, *_scaled(PLANNER_HIDDEN, width), 2], dropout=dropout, undropped_tail=1)
        self.move_scale = move_scale

    def forward(self, z: torch.Tensor, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        out = self.net(torch.cat([z, current / BOUND, goal / BOUND], dim=1))
        return out * BOUND if self.move_scale is None else current + out * self.move_scale


class MPNet(nn.Module):
    """The task network f: obstacle encoder (the robot's prefix) and planner (the server's suffix).  The
    cut is the embedding; current and goal are side inputs the server has, never inputs of the prefix."""

    def __init__(self, encoder_width: float = 1.0, planner_width: float = 1.0, dropout: float = 0.5,
                 move_scale: float | None = None):
        super().__init__()
        self.encoder = ObstacleEncoder(encoder_width)
        self.planner = Planner(planner_width, dropout, move_scale=move_scale)

    def forward(self, cloud: torch.Tensor, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.planner(self.encoder(cloud), current, goal)


def dropout_on(module: nn.Module) -> nn.Module:
    """Eval mode except dropout, which MPNet keeps on when planning (its samples vary the replans)."""
    module.eval()
    for m in module.modules():
        if isinstance(m, nn.Dropout):
            m.train()
    return module


class EmbeddingCodec(nn.Module):
    """The codec at the cut, as the TaskNet authors' planner code: Linear(28 -> Z) on the robot and
    Linear(Z -> 28) on the server, here with one hidden PReLU layer each side and the project's int8
    message between them (tanh, scale 1/128, straight-through rounding), so training sees the bytes sent."""

    def __init__(self, z: int, hidden: int = 64, embedding: int = EMBEDDING):
        super().__init__()
        self.z = z
        self.encoder = nn.Sequential(nn.Linear(embedding, hidden), nn.PReLU(), nn.Linear(hidden, z), nn.Tanh())
        self.decoder = nn.Sequential(nn.Linear(z, hidden), nn.PReLU(), nn.Linear(hidden, embedding))

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.decoder(quantize_message(self.encoder(e)))

    def message(self, e: torch.Tensor) -> torch.Tensor:
        """The int8 bytes (N, Z) the robot sends for embeddings ``e``."""
        return to_message(self.encoder(e))

    def decode(self, msg: torch.Tensor) -> torch.Tensor:
        return self.decoder(msg.to(torch.float32) / MESSAGE_SCALE)
