"""The link's frame format, version 1: the bytes a robot puts on the wire and the bytes the server answers.

One definition for the robot (:mod:`tasknet_edge.link.robot`), the server
(:mod:`tasknet_edge.link.server`) and ``bench split``'s byte counts (``HEADER_BYTES``).  Standard
library and numpy only: a Coral robot imports it.  Payload bytes mean what :mod:`tasknet_edge.codec.message`
says; this module only frames them.

The transport (Zenoh) delivers each frame whole with its length, so a frame needs no length field of
its own, and the robot's identity is the key expression (``tasknet/<robot>/<epoch>/in``), which Zenoh
maps to a numeric id once per session.  What is left is 4 bytes::

    byte 0      VVBT CCCC   V: version (2 bits, = 1)  B: batch  T: tag  C: codec id bits 11..8
    byte 1      CCCC CCCC   codec id bits 7..0
    bytes 2-3   sequence number of the (first) message, mod 2**16, little-endian
    single (B = 0):  the payload is the rest of the frame (before the tag): any length 1..MAX_PAYLOAD
    batch  (B = 1):  byte 4 = count - 1 (2..256 messages, sequence numbers consecutive from bytes 2-3)
                     byte 5 = L: every payload is L bytes (1..255), or 0: each payload is preceded by
                     its length as an unsigned LEB128 varint (1..MAX_PAYLOAD)
                     or 0 then a 0 byte: a *block*, the rest is one payload that holds all count messages
                     (an entropy-coded block, :func:`tasknet_edge.codec.message.code_block`; 7 B of framing)
    tag (T = 1):     the last TAG_BYTES bytes: BLAKE2s keyed with :func:`mac_key` of the shared secret, over
                     the key expression and every byte before (so a frame cannot be replayed on another key)

Overhead per message: 4 B single (``HEADER_BYTES``); a batch of n fixed-length payloads 6/n B
(<= 1 B from n = 6); variable-length batches add each length's varint (1 B up to 127 B); a block of n
messages 7/n B.  A tag adds 8 B per frame.  Lower layers (Zenoh, TCP/IP, radio) are not counted here.

The codec id is 12 bits of a SHA-256 over the exported robot and server models' own SHA-256 hashes
(the export manifest; for entropy-coded payloads also over the prior table's, and never the same id as
the pair's int8 payloads), so a server refuses bytes made by another robot model or coded the other way
(a random other pair passes with probability 1/4096; a tag key per deployment closes that).  Sequence numbers are 16 bits on
the wire; each end widens them against its own counter (:func:`unwrap`), which is exact while fewer
than 32,768 messages are outstanding.  Results travel in the same format on ``.../out``: the payload of
a classifier's result is its class (uint16) and confidence (uint16, p * 65535), little-endian, else
the task output as float16 values.
"""

from __future__ import annotations

import hashlib
import struct
from typing import Any, NamedTuple

import numpy as np

VERSION = 1
HEADER_BYTES = 4  # per single-message frame
BATCH_HEADER_BYTES = 6  # per batch frame (header + count + length byte)
TAG_BYTES = 8
MAX_BATCH = 256
MAX_PAYLOAD = 4096
MAX_FRAME = BATCH_HEADER_BYTES + MAX_BATCH * (MAX_PAYLOAD + 2) + TAG_BYTES
CODEC_ID_BITS = 12
SEQ_MOD = 1 << 16
HEADER_LAYOUT = ("4 B: version (2 bits), batch and tag flags, 12-bit codec id, 16-bit sequence number; "
                 "batches add a count and a length byte (6 B per frame)")
_BATCH, _TAG = 0x20, 0x10
_HEAD = struct.Struct("<BBH")
_RESULT = struct.Struct("<HH")
RESULT_CLASS_BYTES = _RESULT.size


