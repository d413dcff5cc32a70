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

Entropy-coded payloads (``PAYLOADS``): ``int8`` sends the Z bytes as they are; ``entropy`` codes a block
of N messages as one range-coded stream (``code_block``/``decode_block``, the ``constriction`` library,
32-bit words) under a **prior table**: per byte position an integer frequency for each of the 256 byte
values, each >= 1 (any byte stays codable) and summing to ``PRIOR_TOTAL``.  The table is fitted on the
training split's messages and shipped in the export (``prior.json``), so robot and server code with the
very same integers.  A block's words are written big-endian with up to 3 zero bytes of the last word
dropped (the decoder pads them back): the range coder's final word is mostly zeros, and a block of one
message then costs 1-2 bytes rather than 4.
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
PAYLOADS = ("int8", "entropy")  # on the wire: the Z bytes as they are, or a range-coded block of messages
PRIOR_BITS = 16
PRIOR_TOTAL = 1 << PRIOR_BITS  # each byte position's frequencies sum to this
PRIOR_FORMAT = "tasknet-prior/1"
# "auto" sends categorical bytes up to this Z and scalar bytes above it.  Measured on MNIST (issue 18): with
# scalar bytes at Z = 3 a codec can map a whole class into a region of the 3-D grid the decoder renders as
# another class (task-aware: 1,053 validation 1s decoded as 4s, 86.8%); categorical bytes at Z = 3 reached
# 97.9% (task-aware) and 98.1% (tasknet) with no restart.
AUTO_CATEGORICAL_MAX_Z = 3


def check_kind(message: str) -> str:
    """``message`` itself when it is a known kind; else ValueError naming the valid ones."""
    if message not in MESSAGES:
        raise ValueError(f"unknown message kind {message!r}; valid: {', '.join(MESSAGES)}")
    return message


def resolve_kind(message: str, z: int | None, variational: bool = False) -> str:
    """The message kind a codec with Z bytes is built with, for a ``--message`` choice (``auto`` or a kind).

    "auto": categorical up to ``AUTO_CATEGORICAL_MAX_Z``, where a few scalar bytes must lay every class
    out along a line or in a small grid and err between neighbours; scalar above (Z outputs instead of
    Z x 256).  A variational codec (the task-agnostic VAE) always sends scalars: its KL term is defined on
    a continuous code."""
    if variational:
        return "scalar"
    if message == "auto":
        return "categorical" if z is not None and z <= AUTO_CATEGORICAL_MAX_Z else "scalar"
    return check_kind(message)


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


def prior_table(counts: np.ndarray) -> np.ndarray:
    """Non-negative weights [Z, 256] (e.g. a histogram of sent bytes) -> the integer prior table [Z, 256]:
    every entry >= 1 and each row summing to ``PRIOR_TOTAL``, shares of the rest by largest remainder
    (deterministic; an all-zero row becomes uniform)."""
    import numpy as np

    w = np.asarray(counts, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != CODES or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"prior weights must be finite, >= 0 and of shape [Z, {CODES}], got {w.shape}")
    free = PRIOR_TOTAL - CODES
    rows = []
    for row in w:
        total = row.sum()
        share = row / total * free if total > 0 else np.full(CODES, free / CODES)
        base = np.floor(share).astype(np.int64)
        extra = free - int(base.sum())
        order = np.argsort(-(share - base), kind="stable")[:extra]
        base[order] += 1
        rows.append(base + 1)
    return np.stack(rows)


