"""Emulated Edge TPU compiler check: judge a ``.tflite`` file the way ``edgetpu_compiler`` 16.0 would.

Why it exists: the real compiler ships only from Coral's apt repository, which these machines cannot reach,
yet every ``--target edgetpu`` export needs a verdict (which operations map, where the graph is cut, whether
the parameters fit on-chip).  This module reads the FlatBuffer itself -- no TensorFlow, so it runs anywhere --
applies the public rules gathered in ``shared/notes/edgetpu.md``, and labels its output as an emulation with
the rule-set version.  When a real ``edgetpu_compiler`` is on PATH it runs that as well and reports both
verdicts side by side.

Files come from strangers, so the reader trusts nothing: every read goes through :class:`_Buf` and
:class:`_Table`, which bounds-check each offset and length against the file, every index (operator code,
tensor, buffer) is range-checked, and the total number of vector elements read is capped by the file size.
A truncated, oversized or fuzzed file therefore ends in :class:`InvalidModelError` (a ``UserError``), never
in another exception, a hang, or a read outside the file.

Library use (the export calls this)::

    report = check_model("robot.tflite", on_chip_budget_bytes=6 * 1024 * 1024)
    report.exit_code, report.to_log(), report.to_dict()
"""

from __future__ import annotations

import functools
import math
import os
import re
import shutil
import stat
import struct
import subprocess
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tasknet_edge.export.edgetpu_facts import DEFAULT_ON_CHIP_BUDGET_BYTES, EMULATED_COMPILER_VERSION, MIB

from tasknet_edge.artifacts import write_json, write_text
from tasknet_edge.errors import UserError

RULE_SET = f"tasknet-edgetpu-emu 1.0 (Edge TPU Compiler {EMULATED_COMPILER_VERSION}, TFLite 2.5.0 op versions)"
KIB = 1024
ON_CHIP_SRAM_BYTES = 8 * MIB  # coral.ai: 8 MB on-chip SRAM shared by cached parameters and activations
MAX_FILE_BYTES = 2**31 - 1  # a FlatBuffer cannot address more; compiler 16 predates external buffers
SCHEMA_VERSION = 3  # TFLITE_SCHEMA_VERSION; the interpreter refuses any other
REAL_COMPILER_TIMEOUT_S = 300.0
MAX_TABLES = 1_000_000  # tables read per file: far above any real model, low enough to answer in seconds

# --- statuses, spelled exactly as in real edgetpu_compiler logs ------------------------------------------
MAPPED = "Mapped to Edge TPU"
SUBGRAPH = "More than one subgraph is not supported"
UNSPECIFIED = "Operation is otherwise supported, but not mapped due to some unspecified limitation"
DATA_TYPE = "Operation is working on an unsupported data type"
NOT_SUPPORTED = "Operation not supported"
VERSION = "Operation version not supported"  # not emitted: no public per-op limits below the parse limit
RANK = "Tensor has unsupported rank (up to 3 innermost dimensions mapped)"

LIMITATIONS = (
    "It decides from the file alone: full-integer or not, operation and operation-version support, static "
    "shapes, the rank rule, the documented per-operation constraints, the single cut at the first unsupported "
    "operation, and parameter bytes against a budget.",
    "It cannot promise that the real compiler maps the same operations: the compiler has undisclosed size and "
    "precision limits (large RESHAPEs, RESIZE precision, TRANSPOSE, very large activations).",
    "It cannot promise the exact on-chip/off-chip split: the compiler re-lays parameters out, and the room it "
    "offers varies by model (6.9-7.9 MiB in most real logs, 1.1-1.9 MiB in some).",
    "It gives no latency; run the model on a real Edge TPU for that.",
)

# --- op versions the last compiler can parse ---------------------------------------------------------------
# edgetpu_compiler 16.0.384591198 embeds a TF ~2.5 TFLite.  Its BuiltinOpResolver refuses any newer op version
# with "Didn't find op for builtin opcode 'X' version 'N'" and the compiler then prints "Invalid model" /
# "Model could not be parsed" (google-coral/edgetpu #631: CONV_2D v6 from TF 2.9; libedgetpu #71: EXP v2;
# #845: TRANSPOSE_CONV v4; #879: QUANTIZE v3).  Each maximum below is the highest version that
# tensorflow/lite/tools/versioning/runtime_version.cc maps to a minimum runtime <= "2.5.0" (so the version
# shipped in the TF 2.5.0 kernels/register.cc AddBuiltin calls); the comment names the first version it
# refuses and the runtime that introduced it.  Ops absent here did not exist in TF 2.5's resolver.
# Entries are (min_version, max_version).
_TF25_OP_VERSIONS: dict[str, tuple[int, int]] = {
    "ABS": (1, 3),  # v4: 2.6.0
    "ADD": (1, 3),  # v4: 2.6.0
    "ADD_N": (1, 1),
    "ARG_MAX": (1, 2),  # v3: 2.9.0
    "ARG_MIN": (1, 2),  # v3: 2.9.0
    "AVERAGE_POOL_2D": (1, 3),
    "BATCH_MATMUL": (1, 4),  # v4: 2.5.0
    "BATCH_TO_SPACE_ND": (1, 3),
    "BIDIRECTIONAL_SEQUENCE_LSTM": (1, 3),
    "BIDIRECTIONAL_SEQUENCE_RNN": (1, 3),
    "BROADCAST_TO": (2, 3),  # v1 was rolled back; register.cc registers 2..3
    "CALL_ONCE": (1, 1),
    "CAST": (1, 1),  # v2: 2.7.0
    "CEIL": (1, 1),
    "COMPLEX_ABS": (1, 1),
    "CONCATENATION": (1, 3),
    "CONV_2D": (1, 5),  # v5: 2.4.0; v6: 2.9.0 (#631)
    "CONV_3D": (1, 1),
    "COS": (1, 1),
    "CUMSUM": (1, 1),
    "DENSIFY": (1, 1),
    "DEPTH_TO_SPACE": (1, 2),  # v2: 2.5.0
    "DEPTHWISE_CONV_2D": (1, 6),  # v6: 2.3.0; v7 later
    "DEQUANTIZE": (1, 4),  # v5: 2.7.0
    "DIV": (1, 2),
    "ELU": (1, 1),
    "EMBEDDING_LOOKUP": (1, 3),
    "EMBEDDING_LOOKUP_SPARSE": (1, 1),
    "EQUAL": (1, 3),
    "EXP": (1, 1),  # v2 later (libedgetpu #71)
    "EXPAND_DIMS": (1, 1),
    "FAKE_QUANT": (1, 2),
    "FILL": (1, 3),  # v3: 2.5.0
    "FLOOR": (1, 1),
    "FLOOR_DIV": (1, 2),
    "FLOOR_MOD": (1, 1),
    "FULLY_CONNECTED": (1, 9),  # v9: 2.3.0; v10+ later
    "GATHER": (1, 5),  # v5: 2.5.0
    "GATHER_ND": (1, 3),  # v3: 2.5.0
    "GREATER": (1, 2),
    "GREATER_EQUAL": (1, 2),
    "HARD_SWISH": (1, 1),
    "HASHTABLE": (1, 1),
    "HASHTABLE_FIND": (1, 1),
    "HASHTABLE_IMPORT": (1, 1),
    "HASHTABLE_LOOKUP": (1, 1),
    "HASHTABLE_SIZE": (1, 1),
    "IF": (1, 1),
    "IMAG": (1, 1),
    "L2_NORMALIZATION": (1, 2),
    "L2_POOL_2D": (1, 1),
    "LEAKY_RELU": (1, 2),
    "LESS": (1, 2),
    "LESS_EQUAL": (1, 2),
    "LOCAL_RESPONSE_NORMALIZATION": (1, 1),
    "LOG": (1, 1),
    "LOG_SOFTMAX": (1, 2),
    "LOGICAL_AND": (1, 1),
    "LOGICAL_NOT": (1, 1),
    "LOGICAL_OR": (1, 1),
    "LOGISTIC": (1, 3),
    "LSH_PROJECTION": (1, 1),
    "LSTM": (1, 4),
    "MATRIX_DIAG": (1, 1),
    "MATRIX_SET_DIAG": (1, 1),
    "MAX_POOL_2D": (1, 3),
    "MAXIMUM": (1, 4),
    "MEAN": (1, 3),
    "MINIMUM": (1, 4),
    "MIRROR_PAD": (1, 2),
    "MUL": (1, 4),  # v5: 2.6.0
    "NEG": (1, 1),
    "NON_MAX_SUPPRESSION_V4": (1, 1),
    "NON_MAX_SUPPRESSION_V5": (1, 1),
    "NOT_EQUAL": (1, 3),
    "ONE_HOT": (1, 1),
    "PACK": (1, 3),
    "PAD": (1, 3),  # v4: 2.6.0
    "PADV2": (1, 3),  # v4: 2.6.0
    "POW": (1, 1),
    "PRELU": (1, 1),
    "QUANTIZE": (1, 2),  # v3: 2.7.0 (#879)
    "RANGE": (1, 1),
    "RANK": (1, 1),
    "REAL": (1, 1),
    "REDUCE_ANY": (1, 1),
    "REDUCE_MAX": (1, 3),  # v3: 2.5.0
    "REDUCE_MIN": (1, 3),  # v3: 2.5.0
    "REDUCE_PROD": (1, 1),  # v2: 2.6.0
    "RELU": (1, 3),  # v3: 2.5.0
    "RELU6": (1, 3),  # v3: 2.5.0
    "RELU_N1_TO_1": (1, 1),
    "RESHAPE": (1, 1),
    "RESIZE_BILINEAR": (1, 4),  # v4: 2.5.0
    "RESIZE_NEAREST_NEIGHBOR": (1, 4),
    "REVERSE_SEQUENCE": (1, 1),
    "REVERSE_V2": (1, 3),
    "RFFT2D": (1, 1),
    "RNN": (1, 3),
    "ROUND": (1, 1),
    "RSQRT": (1, 2),  # v2: 2.5.0
    "SCATTER_ND": (1, 1),
    "SEGMENT_SUM": (1, 1),
    "SELECT": (1, 2),
    "SELECT_V2": (1, 1),
    "SHAPE": (1, 1),
    "SIN": (1, 1),
    "SKIP_GRAM": (1, 1),
    "SLICE": (1, 5),  # v5: 2.5.0
    "SOFTMAX": (1, 3),
    "SPACE_TO_BATCH_ND": (1, 3),
    "SPACE_TO_DEPTH": (1, 2),
    "SPARSE_TO_DENSE": (1, 3),
    "SPLIT": (1, 4),
    "SPLIT_V": (1, 2),
    "SQRT": (1, 1),
    "SQUARE": (1, 1),
    "SQUARED_DIFFERENCE": (1, 2),  # v2: 2.5.0
    "SQUEEZE": (1, 2),  # v2: 2.5.0
    "STRIDED_SLICE": (1, 5),  # v5: 2.5.0; v6: 2.6.0
    "SUB": (1, 5),
    "SUM": (1, 2),
    "SVDF": (1, 4),
    "TANH": (1, 3),
    "TILE": (1, 2),  # v3: 2.8.0
    "TOPK_V2": (1, 2),
    "TRANSPOSE": (1, 5),  # v5: 2.4.0
    "TRANSPOSE_CONV": (1, 3),  # v4 later (#845)
    "UNIDIRECTIONAL_SEQUENCE_LSTM": (1, 3),
    "UNIDIRECTIONAL_SEQUENCE_RNN": (1, 3),
    "UNIQUE": (1, 1),
    "UNPACK": (1, 4),
    "WHERE": (1, 1),  # v2: 2.8.0
    "WHILE": (1, 1),
    "ZEROS_LIKE": (1, 1),
}

