"""The robot runtime: camera frame -> int8 message bytes, and the server's bytes -> task output.

It runs what export makes, on the robot, so it imports only numpy, a TFLite interpreter
(``tflite_runtime`` as on a Coral board, else ``ai_edge_litert``) and the torch-free message format
(:mod:`tasknet_edge.codec.message`): the package installed with ``--no-deps`` runs it under Python 3.11 with
numpy 1.26 (``make robot-venv``).  The server side (:class:`ServerDecoder`) imports onnxruntime only
when it is built.

For a full-integer model whose output is the int8 TANH (1/128, 0) the output tensor's bytes are the
scalar message as they are; a float model's output is rounded onto the same grid.  A categorical model
ends in its last FULLY_CONNECTED; the argmax over each byte's code logits, a few hundred comparisons,
runs here.

Entropy-coded payloads: :meth:`RobotEncoder.encode_block` codes the messages of several frames as one block
under the export's prior table (``prior.json``, :func:`read_prior`) with the ``constriction`` range coder,
and :meth:`ServerDecoder.decode_block` decodes it back to exactly those messages.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

from tasknet_edge.codec import message as msg

EDGETPU_LIBRARY = {"linux": "libedgetpu.so.1", "darwin": "libedgetpu.1.dylib", "win32": "edgetpu.dll"}


def _interpreter_module() -> Any:
    """``tflite_runtime.interpreter`` where installed (robots), else ``ai_edge_litert.interpreter``."""
    try:
        from tflite_runtime import interpreter as mod  # type: ignore[import-not-found]
    except ImportError:
        try:
            from ai_edge_litert import interpreter as mod  # type: ignore[import-not-found]
        except ImportError as e:
            raise ImportError("no TFLite interpreter: install tflite-runtime (robot) or ai-edge-litert") from e
    return mod


def interpreter_name() -> str:
    """Which interpreter package this process uses (for reports)."""
    return _interpreter_module().__name__.split(".")[0]


def _quant(detail: dict) -> tuple[float, int]:
    scale, zero = detail.get("quantization", (0.0, 0))
    return float(scale), int(zero)


class RobotEncoder:
    """Runs the exported robot model on one frame at a time and returns the message bytes.

    ``frame`` may be channels-first (C, H, W) as in training or channels-last (H, W, C) as cameras
    give it, with or without a leading batch of 1; float frames are in [0, 1], uint8 frames are raw
    pixel codes k on the grid the model was calibrated on (k/255 for camera data, k/256 for the MNIST
    pickle; k/255 for a float model), so they reach the quantized input exactly.  Quantization to the model's input type happens here, with the model's own
    input scale and zero point, so callers never see it.

    The CPU kernels are TFLite's built-in ones, without the default XNNPACK delegate: XNNPACK's
    int8 kernels in ai-edge-litert 2.3 round a few values differently from tflite-runtime 2.14,
    and a message should not depend on which interpreter encoded it.  ``xnnpack=True`` trades
    that for speed.  (An Edge TPU computes its own int8 arithmetic; its bytes may differ by a step.)
    """

    def __init__(self, model_path: str | os.PathLike | bytes, *, message: str = "scalar", edgetpu: bool = False,
                 num_threads: int | None = 1, xnnpack: bool = False):
        self.message = msg.check_kind(message)
        mod = _interpreter_module()
        if isinstance(model_path, bytes):  # bytes already verified by the caller (tasknet_edge.export.verify)
            self._model = model_path  # kept alive: the interpreter reads from it
            kwargs: dict[str, Any] = {"model_content": model_path}
        else:
            kwargs = {"model_path": os.fspath(model_path)}
        if num_threads is not None:
            kwargs["num_threads"] = num_threads
        resolver = getattr(mod, "OpResolverType", None)
        if not xnnpack and resolver is not None:
            kwargs["experimental_op_resolver_type"] = resolver.BUILTIN_WITHOUT_DEFAULT_DELEGATES
        if edgetpu:  # a compiled *_edgetpu.tflite needs the Edge TPU delegate from libedgetpu
            lib = EDGETPU_LIBRARY.get(sys.platform, "libedgetpu.so.1")
            kwargs["experimental_delegates"] = [mod.load_delegate(lib)]
        self.interpreter = mod.Interpreter(**kwargs)
        self.interpreter.allocate_tensors()
        inputs, outputs = self.interpreter.get_input_details(), self.interpreter.get_output_details()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ValueError(f"robot model must have one input and one output, has {len(inputs)} and {len(outputs)}")
        self._in, self._out = inputs[0], outputs[0]
        self.input_shape = tuple(int(d) for d in self._in["shape"])  # e.g. (1, H, W, C)
        self.input_dtype = np.dtype(self._in["dtype"])
        self.input_quantization = _quant(self._in)
        self.output_dtype = np.dtype(self._out["dtype"])
        self.output_quantization = _quant(self._out)
        self.message_size = int(np.prod(self._out["shape"]))
        if msg.kind(message).learned_codes:
            if self.message_size % msg.CODES:
                raise ValueError(f"a categorical robot model outputs Z x {msg.CODES} code logits, this one "
                                 f"{self.message_size} values")
            self.message_size //= msg.CODES
        self._direct = self.output_dtype == np.int8 and self.output_quantization == msg.TFLITE_QUANT
        self.pixel_scale = self._pixel_scale()

    def input_range(self) -> tuple[float, float] | None:
        """The float values the quantized input represents (None: a float input takes any value)."""
        scale, zero = self.input_quantization
        if self.input_dtype == np.float32 or scale <= 0:
            return None
        info = np.iinfo(self.input_dtype)
        return (info.min - zero) * scale, (info.max - zero) * scale

    def _pixel_scale(self) -> float:
        """What one uint8 pixel code is worth: the input's own 1/255 or 1/256 grid, else 1/255."""
        scale, zero = self.input_quantization
        grid_zero = {np.dtype(np.uint8): 0, np.dtype(np.int8): -128}.get(self.input_dtype)
        if scale > 0 and zero == grid_zero:
            n = round(1.0 / scale)
            if n in (255, 256) and abs(n * scale - 1.0) < 1e-6:
                return 1.0 / n
        return 1.0 / 255.0

    def _layout(self, frame: np.ndarray) -> np.ndarray:
        """Bring ``frame`` to the model's input shape (NHWC for images), accepting NCHW or NHWC."""
        want = self.input_shape
        x = np.asarray(frame)
        if x.ndim == len(want) - 1:
            x = x[None]
        if x.shape == want:
            return x
        if x.ndim == 4 and (x.shape[0], x.shape[2], x.shape[3], x.shape[1]) == want:
            return np.transpose(x, (0, 2, 3, 1))
        if x.ndim == 3 and (x.shape[0], x.shape[2], x.shape[1]) == want:
            return np.transpose(x, (0, 2, 1))
        if x.size == int(np.prod(want)) and len(want) == 4 and want[3] == 1 and x.squeeze().ndim == 2:
            return x.reshape(want)  # a single-channel image given as (H, W)
        raise ValueError(f"frame shape {np.asarray(frame).shape} does not fit the model input {want} (NHWC) "
                         f"or its channels-first form")

    def _quantize_input(self, x: np.ndarray) -> np.ndarray:
        """Float [0, 1] (or raw uint8 pixels) -> the model's input dtype with its scale and zero point."""
        if x.dtype == np.uint8:
            if self.input_dtype == np.uint8 and self.pixel_scale == self.input_quantization[0]:
                return x  # raw pixel codes are already the model's input
            x = x.astype(np.float32) * np.float32(self.pixel_scale)
        x = x.astype(np.float32, copy=False)
        if self.input_dtype == np.float32:
            return x
        scale, zero = self.input_quantization
        info = np.iinfo(self.input_dtype)
        return np.clip(np.rint(x / scale) + zero, info.min, info.max).astype(self.input_dtype)

    def input_tensor(self, frame: np.ndarray) -> np.ndarray:
        """What the model is fed for ``frame``: in its input layout and dtype (quantized with its scale and
        zero point)."""
        return self._quantize_input(self._layout(frame))

    def run(self, frame: np.ndarray) -> np.ndarray:
        """The raw output tensor (int8 message values, or float z for a float model)."""
        self.interpreter.set_tensor(self._in["index"], self.input_tensor(frame))
        self.interpreter.invoke()
        return self.interpreter.get_tensor(self._out["index"]).copy()

    def encode(self, frame: np.ndarray) -> bytes:
        """One frame -> ``message_size`` bytes (int8 z values, or code indices - 128) to send to the server."""
        out = self.run(frame)
        if msg.kind(self.message).learned_codes:  # argmax is the same on int8 logits as on their float values
            return msg.to_bytes(msg.CATEGORICAL.encode(out.reshape(1, -1)))
        if self._direct:
            return msg.to_bytes(out)
        if self.output_dtype != np.float32:  # some other quantization: back to float, onto the message grid
            scale, zero = self.output_quantization
            out = (out.astype(np.float32) - zero) * scale
        return msg.to_bytes(msg.scalar_bytes(out))

    def encode_block(self, frames: np.ndarray, table: np.ndarray) -> bytes:
        """A batch of frames (N >= 1, ...) -> one entropy-coded block of their messages under ``table``."""
        return msg.code_block(self.encode_many(frames), table)

    def encode_many(self, frames: np.ndarray) -> np.ndarray:
        """A batch of frames (N, ...) -> int8 messages (N, message_size), one invoke per frame."""
        return np.stack([msg.from_bytes(self.encode(f)) for f in frames]) if len(frames) else \
            np.zeros((0, self.message_size), np.int8)