class FrameError(ValueError):
    """A frame that cannot be accepted; ``kind`` names why in one word (counted by the server)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class Frame(NamedTuple):
    """A parsed frame: codec id, the first message's 16-bit sequence number, the payloads in order
    (``block``: one payload that holds ``block`` messages)."""

    codec_id: int
    seq: int
    payloads: list[bytes]
    block: int = 0

    @property
    def count(self) -> int:
        """How many messages the frame carries."""
        return self.block or len(self.payloads)

    def seqs(self) -> list[int]:
        """The 16-bit sequence number of each message."""
        return [(self.seq + i) % SEQ_MOD for i in range(self.count)]


def codec_id(robot_sha256: str, server_sha256: str, prior_sha256: str | None = None) -> int:
    """The 12-bit id of a robot/server model pair, from the two models' SHA-256 hex digests.

    With ``prior_sha256`` (the SHA-256 of the export's ``prior.json``): the id of that pair sending
    entropy-coded payloads under that prior, never the pair's int8 id, so a server of one payload refuses
    the other's frames as ``codec`` (a single-message frame alone does not say which payload it carries)."""
    def cid(text: str) -> int:
        return int.from_bytes(hashlib.sha256(text.encode()).digest()[:2], "big") >> (16 - CODEC_ID_BITS)

    plain = cid(f"tasknet-link/{VERSION}\0{robot_sha256}\0{server_sha256}")
    if prior_sha256 is None:
        return plain
    coded = cid(f"tasknet-link/{VERSION}\0{robot_sha256}\0{server_sha256}\0entropy\0{prior_sha256}")
    return coded if coded != plain else (coded + 1) % (1 << CODEC_ID_BITS)


def mac_key(secret: bytes) -> bytes:
    """The 32-byte BLAKE2s key for a shared secret of any length (what ``tag_key`` arguments take)."""
    return hashlib.blake2s(secret, digest_size=32, person=b"tasknet1").digest()


def _tag(key: bytes, key_expr: str, body: bytes) -> bytes:
    return hashlib.blake2s(key_expr.encode() + b"\0" + body, key=key, digest_size=TAG_BYTES).digest()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def encode(codec: int, seq: int, payloads: list[bytes], *, tag_key: bytes | None = None,
           key_expr: str = "") -> bytes:
    """One frame carrying ``payloads`` (1..MAX_BATCH) with consecutive sequence numbers from ``seq``."""
    n = len(payloads)
    if not 1 <= n <= MAX_BATCH:
        raise ValueError(f"a frame carries 1..{MAX_BATCH} messages, not {n}")
    if not 0 <= codec < 1 << CODEC_ID_BITS:
        raise ValueError(f"codec id {codec} does not fit {CODEC_ID_BITS} bits")
    flags = (_BATCH if n > 1 else 0) | (_TAG if tag_key else 0)
    head = _HEAD.pack((VERSION << 6) | flags | (codec >> 8), codec & 0xFF, seq & 0xFFFF)
    if n == 1:  # the common case, kept short: a robot sends one of these per camera frame
        if not 1 <= len(payloads[0]) <= MAX_PAYLOAD:
            raise ValueError(f"payloads must be 1..{MAX_PAYLOAD} bytes")
        body = head + payloads[0]
        return body + _tag(tag_key, key_expr, body) if tag_key else body
    lengths = {len(p) for p in payloads}
    if min(lengths) < 1 or max(lengths) > MAX_PAYLOAD:
        raise ValueError(f"payloads must be 1..{MAX_PAYLOAD} bytes")
    if len(lengths) == 1 and (size := lengths.pop()) <= 255:
        body = head + bytes((n - 1, size)) + b"".join(payloads)
    else:
        body = head + bytes((n - 1, 0)) + b"".join(_varint(len(p)) + p for p in payloads)
    return body + _tag(tag_key, key_expr, body) if tag_key else body


def encode_block(codec: int, seq: int, count: int, block: bytes, *, tag_key: bytes | None = None,
                 key_expr: str = "") -> bytes:
    """One frame carrying ``count`` (1..MAX_BATCH) messages with consecutive sequence numbers from ``seq`` as
    one payload ``block`` (a single-message frame when ``count`` is 1)."""
    if not 1 <= count <= MAX_BATCH:
        raise ValueError(f"a frame carries 1..{MAX_BATCH} messages, not {count}")
    if count == 1:
        return encode(codec, seq, [block], tag_key=tag_key, key_expr=key_expr)
    if not 1 <= len(block) <= MAX_BATCH * MAX_PAYLOAD:
        raise ValueError(f"a block must be 1..{MAX_BATCH * MAX_PAYLOAD} bytes")
    if not 0 <= codec < 1 << CODEC_ID_BITS:
        raise ValueError(f"codec id {codec} does not fit {CODEC_ID_BITS} bits")
    head = _HEAD.pack((VERSION << 6) | _BATCH | (_TAG if tag_key else 0) | (codec >> 8), codec & 0xFF, seq & 0xFFFF)
    body = head + bytes((count - 1, 0, 0)) + block
    return body + _tag(tag_key, key_expr, body) if tag_key else body


def decode(data: bytes, *, codec: int | None = None, tag_key: bytes | None = None, key_expr: str = "") -> Frame:
    """Parse and check one frame; any defect raises :class:`FrameError` (nothing is half-accepted).

    ``codec`` given: a frame of another codec is refused.  ``tag_key`` given: only tagged frames whose
    tag verifies over ``key_expr`` pass.
    """
    cid, data = _checked_head(data, codec, tag_key, key_expr)
    seq = data[2] | (data[3] << 8)
    if not data[0] & _BATCH:
        if len(data) - HEADER_BYTES > MAX_PAYLOAD:
            raise FrameError("oversized", f"payload of {len(data) - HEADER_BYTES} B exceeds {MAX_PAYLOAD} B")
        return Frame(cid, seq, [data[HEADER_BYTES:]])
    return _batch(cid, seq, data)


def _checked_head(data: bytes, codec: int | None, tag_key: bytes | None, key_expr: str) -> tuple[int, bytes]:
    """The frame's codec id and its bytes without the tag, once size, version, codec and tag are checked."""
    if len(data) > MAX_FRAME:
        raise FrameError("oversized", f"frame of {len(data)} B exceeds {MAX_FRAME} B")
    if len(data) < HEADER_BYTES + 1:
        raise FrameError("truncated", f"frame of {len(data)} B is shorter than a header and one byte")
    b0 = data[0]
    if b0 >> 6 != VERSION:
        raise FrameError("version", f"frame version {b0 >> 6}, this end speaks {VERSION}")
    cid = ((b0 & 0x0F) << 8) | data[1]
    if codec is not None and cid != codec:
        raise FrameError("codec", f"codec id {cid:03x}, this server decodes {codec:03x}")
    tagged = bool(b0 & _TAG)
    if tag_key is not None and not tagged:
        raise FrameError("auth", "untagged frame where a tag is required")
    if not tagged:
        return cid, data
    if len(data) < HEADER_BYTES + 1 + TAG_BYTES:
        raise FrameError("truncated", "tagged frame too short for its tag")
    body = data[:-TAG_BYTES]
    if tag_key is not None and _tag(tag_key, key_expr, body) != data[-TAG_BYTES:]:
        raise FrameError("auth", "tag does not verify")
    return cid, body


def _batch(cid: int, seq: int, data: bytes) -> Frame:
    """A batch frame: n payloads of one size, one block for all n, or n payloads each after its length."""
    if len(data) < BATCH_HEADER_BYTES + 1:
        raise FrameError("truncated", "batch frame shorter than its header")
    n, size = data[4] + 1, data[5]
    if n < 2:
        raise FrameError("length", "batch frame of one message")
    rest = data[BATCH_HEADER_BYTES:]
    if size:
        if len(rest) != n * size:
            raise FrameError("truncated" if len(rest) < n * size else "length",
                             f"batch of {n} x {size} B has {len(rest)} B of payload")
        return Frame(cid, seq, [rest[i * size:(i + 1) * size] for i in range(n)])
    if rest[:1] == b"\0":  # a block: one payload for all n messages
        if len(rest) < 2:
            raise FrameError("truncated", "block frame has no payload")
        return Frame(cid, seq, [rest[1:]], n)
    payloads, pos = [], 0
    for _ in range(n):
        length, pos = _read_length(rest, pos)
        if pos + length > len(rest):
            raise FrameError("truncated", f"payload of {length} B runs past the frame's end")
        payloads.append(rest[pos:pos + length])
        pos += length
    if pos != len(rest):
        raise FrameError("length", f"{len(rest) - pos} B after the last payload")
    return Frame(cid, seq, payloads)


def _read_length(rest: bytes, pos: int) -> tuple[int, int]:
    """The varint payload length at ``pos`` (1..MAX_PAYLOAD) and the position after it."""
    length, shift = 0, 0
    while True:
        if pos >= len(rest) or shift > 14:
            raise FrameError("truncated" if pos >= len(rest) else "oversized", "bad payload length field")
        b = rest[pos]
        pos += 1
        length |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            break
    if not 1 <= length <= MAX_PAYLOAD:
        raise FrameError("oversized" if length else "length", f"payload length {length} out of 1..{MAX_PAYLOAD}")
    return length, pos


def overhead_bytes(n: int, payload_bytes: int, *, tag: bool = False, block: bool = False) -> int:
    """Bytes of framing for ``n`` messages of ``payload_bytes`` each sent in one frame (``block``: as one
    payload of n messages)."""
    if block and n > 1:
        head = BATCH_HEADER_BYTES + 1
    elif n == 1:
        head = HEADER_BYTES
    elif payload_bytes <= 255:
        head = BATCH_HEADER_BYTES
    else:
        head = BATCH_HEADER_BYTES + n * len(_varint(payload_bytes))
    return head + (TAG_BYTES if tag else 0)


def unwrap(seq16: int, reference: int) -> int:
    """The full sequence number nearest ``reference`` whose low 16 bits are ``seq16``."""
    d = (seq16 - reference) % SEQ_MOD
    return reference + d - SEQ_MOD if d >= SEQ_MOD // 2 else reference + d


def runs(seqs: list[int]) -> list[tuple[int, int]]:
    """Split full sequence numbers (in the given order) into (start index, length) runs of consecutive
    values, each at most MAX_BATCH long: the pieces one frame each can carry."""
    out: list[tuple[int, int]] = []
    start = 0
    for i in range(1, len(seqs) + 1):
        if i == len(seqs) or seqs[i] != seqs[i - 1] + 1 or i - start == MAX_BATCH:
            out.append((start, i - start))
            start = i
    return out


def class_results(outputs: np.ndarray) -> list[bytes]:
    """Classifier logits [N, K] -> result payloads: argmax class and softmax confidence (uint16 each)."""
    x = np.asarray(outputs, dtype=np.float64).reshape(len(outputs), -1)
    e = np.exp(x - x.max(axis=1, keepdims=True))
    p = e / e.sum(axis=1, keepdims=True)
    cls = p.argmax(axis=1)
    conf = np.rint(p[np.arange(len(p)), cls] * 65535).astype(np.int64)
    return [_RESULT.pack(int(c), int(q)) for c, q in zip(cls, conf, strict=True)]


def value_results(outputs: np.ndarray) -> list[bytes]:
    """Any other task output [N, ...] -> result payloads of float16 values."""
    x = np.asarray(outputs, dtype=np.float16).reshape(len(outputs), -1)
    return [row.tobytes() for row in x]


def read_class_result(payload: bytes) -> tuple[int, float]:
    """A classifier's result payload -> (class, confidence in [0, 1])."""
    if len(payload) != RESULT_CLASS_BYTES:
        raise FrameError("length", f"class result of {len(payload)} B, expected {RESULT_CLASS_BYTES}")
    cls, conf = _RESULT.unpack(payload)
    return cls, conf / 65535.0


# ---------------------------------------------------------------------------------- planning payloads
#
# A planning robot (mpnet2d) sends its obstacle message once, then asks for proposed waypoints; each is
# the payload of an ordinary frame (header, codec id, sequence number, tag as above).  Byte 0 of a
# planning payload is PPPP KKKK, P: the planning format's version (= 1), K: the kind:
#   OBSTACLE (1): then the Z bytes of the robot's int8 message; answered by b"\x11" once stored
#   STEPS (2):    then n - 1 (1 byte, n in 1..MAX_PLAN_PAIRS) and n x (current x, y, goal x, y) float32
#                 little-endian; answered by kind 2, n - 1, and n x (next x, y) float32
# Coordinates are finite and within +-PLAN_BOUND; anything else is refused as a FrameError.

PLAN_VERSION = 1
PLAN_OBSTACLE, PLAN_STEPS = 1, 2
MAX_PLAN_PAIRS = 255  # 2 + 16 x 255 bytes: one payload of at most MAX_PAYLOAD
PLAN_BOUND = 1e4  # workspace units; a real workspace is +-20
PLAN_ACK = bytes(((PLAN_VERSION << 4) | PLAN_OBSTACLE,))


def plan_obstacle(message: bytes) -> bytes:
    """The payload carrying a robot's obstacle message (its Z int8 bytes)."""
    if not 1 <= len(message) <= MAX_PAYLOAD - 1:
        raise ValueError(f"an obstacle message is 1..{MAX_PAYLOAD - 1} bytes, not {len(message)}")
    return PLAN_ACK + bytes(message)


def _plan_points(kind: int, values: np.ndarray, width: int) -> bytes:
    x = np.asarray(values, dtype=np.float64).reshape(-1, width)
    if not 1 <= len(x) <= MAX_PLAN_PAIRS:
        raise ValueError(f"a planning payload carries 1..{MAX_PLAN_PAIRS} points, not {len(x)}")
    if not np.isfinite(x).all() or np.abs(x).max() > PLAN_BOUND:
        raise ValueError(f"planning coordinates must be finite and within +-{PLAN_BOUND:g}")
    return bytes(((PLAN_VERSION << 4) | kind, len(x) - 1)) + x.astype("<f4").tobytes()


def plan_steps(current: np.ndarray, goal: np.ndarray) -> bytes:
    """The payload asking for the next waypoint from each ``current`` (n, 2) towards its ``goal`` (n, 2)."""
    return _plan_points(PLAN_STEPS, np.concatenate([np.reshape(current, (-1, 2)), np.reshape(goal, (-1, 2))], 1), 4)


def plan_answer(waypoints: np.ndarray) -> bytes:
    """The server's answer to a STEPS payload: the proposed next waypoints (n, 2)."""
    return _plan_points(PLAN_STEPS, waypoints, 2)


def _read_points(payload: bytes, width: int) -> np.ndarray:
    if len(payload) < 2:
        raise FrameError("truncated", "planning payload without its count")
    n = payload[1] + 1
    if len(payload) != 2 + 4 * width * n:
        raise FrameError("truncated" if len(payload) < 2 + 4 * width * n else "length",
                         f"{n} planning points take {2 + 4 * width * n} B, the payload has {len(payload)} B")
    x = np.frombuffer(payload, dtype="<f4", offset=2).astype(np.float64).reshape(n, width)
    if not np.isfinite(x).all() or np.abs(x).max() > PLAN_BOUND:
        raise FrameError("value", f"planning coordinates must be finite and within +-{PLAN_BOUND:g}")
    return x


def read_plan(payload: bytes, z: int) -> tuple[int, Any]:
    """A robot's planning payload -> (PLAN_OBSTACLE, message bytes) or (PLAN_STEPS, (current, goal)), each
    (n, 2); a message of other than ``z`` bytes, an unknown version or kind, a bad count or length, or a
    coordinate that is not finite or beyond PLAN_BOUND raises :class:`FrameError`."""
    if not payload:
        raise FrameError("truncated", "empty planning payload")
    version, kind = payload[0] >> 4, payload[0] & 0x0F
    if version != PLAN_VERSION:
        raise FrameError("version", f"planning format version {version}, this end speaks {PLAN_VERSION}")
    if kind == PLAN_OBSTACLE:
        if len(payload) - 1 != z:
            raise FrameError("length", f"obstacle message of {len(payload) - 1} B, this codec sends {z} B")
        return kind, payload[1:]
    if kind == PLAN_STEPS:
        x = _read_points(payload, 4)
        return kind, (x[:, :2], x[:, 2:])
    raise FrameError("kind", f"planning payload kind {kind}; valid: {PLAN_OBSTACLE} (obstacle), {PLAN_STEPS} (steps)")


def read_plan_answer(payload: bytes) -> np.ndarray:
    """The server's STEPS answer -> the next waypoints (n, 2); a defect raises :class:`FrameError`."""
    if not payload or payload[0] != (PLAN_VERSION << 4) | PLAN_STEPS:
        raise FrameError("kind", "not a planning answer of this version")
    return _read_points(payload, 2)
