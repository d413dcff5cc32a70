"""Codecs: a robot encoder x -> z and a server decoder z -> x_hat, with an int8 message in between.

The bottleneck is what goes on the wire, so training sees it exactly as it will be sent.  The format
itself is defined in :mod:`tasknet_edge.codec.message`; this module is its torch side.  Each of the Z message
bytes is one of two kinds (``MESSAGES``):

- ``scalar``: ``z = tanh(u)`` rounded to int8 with scale 1/128 (straight-through gradient).  That
  scale is the fixed output quantization TFLite uses for an int8 TANH, so the exported robot
  model's int8 output tensor *is* the message, byte for byte, with no calibration of its own.
- ``categorical``: the byte is the index of one of 256 learned codes (a one-byte vector quantizer):
  the encoder gives 256 logits per byte, the robot sends the argmax, the decoder's first layer is
  the code book.  Trained straight-through (hard one-hot forward, softmax gradient), so the
  gradient says which *code* would serve each input better, not only which way to move a scalar.
  At Z = 1 this matters: one scalar byte must order all classes along a line and errs between
  neighbours (the MNIST sweep's Z = 1 rows measure it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from tasknet_edge.models.store import fold_norms

from .message import CODES, MESSAGES, QMAX, QMIN, decoder_inputs, kind
from .message import SCALE as MESSAGE_SCALE
from .message import check_kind as check_message

__all__ = ["CODES", "MESSAGES", "MESSAGE_SCALE", "Codec", "Decoder", "Encoder", "MessagePrior", "RobotSide",
           "ServerSide", "check_message", "decoder_inputs", "from_message", "message_counts", "quantize_message",
           "to_message"]


def quantize_message(z: torch.Tensor) -> torch.Tensor:
    """Round z in [-1, 1] to the int8 grid it is sent on, with a straight-through gradient."""
    q = torch.clamp(torch.round(z * MESSAGE_SCALE), QMIN, QMAX) / MESSAGE_SCALE
    return z + (q - z).detach()


def to_message(out: torch.Tensor, message: str = "scalar") -> torch.Tensor:
    """The int8 bytes [N, Z] sent for the robot's output: z in [-1, 1] (scalar), or logits [N, Z * 256]
    (categorical: the byte is the argmax code, minus 128)."""
    return kind(message).to_message(out)


def from_message(q: torch.Tensor, message: str = "scalar") -> torch.Tensor:
    """Received int8 bytes [N, Z] -> the decoder's input: z (scalar), or one-hot codes [N, Z * 256]."""
    return kind(message).from_message(q)


def _norm(norm: bool, channels: int, dims: int) -> list[nn.Module]:
    """A batch norm after a conv/linear layer when ``norm``: faster, steadier training of the deep chain
    encoder -> decoder -> frozen f; at deployment it folds into the layer before it."""
    if not norm:
        return []
    return [nn.BatchNorm2d(channels) if dims == 2 else nn.BatchNorm1d(channels)]