# --- what the Edge TPU maps (Coral's supported-operations table, mirrored in edgetpu.md) ------------------
_SUPPORTED = frozenset({
    "ADD", "SUB", "MUL", "MAXIMUM", "MINIMUM", "LOGISTIC", "TANH", "RELU", "RELU6", "RELU_N1_TO_1",
    "L2_NORMALIZATION", "SLICE", "SPACE_TO_DEPTH", "AVERAGE_POOL_2D", "MAX_POOL_2D", "CONCATENATION",
    "CONV_2D", "DEPTHWISE_CONV_2D", "FULLY_CONNECTED", "MEAN", "SUM", "REDUCE_MAX", "REDUCE_MIN", "PAD",
    "PACK", "SPLIT", "PRELU", "LSTM", "UNIDIRECTIONAL_SEQUENCE_LSTM", "RESHAPE", "RESIZE_BILINEAR",
    "RESIZE_NEAREST_NEIGHBOR", "SOFTMAX", "SQUEEZE", "STRIDED_SLICE", "EXPAND_DIMS", "QUANTIZE",
    "TRANSPOSE_CONV", "RSQRT", "SQUARED_DIFFERENCE", "TRANSPOSE",
})

# What to change, for operations that cut the graph.
_GENERIC_HINT = ("replace it with supported operations, or move it past the robot/server cut so the server "
                 "runs it (supported list: g.co/coral/model-reqs)")
_HINTS: dict[str, str] = {
    "HARD_SWISH": "use RELU/RELU6 or LOGISTIC+MUL (swish) instead of hard-swish",
    "LEAKY_RELU": "use RELU/RELU6, or PRELU with a 1-D alpha, instead of leaky ReLU",
    "ELU": "use RELU/RELU6 or LOGISTIC+MUL instead of ELU",
    "GELU": "use RELU/RELU6 or LOGISTIC+MUL instead of GELU",
    "EXP": "avoid EXP on the robot side: use LOGISTIC/TANH, or move it past the cut",
    "GATHER": "index with SLICE/STRIDED_SLICE using constant bounds, or move the lookup past the cut",
    "GATHER_ND": "index with SLICE/STRIDED_SLICE using constant bounds, or move the lookup past the cut",
    "DEQUANTIZE": "keep the graph int8 end to end (full-integer quantization, int8/uint8 inference_input_type "
                  "and inference_output_type); no float island inside the model",
    "DIV": "multiply by a constant reciprocal (MUL) instead of dividing",
    "SPLIT_V": "use SPLIT into equal parts, or SLICE/STRIDED_SLICE",
    "PADV2": "use PAD (zero padding)",
    "MIRROR_PAD": "use PAD (zero padding)",
    "BATCH_MATMUL": "use FULLY_CONNECTED with constant weights, or a 1x1 CONV_2D",
    "CAST": "keep tensors int8 end to end; remove the cast",
    "SQRT": "use RSQRT (and MUL) instead of SQRT",
    "FLOOR_MOD": "move it past the cut; the Edge TPU has no modulo",
    "REVERSE_V2": "reverse the data on the host or past the cut",
    "DEPTH_TO_SPACE": "use TRANSPOSE_CONV or RESIZE_NEAREST_NEIGHBOR for upsampling",
    "BIDIRECTIONAL_SEQUENCE_LSTM": "use a unidirectional LSTM",
    "SHAPE": "give the model a fixed batch size (e.g. Input(batch_size=1)) so shapes fold to constants",
    "CUSTOM": "custom operations never run on the Edge TPU; replace it with builtin supported operations",
}

# Inputs that hold shapes, axes or indices: they must be constant (static shapes) and are not parameters.
_SHAPE_INPUTS: dict[str, tuple[int, ...]] = {
    "RESHAPE": (1,), "PAD": (1,), "MEAN": (1,), "SUM": (1,), "REDUCE_MAX": (1,), "REDUCE_MIN": (1,),
    "SLICE": (1, 2), "STRIDED_SLICE": (1, 2, 3), "RESIZE_BILINEAR": (1,), "RESIZE_NEAREST_NEIGHBOR": (1,),
    "TRANSPOSE": (1,), "SPLIT": (0,), "EXPAND_DIMS": (1,), "TRANSPOSE_CONV": (0,),
}
# Weights and biases must be constant: the Edge TPU caches them, it cannot take them as activations.
_WEIGHT_INPUTS: dict[str, tuple[int, ...]] = {
    "CONV_2D": (1, 2), "DEPTHWISE_CONV_2D": (1, 2), "FULLY_CONNECTED": (1, 2), "TRANSPOSE_CONV": (1, 3),
    "PRELU": (1,),
}
_BIAS_INPUT = {"CONV_2D": 2, "DEPTHWISE_CONV_2D": 2, "FULLY_CONNECTED": 2, "TRANSPOSE_CONV": 3}
_LSTM_OPS = frozenset({"LSTM", "UNIDIRECTIONAL_SEQUENCE_LSTM"})

# TensorType codes (tflite.TensorType) and their byte sizes.
_FLOAT32, _FLOAT16, _INT32, _UINT8, _INT64, _INT16, _INT8, _FLOAT64 = 0, 1, 2, 3, 4, 7, 9, 10
_EIGHT_BIT = frozenset({_INT8, _UINT8})
_FLOATS = frozenset({_FLOAT32, _FLOAT16, _FLOAT64, 18})  # 18 = BFLOAT16
_ITEMSIZE = {0: 4, 1: 2, 2: 4, 3: 1, 4: 8, 6: 1, 7: 2, 8: 8, 9: 1, 10: 8, 11: 16, 12: 8, 15: 4, 16: 2, 18: 2}
_ACTIVATION_NAMES = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6", 4: "TANH", 5: "SIGN_BIT"}

