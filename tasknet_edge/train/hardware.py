"""Training arithmetic and memory: bf16 autocast when asked for, the fast memory layout, peak memory."""

from __future__ import annotations

import resource

import torch


def use_bf16(precision: str) -> bool:
    """Whether training steps run under bfloat16 autocast (only when asked for: ``--precision bf16``).
    Evaluation is always float32, so every accuracy reported is that of the pipeline that is deployed."""
    return precision == "bf16"


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """A batch of images or feature maps in NHWC memory order (the layout the fast CPU kernels use)."""
    return x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x


def peak_rss_mib(children: bool = False) -> float:
    """Peak resident memory of this process (or of its finished children), MiB."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0