class Encoder(nn.Module):
    """Strided 3x3 convolutions (ReLU), then a small MLP down to Z, then tanh (scalar message) or to
    Z x 256 code logits (categorical message).

    Only Edge TPU-mappable operations (CONV_2D, RELU, FULLY_CONNECTED, TANH), so the robot side
    exports cleanly.  When ``variational``, a second head gives log-variances (training only).
    """

    def __init__(self, in_shape: Sequence[int], z: int, channels: Sequence[int] = (16, 32),
                 hidden: int = 128, variational: bool = False, norm: bool = False, message: str = "scalar",
                 depth: int = 1):
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, not {depth}")
        if variational and not kind(message).continuous:
            raise ValueError("a variational (task-agnostic VAE) codec needs scalar messages")
        self.message = message
        outs = decoder_inputs(z, message)
        c, h, w = in_shape
        layers: list[nn.Module] = []
        for ch in channels:
            layers += [nn.Conv2d(c, ch, 3, stride=2, padding=1), *_norm(norm, ch, 2), nn.ReLU()]
            # depth > 1: stride-1 convolutions after each strided one, so a photo's texture is read before
            # it is pooled away (a 4-value code must say what f would)
            for _ in range(depth - 1):
                layers += [nn.Conv2d(ch, ch, 3, stride=1, padding=1), *_norm(norm, ch, 2), nn.ReLU()]
            c, h, w = ch, math.ceil(h / 2), math.ceil(w / 2)
        self.convs = nn.Sequential(*layers)
        self.conv_shape = (c, h, w)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c * h * w, hidden), *_norm(norm, hidden, 1), nn.ReLU())
        self.mean = nn.Linear(hidden, outs)
        # Standardising the pre-tanh values keeps tanh out of saturation, where its gradient vanishes and a
        # small bottleneck collapses to a constant message (for code logits: keeps every code in play).
        # At export it folds into ``mean`` (fold()).
        self.standardize: nn.Module = nn.BatchNorm1d(outs, affine=False, momentum=0.05)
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
        fold_norms(enc.convs)
        fold_norms(enc.fc)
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
        """The deterministic path the robot runs: z = tanh(mean) in [-1, 1], or the code logits."""
        u = self.forward_stats(x)[0]
        return kind(self.message).head(u)