# BuiltinOptions union codes (tflite.BuiltinOptions) and the schema.fbs field slots read below.
_OPT_CONV2D, _OPT_DEPTHWISE, _OPT_POOL2D, _OPT_FC, _OPT_CONCAT = 1, 2, 5, 8, 10
_OPT_SQUEEZE, _OPT_STRIDED_SLICE, _OPT_PACK = 30, 32, 59


class InvalidModelError(UserError):
    """The bytes are not a TFLite model the compiler could even load (truncated, corrupt, wrong format)."""


class _Malformed(Exception):
    """Internal: a FlatBuffer offset, length or index that does not fit the file."""


_U8, _I8 = struct.Struct("<B"), struct.Struct("<b")
_U16, _I32, _U32 = struct.Struct("<H"), struct.Struct("<i"), struct.Struct("<I")
_U64 = struct.Struct("<Q")


class _Buf:
    """Bounds-checked reads from the file; also caps the total vector elements read (no quadratic blow-up)."""

    __slots__ = ("data", "n", "budget", "tables_left")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.n = len(data)
        self.budget = self.n + 65536  # vector elements; a real model reads far fewer than it has bytes
        self.tables_left = MAX_TABLES

    def need(self, pos: int, size: int) -> None:
        if pos < 0 or size < 0 or pos + size > self.n:
            raise _Malformed(f"offset {pos} (+{size} bytes) lies outside the {self.n}-byte file")

    def get(self, fmt: struct.Struct, pos: int) -> int:
        self.need(pos, fmt.size)
        return fmt.unpack_from(self.data, pos)[0]

    def charge(self, count: int) -> None:
        self.budget -= count
        if self.budget < 0:
            raise _Malformed("its vectors reference far more data than the file holds (overlapping offsets)")


class _Table:
    """One FlatBuffer table whose vtable and inline fields were checked to lie inside the file."""

    __slots__ = ("buf", "pos", "vt", "vt_len", "obj_len")

    def __init__(self, buf: _Buf, pos: int) -> None:
        buf.tables_left -= 1
        if buf.tables_left < 0:
            raise _Malformed(f"it holds more than {MAX_TABLES} tables")
        self.buf, self.pos = buf, pos
        self.vt = pos - buf.get(_I32, pos)
        self.vt_len = buf.get(_U16, self.vt)
        self.obj_len = buf.get(_U16, self.vt + 2)
        if self.vt_len < 4 or self.vt_len % 2 or self.obj_len < 4:
            raise _Malformed(f"table at {pos} has an impossible vtable ({self.vt_len}, {self.obj_len})")
        buf.need(self.vt, self.vt_len)
        buf.need(pos, self.obj_len)

    def _field(self, slot: int, width: int) -> int | None:
        vo = 4 + 2 * slot
        if vo + 2 > self.vt_len:
            return None
        off = self.buf.get(_U16, self.vt + vo)
        if off == 0:
            return None
        if off + width > self.obj_len:
            raise _Malformed(f"field {slot} of the table at {self.pos} runs past the table")
        return self.pos + off

    def scalar(self, slot: int, fmt: struct.Struct, default: int) -> int:
        p = self._field(slot, fmt.size)
        return default if p is None else self.buf.get(fmt, p)

    def _target(self, slot: int) -> int | None:
        p = self._field(slot, 4)
        return None if p is None else p + self.buf.get(_U32, p)

    def vector(self, slot: int, elem_size: int) -> tuple[int, int] | None:
        """(start, length) of a vector field, with all its elements inside the file."""
        t = self._target(slot)
        if t is None:
            return None
        length = self.buf.get(_U32, t)
        self.buf.need(t + 4, length * elem_size)
        return t + 4, length

    def ints(self, slot: int, dtype: str = "<i4") -> tuple[int, ...] | None:
        v = self.vector(slot, np.dtype(dtype).itemsize)
        if v is None:
            return None
        start, length = v
        self.buf.charge(length)
        return tuple(np.frombuffer(self.buf.data, dtype=dtype, count=length, offset=start).tolist())

    def table(self, slot: int) -> _Table | None:
        t = self._target(slot)
        return None if t is None else _Table(self.buf, t)

    def tables(self, slot: int) -> list[_Table]:
        v = self.vector(slot, 4)
        if v is None:
            return []
        start, length = v
        self.buf.charge(length)
        return [_Table(self.buf, p + self.buf.get(_U32, p)) for p in range(start, start + 4 * length, 4)]

    def string(self, slot: int, limit: int = 200) -> str | None:
        v = self.vector(slot, 1)
        if v is None:
            return None
        start, length = v
        length = min(length, limit)
        self.buf.charge(length)
        return self.buf.data[start:start + length].decode("utf-8", "replace")


@dataclass(frozen=True)
class _Tensor:
    index: int
    name: str
    type: int
    shape: tuple[int, ...]
    signature: tuple[int, ...] | None
    buffer: int
    zero_point: int | None
    is_variable: bool


@dataclass(frozen=True)
class _BufferInfo:
    start: int  # where the bytes lie in the file
    size: int


@dataclass(frozen=True)
class _Op:
    index: int
    code: int
    name: str
    version: int
    custom: str | None
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    options_type: int
    options: _Table | None


@dataclass
class _Model:
    buf: _Buf
    schema_version: int
    opcodes: list[tuple[int, str, int, str | None]]  # (builtin code, name, version, custom code)
    tensors: list[_Tensor]
    buffers: list[_BufferInfo]
    ops: list[_Op]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    subgraphs: int

    def const(self, t: int) -> bool:
        """A tensor is constant when its buffer holds data (buffer 0 is the empty sentinel)."""
        b = self.tensors[t].buffer
        return b > 0 and self.buffers[b].size > 0

    def const_bytes(self, t: int) -> memoryview:
        info = self.buffers[self.tensors[t].buffer]
        return memoryview(self.buf.data)[info.start:info.start + info.size]

    def const_ints(self, t: int, limit: int = 1 << 16) -> list[int] | None:
        """The values of a small constant int32/int64 tensor (axes, shapes, paddings), else None."""
        if t < 0 or not self.const(t):
            return None
        tensor = self.tensors[t]
        dtype = {_INT32: "<i4", _INT64: "<i8"}.get(tensor.type)
        if dtype is None:
            return None
        raw = self.const_bytes(t)
        count = len(raw) // np.dtype(dtype).itemsize
        if count > limit:
            return None
        return np.frombuffer(raw, dtype=dtype, count=count).tolist()


@functools.lru_cache(maxsize=1)
def _op_names() -> dict[int, str]:
    from tflite.BuiltinOperator import BuiltinOperator

    return {v: k for k, v in vars(BuiltinOperator).items() if not k.startswith("_") and isinstance(v, int)}


@functools.lru_cache(maxsize=64)
def _type_name(code: int) -> str:
    from tflite.TensorType import TensorType

    names = {v: k for k, v in vars(TensorType).items() if not k.startswith("_") and isinstance(v, int)}
    return names.get(code, f"type {code}")


def _parse(data: bytes, name: str) -> _Model:
    """Read the parts of the FlatBuffer the check needs, validating every offset and index on the way."""
    if len(data) < 8:
        raise InvalidModelError(f"{name} is not a TFLite model: only {len(data)} bytes")
    if data[4:8] != b"TFL3":
        raise InvalidModelError(f"{name} is not a TFLite model: FlatBuffer identifier {bytes(data[4:8])!r}, "
                                "expected b'TFL3'")
    buf = _Buf(data)
    try:
        return _parse_tables(buf)
    except _Malformed as e:
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None
    except (struct.error, ValueError, OverflowError, IndexError) as e:  # belt and braces
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None


