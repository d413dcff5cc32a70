"""The frozen prefix runs once: its feature maps for a training set are cached on disk, memory-mapped.

In split mode the robot's prefix is frozen (Algorithm 1 clamps the task net), so recomputing it at
every codec training step is wasted work.  :func:`cached_features` computes the prefix outputs once,
in batches, into a ``.npy`` written under a temporary name and renamed into place (a crash never
leaves a half-written cache that a later run would trust), and later calls open that file with
``mmap_mode='r'`` without running the prefix at all.

The cache key must change whenever the features would: :func:`feature_cache_key` hashes the task
model's hash, the cut, the data hash and the input shape together.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import UserError

_KEY = re.compile(r"[A-Za-z0-9._-]{1,128}")


def feature_cache_key(model_hash: str, cut: str, data_hash: str, input_shape: tuple[int, ...] | None = None,
                      extra: str = "") -> str:
    """A file-name-safe key from everything the cached features depend on."""
    if not model_hash or not data_hash or not cut:
        raise ValueError("a feature cache key needs the task model hash, the cut and the data hash")
    parts = [model_hash, str(cut), data_hash, "x".join(map(str, input_shape or ())), extra]
    digest = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:24]
    safe_cut = re.sub(r"[^A-Za-z0-9]+", "_", str(cut))[:32]
    return f"{safe_cut}-{digest}"


def _valid(path: Path, n: int) -> np.memmap | None:
    """The cached array if the file is a complete .npy with ``n`` rows, else None."""
    try:
        arr = np.load(path, mmap_mode="r")
    except (OSError, ValueError):
        return None
    return arr if isinstance(arr, np.memmap) and arr.ndim >= 1 and arr.shape[0] == n else None


def cached_features(prefix: nn.Module, x: np.ndarray, cache_dir: str | os.PathLike, key: str, *,
                    batch_size: int = 256, progress: bool = True, dtype: np.dtype | str = np.float32,
                    ) -> np.memmap:
    """``prefix(x)`` for all of ``x`` (N, ...), as a read-only memory map at ``cache_dir/features-<key>.npy``.

    The prefix is run (under ``torch.inference_mode``, in its current mode -- frozen halves are in eval
    mode) only when no complete cache file with N rows exists.  ``key`` should come from
    :func:`feature_cache_key` so that a different model, cut or data set never reuses the file.
    """
    if not isinstance(key, str) or not _KEY.fullmatch(key):
        raise UserError(f"feature cache key {key!r} is not a safe file name; use feature_cache_key(...)")
    x = np.asarray(x) if not isinstance(x, np.ndarray) else x
    n = len(x)
    if n == 0:
        raise UserError("no inputs to compute features for (the data set is empty)")
    cache_dir = Path(cache_dir)
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"feature cache directory {str(cache_dir)!r} cannot be created: {e.strerror or e}") from None
    final = cache_dir / f"features-{key}.npy"
    hit = _valid(final, n)
    if hit is not None:
        return hit

    from tqdm.auto import tqdm

    try:
        param = next(prefix.parameters())
        device = param.device
    except StopIteration:
        device = torch.device("cpu")
    fd, tmp_name = tempfile.mkstemp(dir=cache_dir, prefix=f".features-{key}.", suffix=".npy.tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        out: np.memmap | None = None
        with torch.inference_mode(), tqdm(total=n, desc=f"prefix features ({key})", unit="img",
                                          disable=not progress, leave=False) as bar:
            for i in range(0, n, batch_size):
                xb = torch.as_tensor(np.ascontiguousarray(x[i:i + batch_size]), dtype=torch.float32, device=device)
                fb = prefix(xb)
                if not isinstance(fb, torch.Tensor):
                    raise UserError(f"the prefix returned a {type(fb).__name__}, not a tensor; it cannot be cached")
                if out is None:
                    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(dtype),
                                                    shape=(n, *fb.shape[1:]))
                out[i:i + len(fb)] = fb.detach().cpu().numpy()
                bar.update(len(fb))
        assert out is not None
        out.flush()
        del out
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return np.load(final, mmap_mode="r")