class Decoder(nn.Module):
    """Mirror of :class:`Encoder`: MLP, reshape, transposed convolutions back to ``out_shape``."""

    def __init__(self, out_shape: Sequence[int], z: int, conv_shape: Sequence[int],
                 channels: Sequence[int] = (16, 32), hidden: int = 128, out_activation: str = "none",
                 norm: bool = False, message: str = "scalar"):
        super().__init__()
        c, h, w = conv_shape
        self.conv_shape = tuple(conv_shape)
        self.message = check_message(message)
        self.in_features = decoder_inputs(z, message)  # categorical: the first Linear is the code book
        self.fc = nn.Sequential(nn.Linear(self.in_features, hidden), *_norm(norm, hidden, 1), nn.ReLU(),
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
                 hidden: int = 128, variational: bool = False, out_activation: str = "none", norm: bool = False,
                 message: str = "scalar", softmax_gain: bool = False, depth: int = 1):
        super().__init__()
        # Every constructor argument, stored in checkpoints: a run is rebuilt from what it was built with,
        # never from today's defaults (a later change of a default cannot silently break an old run).
        self.config = {"in_shape": [int(d) for d in in_shape], "z": int(z), "channels": [int(c) for c in channels],
                       "hidden": int(hidden), "variational": bool(variational), "out_activation": str(out_activation),
                       "norm": bool(norm), "message": str(message)}
        if softmax_gain:  # only when set, so the configs (and state dicts) of earlier codecs stay as they were
            self.config["softmax_gain"] = True
        if depth != 1:  # likewise
            self.config["depth"] = int(depth)
        self.in_shape = tuple(in_shape)
        self.encoder = Encoder(in_shape, z, channels, hidden, variational, norm, message, depth)
        self.decoder = Decoder(in_shape, z, self.encoder.conv_shape, channels, hidden, out_activation, norm,
                               message)
        self.variational = variational
        self.message = message
        self.z = z
        # Categorical bytes: the code logits are standardised per code over the batch (Encoder.standardize),
        # which caps how peaked the softmax over 256 codes can get (a code one input in ten uses reaches a
        # logit ~3.3 above the rest: probability ~0.1).  A learned gain (log scale) lets the training softmax
        # become as sure as the argmax the robot sends; the argmax, and so the export, do not depend on it.
        if softmax_gain and not kind(message).learned_codes:
            raise ValueError("softmax_gain is for categorical messages")
        self.log_gain = nn.Parameter(torch.zeros(())) if softmax_gain else None

    def code_probs(self, logits: torch.Tensor) -> torch.Tensor:
        """Training softmax over each byte's 256 codes (``logits`` [..., 256]), with the learned gain."""
        return torch.softmax(logits * self.log_gain.exp() if self.log_gain is not None else logits, -1)

    def refine(self, base: Codec) -> Codec:
        """Start this categorical codec (Z >= 2) from a trained one-byte codec ``base``: byte 1 *is* base's
        byte (its encoder -- convolutions, MLP, byte-1 head and standardisation -- copied and frozen), and the
        decoder starts as base's with the new bytes' code-book columns zero, so training starts from exactly
        base's accuracy and bytes 2..Z learn to refine it.  Straight-through training of Z >= 2 bytes from
        scratch is the weaker estimator: on MNIST it ended below one exactly trained byte on every seed.
        The freezing lives in this object (requires_grad, gradient and statistics hooks), not in the
        checkpoint: a refined codec loads, folds and exports like any other."""
        mine, theirs = dict(self.config), dict(base.config)
        if not (kind(self.message).learned_codes and kind(base.message).learned_codes and self.z >= 2
                and base.z == 1):
            raise ValueError("refine starts a categorical Z >= 2 codec from a categorical one-byte codec")
        for k in ("z", "softmax_gain"):
            mine.pop(k, None)
            theirs.pop(k, None)
        if mine != theirs:
            raise ValueError(f"the one-byte codec was built otherwise: {theirs} vs {mine}")
        own, src = self.state_dict(), base.state_dict()
        with torch.no_grad():
            for k, t in own.items():
                v = src[k]
                if t.shape == v.shape:
                    t.copy_(v)
                elif k.startswith(("encoder.mean.", "encoder.standardize.running_")):
                    t[:CODES].copy_(v)  # byte 1's head and statistics; the new bytes keep their fresh init
                elif k == "decoder.fc.0.weight":  # the code book: byte 1's columns, the new bytes' start unread
                    t.zero_()
                    t[:, :CODES].copy_(v)
                else:
                    raise ValueError(f"cannot refine {k}: {tuple(v.shape)} -> {tuple(t.shape)}")
        self.load_state_dict(own)
        enc = self.encoder
        for p in [*enc.convs.parameters(), *enc.fc.parameters()]:
            p.requires_grad_(False)
        for part in (enc.convs, enc.fc):  # their batch norms (norm=True) keep base's statistics too
            part.register_forward_pre_hook(lambda module, _args: module.eval() and None)

        def keep_byte1_grad(g: torch.Tensor) -> torch.Tensor:
            g = g.clone()
            g[:CODES] = 0
            return g

        enc.mean.weight.register_hook(keep_byte1_grad)
        enc.mean.bias.register_hook(keep_byte1_grad)
        frozen = {n: b[:CODES].clone() for n, b in enc.standardize.named_buffers() if n.startswith("running_")}

        def keep_byte1_stats(module: nn.Module, _args, _out) -> None:
            # new tensors, not an in-place write: autograd may hold the ones this forward used
            for n, v in frozen.items():
                setattr(module, n, torch.cat([v, getattr(module, n)[CODES:].detach()]))

        enc.standardize.register_forward_hook(keep_byte1_stats)
        return self

    @classmethod
    def from_config(cls, config: dict) -> Codec:
        """The codec a checkpoint's ``codec_config`` describes (weights not loaded)."""
        cfg = dict(config)
        return cls(tuple(cfg.pop("in_shape")), int(cfg.pop("z")), channels=tuple(cfg.pop("channels")), **cfg)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (x_hat, z_sent, kl).  In training a variational codec samples u ~ N(mean, var).

        For a categorical message ``z_sent`` is the one-hot codes [N, Z * 256] the decoder reads.
        """
        mean, logvar = self.encoder.forward_stats(x)
        # The message is computed in float32 even under bf16 autocast: the int8 grid needs the precision.
        mean = mean.float()
        if kind(self.message).learned_codes:
            logits = mean.view(mean.shape[0], self.z, CODES)
            hard = nn.functional.one_hot(logits.argmax(-1), CODES).to(logits.dtype)
            if self.training:  # straight-through: the hard code forward, the softmax's gradient backward
                soft = self.code_probs(logits)
                hard = hard + soft - soft.detach()
            onehot = hard.reshape(mean.shape[0], -1)
            return self.decoder(onehot), onehot, mean.new_zeros(())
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


class MessagePrior(nn.Module):
    """The rate term's model of the sent bytes: per byte position a distribution over the 256 values, the
    running maximum-likelihood estimate (an exponential moving average of the training batches' byte
    histograms), so it tracks the encoder without a learning rate of its own.

    ``bits`` is the code length of each message under it, differentiable in the encoder's output: for
    categorical bytes through the straight-through one-hot (the softmax's gradient moves probability to
    cheaper codes); for scalar bytes as a discretised density, the negative log-probability interpolated
    linearly between the two grid points around 128 z (the gradient points to the cheaper neighbour).
    What is shipped for coding is not this estimate but the final encoder's exact training-split histogram
    (:func:`message_counts`, then :func:`tasknet_edge.codec.message.prior_table`).
    """

    def __init__(self, z: int, momentum: float = 0.01, floor: float = 1e-6):
        super().__init__()
        self.register_buffer("probs", torch.full((z, CODES), 1.0 / CODES))
        self.momentum, self.floor = momentum, floor

    def _histogram(self, z_sent: torch.Tensor, message: str) -> torch.Tensor:
        return kind(message).histogram(z_sent, self.probs.shape[0])

    def bits(self, z_sent: torch.Tensor, message: str) -> torch.Tensor:
        """Code length in bits [N] of each message (the decoder's input ``z_sent`` of :meth:`Codec.forward`);
        in training mode the estimate is updated with this batch first."""
        if self.training:
            with torch.no_grad():
                self.probs.mul_(1 - self.momentum).add_(self.momentum * self._histogram(z_sent, message))
        p = self.probs + self.floor
        nll = -torch.log2(p / p.sum(-1, keepdim=True))  # [Z, 256], a constant for the encoder's gradient
        return kind(message).bits(z_sent, nll)


@torch.no_grad()
def message_counts(encoder: nn.Module, x, batch_size: int = 1000) -> np.ndarray:
    """Histogram [Z, 256] (int64) of the bytes ``encoder`` (eval mode) sends for inputs ``x`` (array-like
    [N, ...]): the weights of the prior table an export ships."""
    was = encoder.training
    encoder.eval()
    message = encoder.message
    counts = None
    for i in range(0, len(x), batch_size):
        xb = torch.from_numpy(np.array(x[i:i + batch_size], dtype=np.float32))
        q = to_message(encoder(xb), message).to(torch.int64) - QMIN  # [n, Z] in 0..255
        c = nn.functional.one_hot(q, CODES).sum(0)
        counts = c if counts is None else counts + c
    encoder.train(was)
    if counts is None:
        raise ValueError("no inputs to count messages on")
    return counts.numpy().astype(np.int64)


class RobotSide(nn.Module):
    """What runs on the robot: an optional frozen prefix, then the encoder.  Output: z in [-1, 1]
    (scalar message) or code logits [N, Z * 256] (categorical); ``to_message`` makes the bytes."""

    def __init__(self, encoder: Encoder, prefix: nn.Module | None = None):
        super().__init__()
        self.prefix = prefix if prefix is not None else nn.Identity()
        self.encoder = encoder.fold()
        self.message = encoder.message

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.prefix(x))


class ServerSide(nn.Module):
    """What runs on the server: the int8 message -> z (or one-hot codes), decode, run the rest of the
    task network."""

    def __init__(self, decoder: Decoder, suffix: nn.Module):
        super().__init__()
        self.decoder = decoder
        self.suffix = suffix
        self.message = decoder.message

    def forward(self, message: torch.Tensor) -> torch.Tensor:
        return self.suffix(self.decoder(from_message(message, self.message)))