def _parse_tables(buf: _Buf) -> _Model:
    names = _op_names()
    root = _Table(buf, buf.get(_U32, 0))
    schema_version = root.scalar(0, _U32, 0)
    opcodes = []
    for oc in root.tables(1):
        code = max(oc.scalar(0, _I8, 0), oc.scalar(3, _I32, 0))  # TFLite's GetBuiltinCode()
        opcodes.append((code, names.get(code, f"BUILTIN_{code}"), oc.scalar(2, _I32, 1), oc.string(1)))
    buffers = []
    for b in root.tables(4):
        vec = b.vector(0, 1)
        start, size = vec if vec is not None else (0, 0)
        offset, ext_size = b.scalar(1, _U64, 0), b.scalar(2, _U64, 0)
        if size == 0 and offset > 1:  # data stored after the FlatBuffer (models > 2 GB)
            buf.need(offset, ext_size)
            start, size = offset, ext_size
        buffers.append(_BufferInfo(start, size))
    subgraphs = root.tables(2)
    if not subgraphs:
        raise _Malformed("it has no subgraph")
    sg = subgraphs[0]
    tensors = []
    for i, t in enumerate(sg.tables(0)):
        shape = t.ints(0) or ()
        if any(d < 0 for d in shape):
            raise _Malformed(f"tensor {i} has a negative dimension {list(shape)}")
        b = t.scalar(2, _U32, 0)
        if b >= max(len(buffers), 1):
            raise _Malformed(f"tensor {i} refers to buffer {b} of {len(buffers)}")
        q = t.table(4)
        zps = q.ints(3, "<i8") if q is not None else None
        tensors.append(_Tensor(i, t.string(3) or f"tensor_{i}", t.scalar(1, _I8, 0), shape, t.ints(7), b,
                               zps[0] if zps else None, bool(t.scalar(5, _U8, 0))))
    if not buffers:
        buffers.append(_BufferInfo(0, 0))

    def check_indices(what: str, idx: Iterable[int], allow_optional: bool) -> tuple[int, ...]:
        idx = tuple(idx)
        for j in idx:
            if not (-1 if allow_optional else 0) <= j < len(tensors):
                raise _Malformed(f"{what} refers to tensor {j} of {len(tensors)}")
        return idx

    ops = []
    for i, o in enumerate(sg.tables(3)):
        oi = o.scalar(0, _U32, 0)
        if oi >= len(opcodes):
            raise _Malformed(f"operator {i} uses operator code {oi} of {len(opcodes)}")
        code, op_name, version, custom = opcodes[oi]
        ops.append(_Op(i, code, op_name, version, custom,
                       check_indices(f"operator {i}", o.ints(1) or (), True),
                       check_indices(f"operator {i}", o.ints(2) or (), False),
                       o.scalar(3, _U8, 0), o.table(4)))
    return _Model(buf, schema_version, opcodes, tensors, buffers, ops,
                  check_indices("the subgraph inputs", sg.ints(1) or (), False),
                  check_indices("the subgraph outputs", sg.ints(2) or (), False), len(subgraphs))


# --- report ----------------------------------------------------------------------------------------------


def format_size(nbytes: float) -> str:
    """Sizes the way edgetpu_compiler prints them: MiB / KiB / B with two decimals."""
    if nbytes >= MIB:
        return f"{nbytes / MIB:.2f}MiB"
    if nbytes >= KIB:
        return f"{nbytes / KIB:.2f}KiB"
    return f"{nbytes:.2f}B"


@dataclass(frozen=True)
class OpResult:
    """The emulated verdict for one operation, in execution order."""

    index: int
    op: str
    version: int
    status: str
    reason: str = ""
    hint: str = ""
    output: str = ""

    @property
    def on_edgetpu(self) -> bool:
        return self.status == MAPPED

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "op": self.op, "version": self.version, "status": self.status,
                "on_edgetpu": self.on_edgetpu, "reason": self.reason, "hint": self.hint, "output": self.output}


def operator_table(rows: Iterable[tuple[str, str]]) -> list[dict[str, Any]]:
    """Group (op, status) pairs into the compiler's Operator/Count/Status rows, in order of first appearance."""
    counts: dict[tuple[str, str], int] = {}
    for key in rows:
        counts[key] = counts.get(key, 0) + 1
    return [{"op": op, "count": n, "status": status} for (op, status), n in counts.items()]


def _table_lines(rows: list[dict[str, Any]]) -> list[str]:
    lines = [f"{'Operator':<31}{'Count':<11}Status", ""]
    lines += [f"{r['op']:<31}{r['count']!s:<11}{r['status']}" for r in rows]
    return lines


