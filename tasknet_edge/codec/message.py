"""The message format: what the robot's bytes mean.  One definition for training, export, the robot
runtime, the server and ``bench split``.

The robot runtime imports this module on a Coral board, so it needs numpy only, and the CLI reads its
constants at start-up, so numpy is imported where it is used; the message kinds' torch side (training,
export) imports torch inside the methods that use it.  The straight-through training of
the codec itself lives in :mod:`tasknet_edge.codec.codec` and takes every constant from here.

A message is Z bytes, each an int8 value q in [-128, 127] of one of two kinds (``KINDS``, classes
:class:`ScalarBytes` and :class:`CategoricalBytes`):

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
PAYLOADS = ("int8", "entropy")  # on the wire: the Z bytes as they are, or a range-coded block of messages
PRIOR_BITS = 16
PRIOR_TOTAL = 1 << PRIOR_BITS  # each byte position's frequencies sum to this
PRIOR_FORMAT = "tasknet-prior/1"
# "auto" sends categorical bytes up to this Z: a few scalar bytes must lay every class out along a line or
# in a small grid and err between neighbours (the MNIST sweep's rows measure it).
AUTO_CATEGORICAL_MAX_Z = 3


class MessageKind:
    """One kind of message byte: what the robot's int8 values mean, and everything that depends on it --
    the encoder's output width, the bytes sent, the decoder's input, the prior's view of a batch.  The numpy
    side runs on the robot; the torch side (training, export) imports torch when it is used."""

    name: str = ""
    learned_codes: bool = False  # each byte names one of CODES learned codes (the decoder's code book)
    continuous: bool = True  # a VAE's KL term is defined on it
    label: str = ""  # what tables and plots call these bytes

    def __repr__(self) -> str:
        return f"<message kind {self.name}>"

    def encoder_outputs(self, z: int) -> int:
        """Width of the robot encoder's output (and of the decoder's input) for Z bytes."""
        return z

    # numpy: the robot runtime and the server
    def encode(self, out: np.ndarray) -> np.ndarray:
        """The robot encoder's output [N, ...] -> int8 message bytes [N, Z]."""
        raise NotImplementedError

    def decode(self, q: np.ndarray) -> np.ndarray:
        """Received int8 bytes [N, Z] -> the decoder's float input."""
        raise NotImplementedError

    # torch: training and export
    def head(self, u):
        """The encoder's deterministic output from its last layer ``u``."""
        raise NotImplementedError

    def to_message(self, out):
        """The int8 bytes [N, Z] (a torch tensor) sent for the robot's output."""
        raise NotImplementedError

    def from_message(self, q):
        """Received int8 bytes [N, Z] (torch) -> the decoder's input."""
        raise NotImplementedError

    def histogram(self, z_sent, z: int):
        """Share of each of the 256 byte values per position [Z, 256] in a batch of decoder inputs."""
        raise NotImplementedError

    def bits(self, z_sent, nll):
        """Code length [N] of each message (decoder inputs ``z_sent``) under per-value costs ``nll`` [Z, 256],
        differentiable in the encoder's output."""
        raise NotImplementedError


class ScalarBytes(MessageKind):
    """z = q / ``SCALE``, z = tanh(u) on the encoder side: an exported int8 TANH's output *is* the message."""

    name, continuous, label = "scalar", True, "int8"

    def encode(self, out: np.ndarray) -> np.ndarray:
        import numpy as np

        a = np.asarray(out)
        return scalar_bytes(a.reshape(a.shape[0], -1))

    def decode(self, q: np.ndarray) -> np.ndarray:
        import numpy as np

        return np.asarray(q, dtype=np.int8).astype(np.float32) / np.float32(SCALE)

    def head(self, u):
        import torch

        return torch.tanh(u)

    def to_message(self, out):
        import torch

        return torch.clamp(torch.round(out * SCALE), QMIN, QMAX).to(torch.int8)

    def from_message(self, q):
        import torch

        return q.to(torch.float32) / SCALE

    def histogram(self, z_sent, z: int):
        import torch

        sym = (torch.clamp(torch.round(z_sent.detach() * SCALE), QMIN, QMAX) - QMIN).long()
        return torch.nn.functional.one_hot(sym, CODES).float().sum(0) / z_sent.shape[0]

    def bits(self, z_sent, nll):
        # a discretised density: -log p interpolated between the two grid points around 128 z, so the
        # gradient points to the cheaper neighbour
        import torch

        n, z = z_sent.shape[0], nll.shape[0]
        v = torch.clamp(z_sent.float() * SCALE, QMIN, QMAX) - QMIN  # [N, Z] in [0, 255]
        lo = torch.clamp(torch.floor(v.detach()), 0, CODES - 2).long()
        w = v - lo
        rows = torch.arange(z, device=v.device).expand(n, z)
        return ((1 - w) * nll[rows, lo] + w * nll[rows, lo + 1]).sum(1)


