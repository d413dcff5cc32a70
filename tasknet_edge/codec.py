"""Codecs: a robot encoder x -> z and a server decoder z -> x_hat, with an int8 message in between.

The bottleneck is what goes on the wire, so training sees it exactly as it will be sent:
``z = tanh(u)`` is rounded to int8 with scale 1/128 (straight-through gradient).  That scale is
the fixed output quantization TFLite uses for an int8 TANH, so the exported robot model's int8
output tensor *is* the message, byte for byte, with no calibration of its own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

MESSAGE_SCALE = 128.0  # z = q / 128, q in [-128, 127]: TFLite's fixed int8 TANH output quantization


def quantize_message(z: torch.Tensor) -> torch.Tensor:
    """Round z in [-1, 1] to the int8 grid it is sent on, with a straight-through gradient."""
    q = torch.clamp(torch.round(z * MESSAGE_SCALE), -128, 127) / MESSAGE_SCALE
    return z + (q - z).detach()


def to_message(z: torch.Tensor) -> torch.Tensor:
    """The int8 bytes sent for z (one byte per value)."""
    return torch.clamp(torch.round(z * MESSAGE_SCALE), -128, 127).to(torch.int8)


def from_message(q: torch.Tensor) -> torch.Tensor:
    """Dequantize received int8 bytes back to z."""
    return q.to(torch.float32) / MESSAGE_SCALE


def _norm(norm: bool, channels: int, dims: int) -> list[nn.Module]:
    """A batch norm after a conv/linear layer when ``norm``: faster, steadier training of the deep chain
    encoder -> decoder -> frozen f; at deployment it folds into the layer before it."""
    if not norm:
        return []
    return [nn.BatchNorm2d(channels) if dims == 2 else nn.BatchNorm1d(channels)]


def _fold_norms(seq: nn.Sequential) -> None:
    """Fold each eval-mode batch norm into the conv/linear layer right before it, in place."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

    mods = list(seq)
    for i in range(1, len(mods)):
        prev, bn = mods[i - 1], mods[i]
        if isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d)):
            if isinstance(prev, nn.Conv2d):
                seq[i - 1] = fuse_conv_bn_eval(prev, bn)
            elif isinstance(prev, nn.Linear):
                seq[i - 1] = fuse_linear_bn_eval(prev, bn)
            else:
                continue
            seq[i] = nn.Identity()