def read_prior(path: str | os.PathLike | bytes, z: int | None = None) -> np.ndarray:
    """The prior table of ``prior.json`` (a path, or its bytes already verified by the caller); ValueError if
    it is not one (for ``z`` bytes)."""
    import json

    if isinstance(path, bytes):
        data = path
    else:
        with open(path, "rb") as f:
            data = f.read()
    try:
        record = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"prior table is not JSON: {e}") from None
    return msg.prior_from_json(record, z)


class ServerDecoder:
    """Runs the exported server ONNX model on received message bytes (onnxruntime, CPU)."""

    def __init__(self, onnx_path: str | os.PathLike | bytes, *, providers: list[str] | None = None,
                 threads: int | None = None):
        import onnxruntime as ort  # the server side only; robots never import it

        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads is not None:  # a server sharing its cores with the link's own threads
            opts.intra_op_num_threads = max(1, int(threads))
            opts.inter_op_num_threads = 1
        model = onnx_path if isinstance(onnx_path, bytes) else os.fspath(onnx_path)
        self.session = ort.InferenceSession(model, opts,
                                            providers=providers or ["CPUExecutionProvider"])
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.message_size = int(inp.shape[-1])

    def decode_many(self, messages: np.ndarray) -> np.ndarray:
        """int8 messages (N, Z) -> task outputs (N, ...)."""
        q = np.ascontiguousarray(messages, dtype=np.int8).reshape(-1, self.message_size)
        return self.session.run(None, {self.input_name: q})[0]

    def decode_block(self, block: bytes, n: int, table: np.ndarray) -> np.ndarray:
        """One entropy-coded block of ``n`` messages -> their task outputs (n, ...)."""
        return self.decode_many(msg.decode_block(block, n, table))

    def decode(self, message: bytes) -> np.ndarray:
        """One message (Z bytes) -> its task output (e.g. class logits), without a batch axis."""
        if len(message) != self.message_size:
            raise ValueError(f"message has {len(message)} bytes, the server model expects {self.message_size}")
        return self.decode_many(msg.from_bytes(message, self.message_size))[0]