class CategoricalBytes(MessageKind):
    """The byte names one of ``CODES`` learned codes, code index q + 128: the encoder gives ``CODES`` logits
    per byte, the robot sends the argmax, the decoder reads the one-hot code (its first layer is the book)."""

    name, learned_codes, continuous, label = "categorical", True, False, "categorical"

    def encoder_outputs(self, z: int) -> int:
        return z * CODES

    def encode(self, out: np.ndarray) -> np.ndarray:
        return categorical_bytes(out)

    def decode(self, q: np.ndarray) -> np.ndarray:
        import numpy as np

        q = np.asarray(q, dtype=np.int8)
        onehot = (q.astype(np.int64)[..., None] + 128 == np.arange(CODES)).astype(np.float32)
        return onehot.reshape(q.shape[0], -1)

    def head(self, u):
        return u  # the code logits; the argmax is the byte

    def to_message(self, out):
        import torch

        return (out.reshape(out.shape[0], -1, CODES).argmax(-1) - 128).to(torch.int8)

    def from_message(self, q):
        import torch

        codes = torch.arange(CODES, dtype=torch.int64, device=q.device)
        onehot = (q.to(torch.int64).unsqueeze(-1) + 128 == codes).to(torch.float32)
        return onehot.reshape(q.shape[0], -1)

    def histogram(self, z_sent, z: int):
        n = z_sent.shape[0]
        return z_sent.detach().view(n, z, CODES).sum(0) / n

    def bits(self, z_sent, nll):
        # through the straight-through one-hot: the softmax's gradient moves probability to cheaper codes
        n, z = z_sent.shape[0], nll.shape[0]
        return (z_sent.float().view(n, z, CODES) * nll).sum((1, 2))


SCALAR, CATEGORICAL = ScalarBytes(), CategoricalBytes()
KINDS: dict[str, MessageKind] = {k.name: k for k in (SCALAR, CATEGORICAL)}
MESSAGES = tuple(KINDS)


def kind(message: str | MessageKind) -> MessageKind:
    """The message kind named ``message`` (a kind passes through); ValueError naming the valid ones."""
    if isinstance(message, MessageKind):
        return message
    if message not in KINDS:
        raise ValueError(f"unknown message kind {message!r}; valid: {', '.join(MESSAGES)}")
    return KINDS[message]


def check_kind(message: str) -> str:
    """``message`` itself when it is a known kind; else ValueError naming the valid ones."""
    return kind(message).name


def resolve_kind(message: str, z: int | None, variational: bool = False) -> str:
    """The message kind a codec with Z bytes is built with, for a ``--message`` choice (``auto`` or a kind).

    "auto": categorical up to ``AUTO_CATEGORICAL_MAX_Z``, scalar above (Z outputs instead of Z x 256).  A
    variational codec (the task-agnostic VAE) always sends scalars: its KL term is defined on a continuous
    code."""
    if variational:
        return SCALAR.name
    if message == "auto":
        return (CATEGORICAL if z is not None and z <= AUTO_CATEGORICAL_MAX_Z else SCALAR).name
    return check_kind(message)


def decoder_inputs(z: int, message: str = "scalar") -> int:
    """Width of the decoder's input for Z message bytes (one-hot codes for categorical bytes)."""
    return kind(message).encoder_outputs(z)


def encoder_outputs(z: int, message: str = "scalar") -> int:
    """Width of the robot encoder's output for Z message bytes (code logits for categorical bytes)."""
    return kind(message).encoder_outputs(z)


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
    return kind(message).encode(out)


def decode(q: np.ndarray, message: str = "scalar") -> np.ndarray:
    """Received int8 bytes [N, Z] -> the decoder's float input: z (scalar), or one-hot codes [N, Z * CODES]."""
    return kind(message).decode(q)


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