class Encoder(nn.Module):
    """Strided 3x3 convolutions (ReLU), then a small MLP down to Z, then tanh.

    Only Edge TPU-mappable operations (CONV_2D, RELU, FULLY_CONNECTED, TANH), so the robot side
    exports cleanly.  When ``variational``, a second head gives log-variances (training only).
    """

    def __init__(self, in_shape: Sequence[int], z: int, channels: Sequence[int] = (16, 32),
                 hidden: int = 128, variational: bool = False, norm: bool = False):
        super().__init__()
        c, h, w = in_shape
        layers: list[nn.Module] = []
        for ch in channels:
            layers += [nn.Conv2d(c, ch, 3, stride=2, padding=1), *_norm(norm, ch, 2), nn.ReLU()]
            c, h, w = ch, math.ceil(h / 2), math.ceil(w / 2)
        self.convs = nn.Sequential(*layers)
        self.conv_shape = (c, h, w)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c * h * w, hidden), *_norm(norm, hidden, 1), nn.ReLU())
        self.mean = nn.Linear(hidden, z)
        # Standardising the pre-tanh values keeps tanh out of saturation, where its gradient vanishes and a
        # small bottleneck collapses to a constant message.  At export it folds into ``mean`` (fold()).
        self.standardize: nn.Module = nn.BatchNorm1d(z, affine=False, momentum=0.05)
        self.logvar = nn.Linear(hidden, z) if variational else None
        self.z = z

    def forward_stats(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Pre-tanh mean (and log-variance for a variational encoder)."""
        hid = self.fc(self.convs(x))
        return self.standardize(self.mean(hid)), (self.logvar(hid) if self.logvar is not None else None)

    def fold(self) -> Encoder:
        """A copy for deployment: batch norms and the standardisation folded into the layers before them
        (same outputs in eval mode), so the robot runs only CONV_2D, FULLY_CONNECTED, RELU and TANH."""
        import copy

        enc = copy.deepcopy(self).eval()
        _fold_norms(enc.convs)
        _fold_norms(enc.fc)
        bn = enc.standardize
        if isinstance(bn, nn.BatchNorm1d):
            inv = torch.rsqrt(bn.running_var + bn.eps)
            with torch.no_grad():
                enc.mean.weight.mul_(inv[:, None])
                enc.mean.bias.sub_(bn.running_mean).mul_(inv)
            enc.standardize = nn.Identity()
        enc.logvar = None
        return enc

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The deterministic message path the robot runs: z = tanh(mean) in [-1, 1]."""
        return torch.tanh(self.forward_stats(x)[0])


class Decoder(nn.Module):
    """Mirror of :class:`Encoder`: MLP, reshape, transposed convolutions back to ``out_shape``."""

    def __init__(self, out_shape: Sequence[int], z: int, conv_shape: Sequence[int],
                 channels: Sequence[int] = (16, 32), hidden: int = 128, out_activation: str = "none",
                 norm: bool = False):
        super().__init__()
        c, h, w = conv_shape
        self.conv_shape = tuple(conv_shape)
        self.fc = nn.Sequential(nn.Linear(z, hidden), *_norm(norm, hidden, 1), nn.ReLU(),
                                nn.Linear(hidden, c * h * w), nn.ReLU())
        # Sizes the encoder produced at each stage, so transposed convs land exactly on them.
        sizes = [tuple(out_shape[1:])]
        for _ in channels:
            sizes.append((math.ceil(sizes[-1][0] / 2), math.ceil(sizes[-1][1] / 2)))
        outs = [out_shape[0], *channels[:-1]]
        layers: list[nn.Module] = []
        for i in reversed(range(len(channels))):
            (th, tw), (sh, sw) = sizes[i], sizes[i + 1]
            pad = (th - (2 * sh - 1), tw - (2 * sw - 1))  # output_padding for k=3, s=2, p=1
            layers.append(nn.ConvTranspose2d(channels[i], outs[i], 3, stride=2, padding=1, output_padding=pad))
            if i > 0:
                layers += [*_norm(norm, outs[i], 2), nn.ReLU()]
        if out_activation == "sigmoid":
            layers.append(nn.Sigmoid())
        elif out_activation != "none":
            raise ValueError(f"out_activation must be 'sigmoid' or 'none', not {out_activation!r}")
        self.deconvs = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconvs(self.fc(z).view(-1, *self.conv_shape))


class Codec(nn.Module):
    """Encoder + int8 message + decoder, trained as one (Algorithm 1's theta_e, theta_d)."""

    def __init__(self, in_shape: Sequence[int], z: int, channels: Sequence[int] = (16, 32),
                 hidden: int = 128, variational: bool = False, out_activation: str = "none", norm: bool = False):
        super().__init__()
        self.in_shape = tuple(in_shape)
        self.encoder = Encoder(in_shape, z, channels, hidden, variational, norm)
        self.decoder = Decoder(in_shape, z, self.encoder.conv_shape, channels, hidden, out_activation, norm)
        self.variational = variational
        self.z = z

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (x_hat, z_sent, kl).  In training a variational codec samples u ~ N(mean, var)."""
        mean, logvar = self.encoder.forward_stats(x)
        # The message is computed in float32 even under bf16 autocast: the int8 grid needs the precision.
        mean = mean.float()
        logvar = logvar.float() if logvar is not None else None
        kl = mean.new_zeros(())
        u = mean
        if logvar is not None:
            logvar = logvar.clamp(-12, 6)
            kl = 0.5 * (mean.pow(2) + logvar.exp() - 1 - logvar).sum(dim=1).mean()
            if self.training:
                u = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        z = quantize_message(torch.tanh(u))
        return self.decoder(z), z, kl


class RobotSide(nn.Module):
    """What runs on the robot: an optional frozen prefix, then the encoder.  Output: z in [-1, 1]."""

    def __init__(self, encoder: Encoder, prefix: nn.Module | None = None):
        super().__init__()
        self.prefix = prefix if prefix is not None else nn.Identity()
        self.encoder = encoder.fold()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.prefix(x))


class ServerSide(nn.Module):
    """What runs on the server: dequantize the int8 message, decode, run the rest of the task network."""

    def __init__(self, decoder: Decoder, suffix: nn.Module):
        super().__init__()
        self.decoder = decoder
        self.suffix = suffix

    def forward(self, message: torch.Tensor) -> torch.Tensor:
        return self.suffix(self.decoder(message.to(torch.float32) / MESSAGE_SCALE))