@dataclass
class CheckReport:
    """Everything the emulated compiler decided about one model; ``to_dict`` is the JSON the export reads."""

    model_name: str
    model_path: str | None
    input_size_bytes: int
    on_chip_budget_bytes: int
    model_ops: int = 0
    ops: list[OpResult] = field(default_factory=list)
    fatal: str | None = None
    fatal_details: list[str] = field(default_factory=list)
    fatal_log: list[str] = field(default_factory=list)
    param_bytes: int = 0
    on_chip_param_bytes: int = 0
    off_chip_param_bytes: int = 0
    model_param_bytes: int = 0
    largest_activation_bytes: int = 0
    cut_index: int | None = None
    changes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    elapsed_ms: float = 0.0
    real_compiler: dict[str, Any] | None = None
    rule_set: str = RULE_SET

    # counts -----------------------------------------------------------------------------------------------
    @property
    def ops_total(self) -> int:
        """Operations in the main subgraph (a rejected model has no per-operation verdicts, so none map)."""
        return self.model_ops

    @property
    def ops_on_edgetpu(self) -> int:
        return sum(r.on_edgetpu for r in self.ops)

    @property
    def ops_on_cpu(self) -> int:
        return self.ops_total - self.ops_on_edgetpu

    @property
    def edgetpu_subgraphs(self) -> int:
        return 1 if self.ops_on_edgetpu else 0

    @property
    def on_chip_remaining_bytes(self) -> int:
        return max(self.on_chip_budget_bytes - self.on_chip_param_bytes, 0)

    @property
    def operators(self) -> list[dict[str, Any]]:
        return operator_table((r.op, r.status) for r in self.ops)

    @property
    def cut(self) -> OpResult | None:
        return None if self.cut_index is None else self.ops[self.cut_index]

    # verdicts ---------------------------------------------------------------------------------------------
    @property
    def emulated_exit_code(self) -> int:
        """2: the compiler would reject the model; 1: some ops run on the CPU or parameters stream; 0: all fit."""
        if self.fatal is not None:
            return 2
        return 1 if self.ops_on_cpu or self.off_chip_param_bytes else 0

    @property
    def emulated_verdict(self) -> str:
        return {0: "mapped", 1: "partial", 2: "rejected"}[self.emulated_exit_code]

    @property
    def exit_code(self) -> int:
        """The real compiler's verdict when one ran and could be read, else the emulation's."""
        real = self.real_compiler
        if real and real.get("exit_code") is not None:
            return int(real["exit_code"])
        return self.emulated_exit_code

    @property
    def verdict(self) -> str:
        return {0: "mapped", 1: "partial", 2: "rejected"}[self.exit_code]

    def summary(self) -> str:
        """One line that says what the verdict means."""
        if self.fatal is not None:
            return f"rejected: {self.fatal}"
        parts = []
        if self.ops_on_cpu:
            parts.append(f"{self.ops_on_cpu} of {self.ops_total} operations run on the CPU")
        else:
            parts.append(f"all {self.ops_total} operations map to the Edge TPU")
        if self.off_chip_param_bytes:
            parts.append(f"{format_size(self.off_chip_param_bytes)} of parameters stream from host memory "
                         f"(budget {format_size(self.on_chip_budget_bytes)})")
        else:
            parts.append(f"the parameters ({format_size(self.param_bytes)}) fit the "
                         f"{format_size(self.on_chip_budget_bytes)} on-chip budget")
        return f"{self.emulated_verdict}: " + "; ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        cut = self.cut
        return {
            "emulated": True,
            "rule_set": self.rule_set,
            "emulated_compiler_version": EMULATED_COMPILER_VERSION,
            "model": self.model_name,
            "model_path": self.model_path,
            "input_size_bytes": self.input_size_bytes,
            "verdict": self.verdict,
            "exit_code": self.exit_code,
            "emulated_verdict": self.emulated_verdict,
            "emulated_exit_code": self.emulated_exit_code,
            "summary": self.summary(),
            "fatal": self.fatal,
            "fatal_details": list(self.fatal_details),
            "ops_total": self.ops_total,
            "ops_on_edgetpu": self.ops_on_edgetpu,
            "ops_on_cpu": self.ops_on_cpu,
            "edgetpu_subgraphs": self.edgetpu_subgraphs,
            "param_bytes": self.param_bytes,
            "on_chip_param_bytes": self.on_chip_param_bytes,
            "off_chip_param_bytes": self.off_chip_param_bytes,
            "on_chip_budget_bytes": self.on_chip_budget_bytes,
            "on_chip_remaining_bytes": self.on_chip_remaining_bytes,
            "model_param_bytes": self.model_param_bytes,
            "largest_activation_bytes": self.largest_activation_bytes,
            "operators": self.operators,
            "cut": None if cut is None else cut.to_dict(),
            "changes": list(self.changes),
            "warnings": list(self.warnings),
            "ops": [r.to_dict() for r in self.ops],
            "limitations": list(LIMITATIONS),
            "elapsed_ms": round(self.elapsed_ms, 3),
            "real_compiler": self.real_compiler,
        }

    def log_name(self) -> str:
        return f"{Path(self.model_name).stem}_edgetpu_check.log"

    def to_log(self) -> str:
        """The report in the layout of ``edgetpu_compiler -s``, headed and footed as an emulation."""
        lines = [
            f"EMULATION -- not edgetpu_compiler output. Rule set: {self.rule_set}.",
            f"Edge TPU Compiler version {EMULATED_COMPILER_VERSION} (emulated)",
        ]
        if self.fatal is not None:
            lines += self.fatal_log or [f"Invalid model: {self.model_name}", self.fatal]
        else:
            lines += [
                "",
                f"Model analysed successfully in {self.elapsed_ms:.0f} ms (emulation: nothing was compiled).",
                "",
                f"Input model: {self.model_name}",
                f"Input size: {format_size(self.input_size_bytes)}",
                "Output model: none (the emulation writes no compiled model)",
                f"On-chip memory used for caching model parameters: {format_size(self.on_chip_param_bytes)}",
                "On-chip memory remaining for caching model parameters: "
                f"{format_size(self.on_chip_remaining_bytes)}",
                "Off-chip memory used for streaming uncached model parameters: "
                f"{format_size(self.off_chip_param_bytes)}",
                f"Number of Edge TPU subgraphs: {self.edgetpu_subgraphs}",
                f"Total number of operations: {self.ops_total}",
                f"Operation log: {self.log_name()}",
                "",
            ]
            if self.ops_on_cpu:
                lines += [
                    "Model successfully compiled but not all operations are supported by the Edge TPU. A "
                    "percentage of the model will instead run on the CPU, which is slower. If possible, "
                    "consider updating your model to use only operations supported by the Edge TPU. For "
                    "details, visit g.co/coral/model-reqs.",
                ]
            lines += [
                f"Number of operations that will run on Edge TPU: {self.ops_on_edgetpu}",
                f"Number of operations that will run on CPU: {self.ops_on_cpu}",
                "",
                *_table_lines(self.operators),
            ]
        lines += ["", f"Verdict (emulated): {self.summary()} -> exit code {self.emulated_exit_code}"]
        for extra in self.fatal_details[1:]:
            lines.append(f"  also: {extra}")
        cut = self.cut
        if cut is not None:
            after = self.ops_total - cut.index - 1
            where = f" (output '{cut.output}')" if cut.output else ""
            lines.append(
                f"Graph cut: the Edge TPU subgraph stops at operation #{cut.index} {cut.op} v{cut.version}"
                f"{where}: {cut.status}: {cut.reason}. It and the {after} operation(s) after it run on the CPU.")
        if self.changes:
            lines.append("What to change:")
            lines += [f"  - {c}" for c in self.changes]
        if self.warnings:
            lines.append("Warnings:")
            lines += [f"  - {w}" for w in self.warnings]
        lines += ["", *self._real_lines(), "", "What this emulation cannot promise:"]
        lines += [f"  - {x}" for x in LIMITATIONS]
        return "\n".join(lines) + "\n"

    def _real_lines(self) -> list[str]:
        real = self.real_compiler
        if real is None:
            return ["Real edgetpu_compiler: not on PATH, so only the emulation ran."]
        if real.get("error"):
            return [f"Real edgetpu_compiler ({real.get('path')}): {real['error']}"]

        def cell(v: Any) -> str:
            return "-" if v is None else str(v)

        def size(v: Any) -> str:
            return "-" if v is None else format_size(v)

        rows = [
            ("verdict", f"{self.emulated_verdict} ({self.emulated_exit_code})",
             f"{real.get('verdict')} ({cell(real.get('exit_code'))})"),
            ("fatal", cell(self.fatal), cell(real.get("fatal"))),
            ("operations", str(self.ops_total), cell(real.get("ops_total"))),
            ("on Edge TPU", str(self.ops_on_edgetpu), cell(real.get("ops_on_edgetpu"))),
            ("on CPU", str(self.ops_on_cpu), cell(real.get("ops_on_cpu"))),
            ("on-chip parameters", format_size(self.on_chip_param_bytes), size(real.get("on_chip_param_bytes"))),
            ("off-chip parameters", format_size(self.off_chip_param_bytes),
             size(real.get("off_chip_param_bytes"))),
        ]
        head = f"real {real.get('version') or '?'}"
        lines = [f"Side by side with the real edgetpu_compiler ({real.get('path')}):",
                 f"  {'':<22}{'emulated':<28}{head}"]
        lines += [f"  {k:<22}{a:<28}{b}" for k, a, b in rows]
        agree = real.get("agrees_with_emulation")
        lines.append("  The verdicts agree." if agree else "  The verdicts DIFFER; the report's exit code follows "
                     "the real compiler.")
        return lines


# --- the rules -------------------------------------------------------------------------------------------


def _nbytes(t: _Tensor) -> int:
    return math.prod(t.shape) * _ITEMSIZE.get(t.type, 1) if t.shape else _ITEMSIZE.get(t.type, 1)


def _bad_rank(shape: tuple[int, ...]) -> bool:
    """Edge TPU rule: with more than 3 dimensions, only the 3 innermost may exceed 1."""
    return len(shape) > 3 and any(d != 1 for d in shape[:-3])


def _non_unit(shape: tuple[int, ...]) -> int:
    return sum(d != 1 for d in shape)


def _axes(values: list[int], rank: int) -> set[int]:
    return {v + rank if v < 0 else v for v in values}


