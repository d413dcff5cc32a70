"""ServerSide -> ONNX that takes the int8 message as it arrives, with a dynamic batch.

The server receives bytes; the model takes them as an int8 tensor [N, Z] and dequantizes inside
(``ServerSide.forward`` divides by 128), so no float conversion happens outside the file.  The
batch axis stays dynamic because a server decodes whatever messages have queued up.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tasknet_edge.export.runtime import ServerDecoder

from tasknet_edge.store.artifacts import atomic_path

from .tflite_export import torch_to_onnx

if TYPE_CHECKING:
    from torch import nn

INPUT_NAME = "message"
OUTPUT_NAME = "output"


def export_server_onnx(server: nn.Module, z: int, out_path: str | os.PathLike, *,
                       messages: np.ndarray | None = None, atol: float = 1e-4) -> dict[str, Any]:
    """Write ``server`` as ONNX (int8 ``message`` [N, Z] -> ``output``) and check it against PyTorch.

    The check runs onnxruntime on ``messages`` (int8 [N, Z]; random ones when not given) at two
    batch sizes, so a batch axis baked in by the exporter is caught here and not on the server.
    Returns the check's figures.
    """

    rng = np.random.default_rng(0)
    if messages is None:
        messages = rng.integers(-128, 128, size=(8, z), dtype=np.int8)
    messages = np.asarray(messages, dtype=np.int8)
    if messages.ndim != 2 or messages.shape[1] != z:
        raise ValueError(f"messages must be int8 [N, {z}], got shape {messages.shape}")
    server = server.eval()
    with atomic_path(out_path) as tmp:
        torch_to_onnx(server, np.zeros((2, z), np.int8), tmp, input_name=INPUT_NAME, output_name=OUTPUT_NAME,
                      dynamic_batch=True)
        diff = _check(server, tmp, messages, atol)
    return {"server_onnx": Path(out_path).name, "input": INPUT_NAME, "input_type": "int8",
            "input_shape": ["N", int(z)], "ort_vs_torch_max_abs_diff": diff, "checked_samples": int(len(messages))}


def _check(server: nn.Module, path: Path, messages: np.ndarray, atol: float) -> float:
    import onnx
    import torch
    onnx.checker.check_model(os.fspath(path))
    dec = ServerDecoder(path)
    with torch.no_grad():
        ref = server(torch.from_numpy(messages)).numpy()
    got = dec.decode_many(messages)
    one = dec.decode(messages[0].tobytes())  # batch of one, through the bytes path
    diff = float(max(np.max(np.abs(got - ref)), np.max(np.abs(one - ref[0]))))
    if not diff <= atol * max(1.0, float(np.max(np.abs(ref)))):
        raise RuntimeError(f"server ONNX disagrees with PyTorch: max abs diff {diff:.3g}")
    return diff


def run_server_onnx(path: str | os.PathLike, messages: np.ndarray, batch: int = 256) -> np.ndarray:
    """Decode int8 messages [N, Z] with onnxruntime in chunks (the deployed server path)."""
    dec = ServerDecoder(path)
    outs = [dec.decode_many(messages[i:i + batch]) for i in range(0, len(messages), batch)]
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)
