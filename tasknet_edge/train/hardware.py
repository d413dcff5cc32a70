"""What this CPU offers training: bf16 arithmetic, the fast memory layout, and how much memory we used."""

from __future__ import annotations

import resource

import torch


def use_bf16(precision: str) -> bool:
    """Whether training steps run under bfloat16 autocast.  "auto" picks it where the CPU has native bf16
    (AVX512-BF16 or AMX), where a codec + f step is faster.  Evaluation is always float32, so every
    accuracy reported is that of the float32/int8 pipeline that is deployed."""
    if precision != "auto":
        return precision == "bf16"
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:
        return False


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """A batch of images or feature maps in NHWC memory order (the layout the fast CPU kernels use)."""
    return x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x


def peak_rss_mib(children: bool = False) -> float:
    """Peak resident memory of this process (or of its finished children), MiB."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0
