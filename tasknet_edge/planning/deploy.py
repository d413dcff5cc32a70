"""The two deployed halves at the embedding cut.

* robot: obstacle cloud (N, 2800) -> the int8-grid message (N, Z): MPNet's obstacle encoder and the
  codec's encoder.  It takes the cloud only: the planner's side inputs (current and goal) are the
  server's and are never an input of this model.
* server: (message, current, goal) -> next waypoint: the codec's decoder and MPNet's planner.
"""

from __future__ import annotations

import torch
from torch import nn

from tasknet_edge.codec.codec import MESSAGE_SCALE

from .nets import EmbeddingCodec, MPNet


class RobotModel(nn.Module):
    def __init__(self, net: MPNet, codec: EmbeddingCodec):
        super().__init__()
        self.encoder, self.code = net.encoder, codec.encoder

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        """The message as tanh values on the int8 grid (x 128 = the bytes sent)."""
        return torch.round(self.code(self.encoder(cloud)) * MESSAGE_SCALE).clamp(-128, 127) / MESSAGE_SCALE


class ServerModel(nn.Module):
    def __init__(self, net: MPNet, codec: EmbeddingCodec):
        super().__init__()
        self.decoder, self.planner = codec.decoder, net.planner

    def forward(self, message: torch.Tensor, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.planner(self.decoder(message), current, goal)


def robot_model(net: MPNet, codec: EmbeddingCodec) -> RobotModel:
    return RobotModel(net, codec).eval()


def server_model(net: MPNet, codec: EmbeddingCodec) -> ServerModel:
    return ServerModel(net, codec).eval()


def server_step(net: MPNet, codec: EmbeddingCodec, dropout: float | None = None):
    """The server's half as a planning step on int8 messages: (messages (n, Z), current, goal) -> next
    waypoints, the planner sampling its dropout at ``dropout`` (None: its trained rate), as
    :class:`tasknet_edge.link.plan_service.PlanServer` takes it."""
    from .train import planner_step

    step = planner_step(net.planner, dropout)

    @torch.no_grad()
    def run(message, current, goal):
        return step(codec.decode(torch.as_tensor(message)).numpy(), current, goal)
    return run