def check_prior(table: object, z: int | None = None) -> np.ndarray:
    """``table`` as an int64 array [Z, 256] when it is a valid prior table (for ``z`` bytes); else ValueError."""
    import numpy as np

    try:
        t = np.asarray(table, dtype=np.int64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError("prior table is not an integer array") from None
    if t.ndim != 2 or t.shape[1] != CODES or (z is not None and t.shape[0] != z):
        raise ValueError(f"prior table of shape {t.shape}, expected [{z if z is not None else 'Z'}, {CODES}]")
    if np.any(t < 1) or np.any(t.sum(axis=1) != PRIOR_TOTAL):
        raise ValueError(f"prior table rows must be >= 1 everywhere and sum to {PRIOR_TOTAL}")
    return t


def prior_to_json(table: np.ndarray, message: str) -> dict:
    """The ``prior.json`` record of an export."""
    t = check_prior(table)
    return {"format": PRIOR_FORMAT, "message": check_kind(message), "z": int(t.shape[0]), "total": PRIOR_TOTAL,
            "table": t.tolist()}


def prior_from_json(record: object, z: int | None = None) -> np.ndarray:
    """A ``prior.json`` record -> the table; ValueError naming what is wrong."""
    if not isinstance(record, dict) or record.get("format") != PRIOR_FORMAT:
        raise ValueError(f"not a {PRIOR_FORMAT} record")
    if record.get("total") != PRIOR_TOTAL:
        raise ValueError(f"prior total {record.get('total')!r}, this end codes with {PRIOR_TOTAL}")
    return check_prior(record.get("table"), z)


def message_bits(q: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Ideal code length in bits of each message [N, Z] under the table: the rate a perfect coder reaches."""
    import numpy as np

    t = check_prior(table)
    sym = np.asarray(q, dtype=np.int8).astype(np.int64) + 128
    if sym.ndim != 2 or sym.shape[1] != t.shape[0]:
        raise ValueError(f"messages of shape {sym.shape} for a prior of {t.shape[0]} bytes")
    p = t[np.arange(t.shape[0]), sym] / PRIOR_TOTAL
    return -np.log2(p).sum(axis=1)


def _models(table: np.ndarray) -> list:
    """One constriction categorical model per byte position, from the integer table (exact float64 ratios,
    so both ends build the same fixed-point model)."""
    import constriction  # the coder: numpy-only and torch-free, as the robot needs
    import numpy as np

    return [constriction.stream.model.Categorical(row.astype(np.float64) / PRIOR_TOTAL, perfect=False)
            for row in table]


def code_block(q: np.ndarray, table: np.ndarray) -> bytes:
    """int8 messages [N, Z] (N >= 1) -> one entropy-coded block: byte position by position, then message by
    message, range-coded under ``table``."""
    import constriction
    import numpy as np

    t = check_prior(table)
    sym = np.asarray(q, dtype=np.int8).astype(np.int32) + 128
    if sym.ndim != 2 or sym.shape[1] != t.shape[0] or len(sym) < 1:
        raise ValueError(f"messages of shape {sym.shape} for a prior of {t.shape[0]} bytes")
    enc = constriction.stream.queue.RangeEncoder()
    for j, model in enumerate(_models(t)):
        enc.encode(np.ascontiguousarray(sym[:, j]), model)
    data = np.asarray(enc.get_compressed(), dtype=np.uint32).astype(">u4").tobytes()
    cut = 0
    while cut < 3 and data[len(data) - 1 - cut] == 0:
        cut += 1
    return data[:len(data) - cut]


def decode_block(data: bytes, n: int, table: np.ndarray) -> np.ndarray:
    """One entropy-coded block of ``n`` messages -> int8 messages [n, Z]; ValueError if it cannot be one."""
    import constriction
    import numpy as np

    t = check_prior(table)
    if n < 1 or not data:
        raise ValueError(f"a block holds >= 1 messages in >= 1 bytes, not {n} in {len(data)}")
    padded = bytes(data) + b"\0" * (-len(data) % 4)
    words = np.frombuffer(padded, dtype=">u4").astype(np.uint32)
    dec = constriction.stream.queue.RangeDecoder(words)
    try:
        cols = [np.asarray(dec.decode(model, n), dtype=np.int64) for model in _models(t)]
    except (ValueError, RuntimeError, AssertionError) as e:
        raise ValueError(f"undecodable block: {e}") from None
    q = (np.stack(cols, axis=1) - 128).astype(np.int8)
    if code_block(q, t) != bytes(data):  # only the one encoding of these messages is accepted
        raise ValueError("block is not the coding of any messages (trailing or altered bytes)")
    return q
