"""Frozen outputs run once: what a frozen network gives for a data split is cached on disk, memory-mapped.

Algorithm 1 clamps the task net, so two of its outputs never change during a sweep: the targets
y = f(x), and in split mode the prefix's feature maps.  Recomputing them at every step is wasted work.
:func:`frozen_outputs` computes them once, in batches, into a ``.npy`` written under a temporary name
and renamed into place (a crash never leaves a half-written cache that a later run would trust), and
later calls open that file with ``mmap_mode='r'`` without running the network at all.

The key must change whenever the outputs would: :func:`cache_key` hashes the task model's hash, the
cut (None: f's own outputs), the data hash, the input shape and what else the caller names (the split and
its length) together.  It is the one key function for every cache here.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import atomic_path

_KEY = re.compile(r"[A-Za-z0-9._-]{1,128}")


def cache_key(model_hash: str, cut: str | None, data_hash: str, input_shape: tuple[int, ...] | None = None,
              extra: str = "") -> str:
    """A file-name-safe key from everything the cached outputs depend on (``cut`` None: f's outputs)."""
    if not model_hash or not data_hash:
        raise ValueError("a cache key needs the task model hash and the data hash")
    parts = [model_hash, str(cut), data_hash, "x".join(map(str, input_shape or ())), extra]
    digest = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:24]
    safe_cut = re.sub(r"[^A-Za-z0-9]+", "_", str(cut))[:32] if cut is not None else "f"
    return f"{safe_cut}-{digest}"


def cache_file(cache_dir: str | os.PathLike, kind: str, key: str) -> Path:
    """Where :func:`frozen_outputs` keeps the outputs of ``kind`` under ``key``."""
    return Path(cache_dir) / f"{kind}-{key}.npy"


def _valid(path: Path, n: int) -> np.memmap | None:
    """The cached array if the file is a complete .npy with ``n`` rows, else None."""
    try:
        arr = np.load(path, mmap_mode="r")
    except (OSError, ValueError):
        return None
    return arr if isinstance(arr, np.memmap) and arr.ndim >= 1 and arr.shape[0] == n else None


def frozen_outputs(net: nn.Module, x: np.ndarray, cache_dir: str | os.PathLike, key: str, *, kind: str = "features",
                   batch_size: int = 256, progress: bool = True, dtype: np.dtype | str = np.float32,
                   log: Callable[[str], None] | None = None) -> np.memmap:
    """``net(x)`` for all of ``x`` (N, ...), as a read-only memory map at ``cache_dir/<kind>-<key>.npy``.

    The network is run (under ``torch.inference_mode``, in its current mode -- frozen halves are in eval
    mode) only when no complete cache file with N rows exists.  ``key`` should come from :func:`cache_key`
    so that a different model, cut or data set never reuses the file.
    """
    if not isinstance(key, str) or not _KEY.fullmatch(key):
        raise UserError(f"cache key {key!r} is not a safe file name; use cache_key(...)")
    if not re.fullmatch(r"[a-z]+", kind):
        raise ValueError(f"cache kind {kind!r} must be a lower-case word")
    x = np.asarray(x) if not isinstance(x, np.ndarray) else x
    n = len(x)
    if n == 0:
        raise UserError("no inputs to compute features for (the data set is empty)")
    cache_dir = Path(cache_dir)
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cache directory {str(cache_dir)!r} cannot be created: {e.strerror or e}") from None
    final = cache_file(cache_dir, kind, key)
    hit = _valid(final, n)
    if hit is not None:
        return hit

    from tqdm.auto import tqdm

    from tasknet_edge.train.progress import bars_shown

    if log is not None:  # minutes on a large split or an early cut: say what runs before it runs
        log(f"computing the frozen {kind} of {n} inputs once (cached for every later point: {final.name})")

    try:
        param = next(net.parameters())
        device = param.device
    except StopIteration:
        device = torch.device("cpu")
    with atomic_path(final) as tmp:  # a killed computation leaves scratch the next one removes
        out: np.memmap | None = None
        with torch.inference_mode(), tqdm(total=n, desc=f"frozen {kind} ({key})", unit="img",
                                          disable=not bars_shown(progress), leave=False) as bar:
            for i in range(0, n, batch_size):
                xb = torch.as_tensor(np.ascontiguousarray(x[i:i + batch_size]), dtype=torch.float32, device=device)
                fb = net(xb)
                if not isinstance(fb, torch.Tensor):
                    raise UserError(f"the network returned a {type(fb).__name__}, not a tensor; it cannot be cached")
                if out is None:
                    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(dtype),
                                                    shape=(n, *fb.shape[1:]))
                out[i:i + len(fb)] = fb.detach().cpu().numpy()
                bar.update(len(fb))
        assert out is not None
        out.flush()
        del out
    return np.load(final, mmap_mode="r")


def cached_features(prefix: nn.Module, x: np.ndarray, cache_dir: str | os.PathLike, key: str, **kw) -> np.memmap:
    """The prefix's feature maps for ``x`` (see :func:`frozen_outputs`)."""
    return frozen_outputs(prefix, x, cache_dir, key, kind="features", **kw)


def cached_targets(task_model: nn.Module, x: np.ndarray, cache_dir: str | os.PathLike, key: str,
                   **kw) -> torch.Tensor:
    """y = f(x) for a whole split (logits or regression outputs), in memory (see :func:`frozen_outputs`)."""
    kw.setdefault("batch_size", 1000)
    return torch.from_numpy(np.array(frozen_outputs(task_model, x, cache_dir, key, kind="targets", **kw)))