class _Judge:
    """Applies the per-operation rules to one parsed model."""

    def __init__(self, m: _Model) -> None:
        self.m = m
        self.producer: dict[int, int] = {}
        self.consumers: dict[int, int] = {}
        for op in m.ops:
            for t in op.outputs:
                self.producer.setdefault(t, op.index)
            for t in op.inputs:
                if t >= 0:
                    self.consumers[t] = self.consumers.get(t, 0) + 1
        self.model_inputs = set(m.inputs)
        self.model_outputs = set(m.outputs)

    # -- edges and activations
    def activations(self, op: _Op) -> list[int]:
        skip = set(_SHAPE_INPUTS.get(op.name, ()))
        ins = [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and not self.m.const(t)]
        return ins + list(op.outputs)

    def is_input_edge(self, op: _Op) -> bool:
        """QUANTIZE of a float model input: the CPU runs it before the Edge TPU subgraph."""
        if op.name != "QUANTIZE" or not op.inputs or op.inputs[0] < 0:
            return False
        t = op.inputs[0]
        return t in self.model_inputs and t not in self.producer and self.m.tensors[t].type in _FLOATS

    def is_output_edge(self, op: _Op) -> bool:
        """DEQUANTIZE into a float model output that nothing else reads: the CPU runs it after the subgraph."""
        if op.name != "DEQUANTIZE" or not op.inputs or op.inputs[0] < 0 or self.m.const(op.inputs[0]):
            return False
        return bool(op.outputs) and all(t in self.model_outputs and t not in self.consumers for t in op.outputs)

    # -- model-level fatal rules
    def fatal_findings(self, name: str) -> list[tuple[str, str, list[str]]]:
        """(fatal line, detail, compiler-like log lines), in the order the real compiler would meet them."""
        m, out = self.m, []

        def unparsable(error: list[str], detail: str) -> None:
            out.append(("Model could not be parsed", detail,
                        [*error, "", f"Invalid model: {name}", "Model could not be parsed"]))

        if m.schema_version != SCHEMA_VERSION:
            unparsable([f"ERROR: Model provided is schema version {m.schema_version} not equal to supported "
                        f"version {SCHEMA_VERSION}."],
                       f"schema version {m.schema_version}; the compiler reads version {SCHEMA_VERSION}")
        for _code, op_name, version, _custom in m.opcodes:
            if op_name == "CUSTOM":
                continue  # custom ops resolve late; they run on the CPU (judged per operation)
            lo_hi = _TF25_OP_VERSIONS.get(op_name)
            if lo_hi is None or not lo_hi[0] <= version <= lo_hi[1]:
                limit = ("it did not exist in TFLite 2.5" if lo_hi is None
                         else f"the compiler's TFLite 2.5 parses versions {lo_hi[0]}..{lo_hi[1]}")
                unparsable([f"ERROR: Didn't find op for builtin opcode '{op_name}' version '{version}'. An "
                            "older version of this builtin might be supported. Are you using an old TFLite "
                            "binary with a newer model?", "", "ERROR: Registration failed."],
                           f"{op_name} version {version}: {limit}; convert with op versions of TensorFlow "
                           "<= 2.5 or avoid the feature that raised the version")
        if not m.ops:
            out.append(("Model has no operations", "the main subgraph holds no operator",
                        [f"Invalid model: {name}", "Model has no operations"]))
        for t in m.tensors:
            sig = t.signature
            if sig and len(sig) == len(t.shape) and any(d < 0 for d in sig[1:]):
                out.append(("Compilation failed: Model failed in Tflite interpreter",
                            f"tensor '{t.name}' has dynamic dimensions {list(sig)}; the Edge TPU needs static "
                            "shapes (fix every dimension at conversion time)",
                            ["ERROR: Attempting to use a delegate that only supports static-sized tensors "
                             "with a graph that has dynamic-sized tensors.",
                             "Compilation failed: Model failed in Tflite interpreter. Please ensure model can "
                             "be loaded/run in Tflite interpreter.", "Compilation failed!"]))
                break
        reason = self.not_quantized()
        if reason:
            out.append(("Model not quantized", reason, [f"Invalid model: {name}", "Model not quantized"]))
        return out

    def not_quantized(self) -> str | None:
        """Why the compiler would say "Model not quantized" (float, dynamic-range or float16 models), or None."""
        m, integer_ops = self.m, 0
        for op in m.ops:
            if self.is_input_edge(op) or self.is_output_edge(op):
                continue
            if op.name == "DEQUANTIZE" and op.inputs and op.inputs[0] >= 0 and m.const(op.inputs[0]):
                return (f"operation #{op.index} DEQUANTIZE turns constant weights into float (a float16 or "
                        "weights-only model); use full-integer post-training quantization with a "
                        "representative dataset")
            acts = [m.tensors[t] for t in self.activations(op)]
            if any(t.type in _FLOATS for t in acts):
                skip = set(_SHAPE_INPUTS.get(op.name, ()))
                weights = [m.tensors[t] for k, t in enumerate(op.inputs)
                           if t >= 0 and k not in skip and m.const(t)]
                if any(w.type in _EIGHT_BIT for w in weights):
                    return (f"operation #{op.index} {op.name} computes in float with 8-bit weights (a "
                            "dynamic-range model); use full-integer post-training quantization with a "
                            "representative dataset")
            elif acts and all(t.type in _EIGHT_BIT for t in acts):
                integer_ops += 1
        if m.ops and integer_ops == 0:
            return ("no operation computes in 8-bit integers (a float model); use full-integer post-training "
                    "quantization (TFLITE_BUILTINS_INT8) with a representative dataset")
        return None

    # -- per-operation rules
    def judge(self, op: _Op) -> tuple[str, str, str]:
        """(status, reason, what to change) for one operation as if nothing before it had cut the graph."""
        m, name = self.m, op.name
        if self.is_input_edge(op):
            return (UNSPECIFIED, "it quantizes the float model input, which runs on the CPU",
                    "QUANTIZE (float input): give the model int8/uint8 input (inference_input_type) to skip "
                    "this CPU step")
        if self.is_output_edge(op):
            return (DATA_TYPE, "it dequantizes to the float model output, which runs on the CPU",
                    "DEQUANTIZE (float output): give the model int8/uint8 output (inference_output_type) to "
                    "skip this CPU step")
        if name == "CUSTOM":
            if op.custom == "edgetpu-custom-op":
                return (NOT_SUPPORTED, "this model is already compiled for the Edge TPU",
                        "check the model before compiling it, not the *_edgetpu.tflite output")
            return NOT_SUPPORTED, f"custom operation '{op.custom}'", _HINTS["CUSTOM"]
        if name not in _SUPPORTED:
            return (NOT_SUPPORTED, f"{name} is not among the Edge TPU's supported operations",
                    f"{name}: {_HINTS.get(name, _GENERIC_HINT)}")
        for k in _SHAPE_INPUTS.get(name, ()):
            if k < len(op.inputs) and op.inputs[k] >= 0 and not m.const(op.inputs[k]):
                if name == "RESHAPE" and op.outputs and m.tensors[op.outputs[0]].shape:
                    continue  # the converter often keeps a computed shape input; the output shape is static
                t = m.tensors[op.inputs[k]]
                return (UNSPECIFIED, f"input '{t.name}' (a shape/axis/index operand) is not constant",
                        f"{name}: make its shape/axis operands constants (static shapes, fixed batch size)")
        for k in _WEIGHT_INPUTS.get(name, ()):
            if k < len(op.inputs) and op.inputs[k] >= 0 and not m.const(op.inputs[k]):
                t = m.tensors[op.inputs[k]]
                return (UNSPECIFIED, f"its weights/bias '{t.name}' are not constant",
                        f"{name}: the Edge TPU needs constant parameters; multiply by constant weights")
        lstm = name in _LSTM_OPS
        for t_idx in self.activations(op):
            t = m.tensors[t_idx]
            if t.type in _EIGHT_BIT or (lstm and t.type == _INT16):
                continue
            return (DATA_TYPE, f"tensor '{t.name}' is {_type_name(t.type)}; the Edge TPU computes in int8/uint8",
                    f"{name}: quantize it to int8 (full-integer quantization)")
        if not lstm:
            skip = set(_SHAPE_INPUTS.get(name, ()))
            bias = _BIAS_INPUT.get(name)
            for k, t_idx in enumerate(op.inputs):
                if t_idx < 0 or k in skip or not m.const(t_idx):
                    continue
                t = m.tensors[t_idx]
                ok = {_INT32} if k == bias else _EIGHT_BIT
                if t.type not in ok:
                    return (DATA_TYPE, f"constant '{t.name}' is {_type_name(t.type)}",
                            f"{name}: weights must be int8/uint8 and biases int32 (full-integer quantization)")
        for t_idx in self.activations(op):
            t = m.tensors[t_idx]
            if _bad_rank(t.shape):
                return (RANK, f"tensor '{t.name}' has shape {list(t.shape)}",
                        f"{name}: keep tensors at most 3-D, or 4-D with a leading 1 (batch 1)")
        return self.constraints(op)

    def _opts(self, op: _Op, kind: int) -> _Table | None:
        return op.options if op.options_type == kind else None

    def _shape(self, op: _Op, k: int = 0) -> tuple[int, ...]:
        return self.m.tensors[op.inputs[k]].shape if k < len(op.inputs) and op.inputs[k] >= 0 else ()

    def constraints(self, op: _Op) -> tuple[str, str, str]:
        """The documented per-operation limits of Coral's supported-operations table."""
        m, name = self.m, op.name
        ok = (MAPPED, "", "")

        def refuse(reason: str, hint: str) -> tuple[str, str, str]:
            return UNSPECIFIED, reason, f"{name}: {hint}"

        if name in ("AVERAGE_POOL_2D", "MAX_POOL_2D"):
            o = self._opts(op, _OPT_POOL2D)
            act = o.scalar(5, _I8, 0) if o else 0
            if act:
                return refuse(f"it has a fused {_ACTIVATION_NAMES.get(act, act)} activation",
                              "apply the activation before the pooling (fused into the convolution), not after")
        elif name == "CONCATENATION":
            o = self._opts(op, _OPT_CONCAT)
            act = o.scalar(1, _I8, 0) if o else 0
            if act:
                return refuse(f"it has a fused {_ACTIVATION_NAMES.get(act, act)} activation",
                              "apply the activation before the concatenation")
            consts = [t for t in op.inputs if t >= 0 and m.const(t)]
            if consts and (len(op.inputs) != 2 or not all(self._all_zero(t) for t in consts)):
                return refuse("a constant input is allowed only with exactly 2 inputs and all zeros",
                              "concatenate activations only (or a single all-zero constant)")
        elif name in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            o = self._opts(op, _OPT_CONV2D if name == "CONV_2D" else _OPT_DEPTHWISE)
            w_slot = 4 if name == "CONV_2D" else 5
            dw, dh = (o.scalar(w_slot, _I32, 1), o.scalar(w_slot + 1, _I32, 1)) if o else (1, 1)
            if dw != dh:
                return refuse(f"dilation differs in x ({dw}) and y ({dh})", "use the same dilation in x and y")
        elif name == "FULLY_CONNECTED":
            o = self._opts(op, _OPT_FC)
            if o and o.scalar(1, _I8, 0) != 0:
                return refuse("its weights use a shuffled (non-default) format", "use the default weight format")
            out = m.tensors[op.outputs[0]].shape if op.outputs else ()
            if out and math.prod(out[:-1]) > 1:
                return refuse(f"its output {list(out)} is 2-D (more than one row)",
                              "run it with batch 1 (output [1, N]), or express it as a 1x1 CONV_2D")
        elif name in ("MEAN", "SUM", "REDUCE_MAX", "REDUCE_MIN"):
            shape = self._shape(op)
            axes = _axes(m.const_ints(op.inputs[1]) or [], len(shape)) if len(op.inputs) > 1 else set()
            if len(shape) >= 2 and 0 in axes:
                return refuse("it reduces over the batch axis", "reduce over the spatial or channel axes only")
            if name == "MEAN" and shape and (len(shape) - 1) in axes and shape[-1] % 4:
                return refuse(f"MEAN over the channel axis needs a multiple of 4 channels, not {shape[-1]}",
                              "pad the channels to a multiple of 4 or reduce over other axes")
        elif name == "PAD":
            pads = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
            if pads and len(self._shape(op)) >= 2 and any(pads[:2]):
                return refuse("it pads the batch axis", "pad the spatial or channel axes only")
        elif name == "PACK":
            o = self._opts(op, _OPT_PACK)
            out_rank = len(m.tensors[op.outputs[0]].shape) if op.outputs else 0
            axis = o.scalar(1, _I32, 0) if o else 0
            if out_rank >= 2 and (axis + out_rank if axis < 0 else axis) == 0:
                return refuse("it packs along the batch axis", "pack along a spatial or channel axis")
        elif name == "SPLIT":
            shape = self._shape(op, 1)
            axes = _axes(m.const_ints(op.inputs[0]) or [], len(shape)) if op.inputs else set()
            if len(shape) >= 2 and 0 in axes:
                return refuse("it splits the batch axis", "split along a spatial or channel axis")
        elif name == "PRELU":
            alpha = self._shape(op, 1)
            if _non_unit(alpha) > 1:
                return refuse(f"its alpha has shape {list(alpha)}, not 1-D", "use a per-channel (1-D) alpha")
        elif name == "SOFTMAX":
            shape = self._shape(op)
            if _non_unit(shape) > 1:
                return refuse(f"its input {list(shape)} is not 1-D", "apply SOFTMAX to a 1-D vector ([1, N])")
            if shape and math.prod(shape) > 16000:
                return refuse(f"its input has {math.prod(shape)} elements (at most 16,000)",
                              "apply SOFTMAX to at most 16,000 elements, or past the cut")
        elif name == "SQUEEZE":
            shape = self._shape(op)
            o = self._opts(op, _OPT_SQUEEZE)
            dims = _axes(list(o.ints(0) or ()), len(shape)) if o else set()
            if not dims:
                dims = {i for i, d in enumerate(shape) if d == 1}
            if sorted(dims) != list(range(len(dims))):
                return refuse(f"it squeezes axes {sorted(dims)} of {list(shape)}, not only leading 1s",
                              "squeeze only leading unit dimensions (or use RESHAPE)")
        elif name == "STRIDED_SLICE":
            strides = m.const_ints(op.inputs[3]) if len(op.inputs) > 3 else None
            if strides and any(s != 1 for s in strides):
                return refuse(f"its strides {strides} are not all 1", "use strides of 1 (or SLICE)")
            o = self._opts(op, _OPT_STRIDED_SLICE)
            if o and (o.scalar(2, _I32, 0) or o.scalar(3, _I32, 0)):
                return refuse("it uses an ellipsis or new-axis mask", "use plain begin/end/strides")
        elif name == "TRANSPOSE":
            shape = self._shape(op)
            perm = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
            moved = [p for p in (perm or []) if 0 <= p < len(shape) and shape[p] != 1]
            if perm is None or moved != sorted(moved):
                return refuse("TRANSPOSE that moves non-unit dimensions: real compilers disagree on mapping "
                              "it (#193, #317), so the emulation assumes it stays on the CPU",
                              "keep one layout (NHWC) through the robot side so no transpose is needed")
        return ok

    def _all_zero(self, t: int) -> bool:
        tensor, raw = self.m.tensors[t], self.m.const_bytes(t)
        if tensor.type in _EIGHT_BIT:
            vals = np.frombuffer(raw, dtype=np.int8 if tensor.type == _INT8 else np.uint8)
            return bool(np.all(vals == (tensor.zero_point or 0)))
        return not any(raw)

    def data_constants(self, op: _Op) -> list[int]:
        """Constant inputs that are parameters (weights, biases, constant operands), not shapes or axes."""
        skip = set(_SHAPE_INPUTS.get(op.name, ()))
        return [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and self.m.const(t)]


