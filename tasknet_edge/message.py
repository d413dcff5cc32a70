"""The message format: what the robot's bytes mean.  One definition for training, export, the robot
runtime, the server and ``bench split``.

This module needs numpy only (never torch), because the robot runtime imports it on a Coral board; numpy
is imported inside the functions so that the CLI can read the constants at start-up for free.
The torch side of the same format (straight-through rounding for training) lives in
:mod:`tasknet_edge.codec` and takes every constant from here.

A message is Z bytes, each an int8 value q in [-128, 127] of one of two kinds (``MESSAGES``):

- ``scalar``: z = q / ``SCALE`` with z = tanh(u) on the encoder side.  1/128 with zero point 0 is the
  fixed output quantization TFLite gives an int8 TANH, so an exported robot model's int8 output tensor
  *is* the message, byte for byte, with no calibration of its own (``TFLITE_QUANT``).
- ``categorical``: the byte names one of ``CODES`` learned codes, code index q + 128.  The encoder gives
  ``CODES`` logits per byte; the robot sends the argmax; the decoder's first layer is the code book, so
  the decoder's input is the one-hot code (``decoder_inputs`` values).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

SCALE = 128.0  # scalar bytes: z = q / 128, q in [-128, 127]
TFLITE_QUANT = (1.0 / SCALE, 0)  # (scale, zero point) of an int8 TANH output in TFLite
QMIN, QMAX = -128, 127
CODES = 256  # codes per categorical byte: byte q names code q + 128
MESSAGES = ("scalar", "categorical")


def check_kind(message: str) -> str:
    """``message`` itself when it is a known kind; else ValueError naming the valid ones."""
    if message not in MESSAGES:
        raise ValueError(f"unknown message kind {message!r}; valid: {', '.join(MESSAGES)}")
    return message


def decoder_inputs(z: int, message: str = "scalar") -> int:
    """Width of the decoder's input for Z message bytes (one-hot codes for categorical bytes)."""
    return z * CODES if check_kind(message) == "categorical" else z


def encoder_outputs(z: int, message: str = "scalar") -> int:
    """Width of the robot encoder's output for Z message bytes (code logits for categorical bytes)."""
    return decoder_inputs(z, message)


def scalar_bytes(z: np.ndarray) -> np.ndarray:
    """Float z in [-1, 1] -> int8 values on the message grid (round half to even, as ``torch.round``)."""
    import numpy as np

    q = np.clip(np.rint(np.asarray(z, dtype=np.float32) * SCALE), QMIN, QMAX)
    return q.astype(np.int8)


def categorical_bytes(logits: np.ndarray) -> np.ndarray:
    """Code logits [N, Z * CODES] (any dtype: the argmax of int8 logits is that of their float values)
    -> int8 code bytes [N, Z]."""
    import numpy as np

    a = np.asarray(logits)
    return (a.reshape(a.shape[0], -1, CODES).argmax(-1) - 128).astype(np.int8)


def encode(out: np.ndarray, message: str = "scalar") -> np.ndarray:
    """The robot encoder's output [N, ...] -> int8 message bytes [N, Z]."""
    import numpy as np

    if check_kind(message) == "categorical":
        return categorical_bytes(out)
    a = np.asarray(out)
    return scalar_bytes(a.reshape(a.shape[0], -1))


def decode(q: np.ndarray, message: str = "scalar") -> np.ndarray:
    """Received int8 bytes [N, Z] -> the decoder's float input: z (scalar), or one-hot codes [N, Z * CODES]."""
    import numpy as np

    q = np.asarray(q, dtype=np.int8)
    if check_kind(message) == "categorical":
        onehot = (q.astype(np.int64)[..., None] + 128 == np.arange(CODES)).astype(np.float32)
        return onehot.reshape(q.shape[0], -1)
    return q.astype(np.float32) / np.float32(SCALE)


def to_bytes(q: np.ndarray) -> bytes:
    """int8 message values -> the bytes on the wire (one byte per value, in order)."""
    import numpy as np

    return np.ascontiguousarray(q, dtype=np.int8).tobytes()


def from_bytes(data: bytes, z: int | None = None) -> np.ndarray:
    """Bytes on the wire -> int8 values [N, Z] (``z`` given) or [len] (not)."""
    import numpy as np

    q = np.frombuffer(data, dtype=np.int8)
    if z is None:
        return q
    if z < 1 or len(q) % z:
        raise ValueError(f"{len(q)} bytes are not a whole number of {z}-byte messages")
    return q.reshape(-1, z)