def _analyse(m: _Model, report: CheckReport) -> None:
    """Fill ``report``: model-level rejections first (as the compiler meets them), else one verdict per op
    in execution order with a single cut, then the parameter split and the warnings."""
    judge = _Judge(m)
    report.model_param_bytes = sum(b.size for i, b in enumerate(m.buffers) if i > 0)
    findings = judge.fatal_findings(report.model_name)
    if findings:
        report.fatal = findings[0][0]
        report.fatal_details = [f"{line}: {detail}" for line, detail, _ in findings]
        report.fatal_log = findings[0][2]
        report.changes = list(dict.fromkeys(detail for _, detail, _ in findings))
        return
    results: list[OpResult] = []
    changes: dict[str, None] = {}
    cut: int | None = None
    for op in m.ops:
        status, reason, hint = judge.judge(op)
        output = m.tensors[op.outputs[0]].name if op.outputs else ""
        edge = judge.is_input_edge(op) or judge.is_output_edge(op)
        if cut is not None and not edge:
            if status == MAPPED:
                status, reason, hint = SUBGRAPH, f"it comes after the cut at operation #{cut}", ""
        elif status != MAPPED and not edge:
            cut = op.index
        if hint:
            changes.setdefault(hint, None)
        results.append(OpResult(op.index, op.name, op.version, status, reason, hint, output))
    report.ops, report.cut_index, report.changes = results, cut, list(changes)

    # Parameters of the Edge TPU subgraph, cached first-fit in execution order; the rest streams.
    seen: set[int] = set()
    on_chip = off_chip = 0
    largest = 0
    for op, res in zip(m.ops, results, strict=True):
        if not res.on_edgetpu:
            continue
        for t in judge.data_constants(op):
            b = m.tensors[t].buffer
            if b in seen:
                continue
            seen.add(b)
            size = m.buffers[b].size
            if on_chip + size <= report.on_chip_budget_bytes:
                on_chip += size
            else:
                off_chip += size
        for t in judge.activations(op):
            largest = max(largest, _nbytes(m.tensors[t]))
    report.on_chip_param_bytes, report.off_chip_param_bytes = on_chip, off_chip
    report.param_bytes = on_chip + off_chip
    report.largest_activation_bytes = largest
    room = ON_CHIP_SRAM_BYTES - on_chip
    if largest > room:
        report.warnings.append(
            f"the largest activation on the Edge TPU is {format_size(largest)}, more than the "
            f"{format_size(room)} of on-chip memory left after cached parameters; the real compiler may fail "
            "with 'Compilation failed due to large activation tensors in model.' or an internal error; reduce "
            "the input resolution or the channels before the cut")
    if off_chip:
        report.warnings.append(
            f"{format_size(off_chip)} of parameters do not fit the {format_size(report.on_chip_budget_bytes)} "
            "on-chip budget and would stream from host memory on every inference (slower); shrink the robot "
            "side or raise --budget-mib if the real compiler offers more room")
    if any(r.on_edgetpu and r.op.startswith("RESIZE_") for r in results):
        report.warnings.append("RESIZE_BILINEAR/RESIZE_NEAREST_NEIGHBOR map only if the compiler accepts their "
                               "precision; the emulation cannot check that")
    batch_dynamic = [t.name for t in m.tensors if t.signature and t.signature[:1] == (-1,)]
    if batch_dynamic:
        report.warnings.append(f"{len(batch_dynamic)} tensor(s) have a dynamic batch dimension (e.g. "
                               f"'{batch_dynamic[0]}'); the compiler uses the stored batch size")
    if m.subgraphs > 1:
        report.warnings.append(f"the model has {m.subgraphs} subgraphs; only the first (main) one is checked")


# --- the real compiler -----------------------------------------------------------------------------------

_SIZE_RE = r"([0-9.]+)\s*(MiB|KiB|B)"


def _parse_size(text: str, label: str) -> int | None:
    mm = re.search(re.escape(label) + r":\s*" + _SIZE_RE, text)
    if not mm:
        return None
    scale = {"MiB": MIB, "KiB": KIB, "B": 1}[mm.group(2)]
    return round(float(mm.group(1)) * scale)


def _parse_int(text: str, label: str) -> int | None:
    mm = re.search(re.escape(label) + r":\s*(\d+)", text)
    return int(mm.group(1)) if mm else None


def parse_compiler_output(text: str, returncode: int) -> dict[str, Any]:
    """Read the counts and verdict out of ``edgetpu_compiler -s`` output."""
    version = re.search(r"Edge TPU Compiler version (\S+)", text)
    rows = []
    table = re.search(r"^Operator\s+Count\s+Status\s*$", text, re.M)
    if table:
        for line in text[table.end():].splitlines():
            mm = re.match(r"^([A-Z0-9_]+)\s+(\d+)\s+(\S.*?)\s*$", line)
            if mm:
                rows.append({"op": mm.group(1), "count": int(mm.group(2)), "status": mm.group(3)})
            elif line.strip() and rows:
                break
    total = _parse_int(text, "Total number of operations")
    tpu = _parse_int(text, "Number of operations that will run on Edge TPU")
    cpu = _parse_int(text, "Number of operations that will run on CPU")
    if tpu is None and rows:
        tpu = sum(r["count"] for r in rows if r["status"] == MAPPED)
    if tpu is None and total is not None:
        tpu = total
    if cpu is None and total is not None and tpu is not None:
        cpu = total - tpu
    fatal_lines = [ln.strip() for ln in text.splitlines()
                   if re.match(r"\s*(Invalid model|Model not quantized|Model could not be parsed|ERROR:|"
                               r"Compilation failed|Internal compiler error)", ln)]
    off_chip = _parse_size(text, "Off-chip memory used for streaming uncached model parameters")
    fatal: str | None = " / ".join(dict.fromkeys(fatal_lines[-3:])) if fatal_lines else None
    if fatal is None and returncode != 0:
        fatal = f"exit status {returncode}"
    if fatal is None and total is None:
        fatal = "its output holds no operation counts"
    exit_code = 2 if fatal is not None else 1 if cpu or off_chip else 0
    return {
        "version": version.group(1) if version else None,
        "returncode": returncode,
        "exit_code": exit_code,
        "verdict": {0: "mapped", 1: "partial", 2: "rejected"}[exit_code],
        "fatal": fatal,
        "ops_total": total,
        "ops_on_edgetpu": tpu,
        "ops_on_cpu": cpu,
        "edgetpu_subgraphs": _parse_int(text, "Number of Edge TPU subgraphs"),
        "on_chip_param_bytes": _parse_size(text, "On-chip memory used for caching model parameters"),
        "off_chip_param_bytes": off_chip,
        "operators": rows,
        "output_tail": text[-4000:],
    }


def run_real_compiler(model_path: str | os.PathLike[str], exe: str | None = None,
                      timeout_s: float = REAL_COMPILER_TIMEOUT_S) -> dict[str, Any] | None:
    """Run a real ``edgetpu_compiler -s`` (if one is on PATH) into a scratch dir; None when there is none."""
    exe = exe or shutil.which("edgetpu_compiler")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory(prefix="tasknet-edgetpu-") as tmp:
        try:
            proc = subprocess.run([exe, "-s", "-o", tmp, str(model_path)], capture_output=True, text=True,
                                  errors="replace", timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            return {"path": exe, "error": f"timed out after {timeout_s:.0f} s", "exit_code": None}
        except OSError as e:
            return {"path": exe, "error": f"could not run: {e.strerror or e}", "exit_code": None}
    return {"path": exe, **parse_compiler_output(proc.stdout + "\n" + proc.stderr, proc.returncode)}


# --- entry points ----------------------------------------------------------------------------------------


def _read(path: Path) -> bytes:
    """The file's bytes; refuses directories, devices and FIFOs (which could block or never end) and files
    larger than a FlatBuffer can address, and never reads more than that limit."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise UserError(f"model file {str(path)!r} does not exist") from None
    except OSError as e:
        raise UserError(f"model file {str(path)!r} cannot be read: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"{str(path)!r} is a directory, not a .tflite model file")
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{str(path)!r} is not a regular file; give the path of a .tflite model file")
    if st.st_size > MAX_FILE_BYTES:
        raise InvalidModelError(f"{path.name} is {format_size(st.st_size)}, larger than the 2 GiB a TFLite "
                                "FlatBuffer (and the Edge TPU compiler) can read")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise UserError(f"model file {str(path)!r} cannot be read: {e.strerror or e}") from None
    if len(data) > MAX_FILE_BYTES:  # grew while we read it
        raise InvalidModelError(f"{path.name} is larger than the 2 GiB a TFLite FlatBuffer can address")
    return data


def check_model(model: str | os.PathLike[str] | bytes | bytearray | memoryview, *,
                on_chip_budget_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES, model_name: str | None = None,
                real_compiler: bool | None = None,
                real_compiler_timeout_s: float = REAL_COMPILER_TIMEOUT_S) -> CheckReport:
    """Judge a .tflite model (a path or its bytes) as edgetpu_compiler 16.0 would; see the module docstring.

    ``real_compiler``: None runs a real ``edgetpu_compiler`` when one is on PATH, False never, True requires
    one.  Raises :class:`InvalidModelError` for bytes that are not a loadable TFLite file and ``UserError``
    for a missing file or a bad budget; everything the compiler itself would refuse is a report with exit 2.
    """
    if isinstance(on_chip_budget_bytes, bool) or not isinstance(on_chip_budget_bytes, int | float) or \
            not math.isfinite(on_chip_budget_bytes) or not 0 <= on_chip_budget_bytes <= ON_CHIP_SRAM_BYTES:
        raise UserError(f"on-chip parameter budget {on_chip_budget_bytes!r} is invalid; valid: 0 to "
                        f"{ON_CHIP_SRAM_BYTES} bytes (the Edge TPU has 8 MiB of SRAM)")
    path: Path | None = None
    if isinstance(model, bytes | bytearray | memoryview):
        data = bytes(model)
        if len(data) > MAX_FILE_BYTES:
            raise InvalidModelError("the model is larger than the 2 GiB a TFLite FlatBuffer can address")
        name = model_name or "model.tflite"
    else:
        path = Path(model)
        name = model_name or path.name
        data = _read(path)
    t0 = time.perf_counter()
    parsed = _parse(data, name)
    report = CheckReport(model_name=name, model_path=str(path) if path else None, input_size_bytes=len(data),
                         on_chip_budget_bytes=int(on_chip_budget_bytes), model_ops=len(parsed.ops))
    try:
        _analyse(parsed, report)
    except _Malformed as e:  # an options table that points outside the file
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None
    report.elapsed_ms = (time.perf_counter() - t0) * 1000
    if real_compiler is not False:
        exe = shutil.which("edgetpu_compiler")
        if exe is None and real_compiler:
            raise UserError("no edgetpu_compiler on PATH; install it from Coral's apt repository or drop the "
                            "request for the real compiler")
        if exe is not None:
            report.real_compiler = _run_real(exe, path, data, name, real_compiler_timeout_s)
            if report.real_compiler.get("exit_code") is not None:
                report.real_compiler["agrees_with_emulation"] = \
                    report.real_compiler["exit_code"] == report.emulated_exit_code
    return report


def _run_real(exe: str, path: Path | None, data: bytes, name: str, timeout_s: float) -> dict[str, Any]:
    if path is not None:
        return run_real_compiler(path, exe, timeout_s) or {}
    with tempfile.TemporaryDirectory(prefix="tasknet-edgetpu-in-") as tmp:
        p = Path(tmp) / (Path(name).name or "model.tflite")
        p.write_bytes(data)
        return run_real_compiler(p, exe, timeout_s) or {}


def report_paths(report: CheckReport, out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Where :func:`write_report` puts ``<model>_edgetpu_check.log`` and ``.json``."""
    base = Path(out_dir) / Path(report.model_name).stem
    return base.with_name(base.name + "_edgetpu_check.log"), base.with_name(base.name + "_edgetpu_check.json")


def write_report(report: CheckReport, out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write the log and the JSON atomically into ``out_dir``; returns their paths."""
    from tasknet_edge.artifacts import ensure_writable_dir

    ensure_writable_dir(out_dir)
    log_path, json_path = report_paths(report, out_dir)
    write_text(log_path, report.to_log())
    write_json(json_path, report.to_dict())
    return log_path, json_path
