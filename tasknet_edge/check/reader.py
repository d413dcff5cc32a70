"""The emulated check's FlatBuffer reader: a ``.tflite`` file's bytes in, a :class:`Model` out, trusting nothing.

Files come from strangers, so every call into the ``tflite`` package runs under :func:`guarded`, which turns
the package's ``struct``/``numpy``/range errors into :class:`Malformed`; every vector is charged to a
:class:`Budget` sized by the file (overlapping offsets cannot make a small file cost quadratic time or memory);
every index (operator code, tensor, buffer) is range-checked.  A truncated, oversized or fuzzed file therefore
ends in :class:`InvalidModelError` (a ``UserError``: one line, exit 2), never in another exception, a hang, or
a read outside the file.  It also reads the real compiler's ``*_edgetpu.tflite`` output (golden placements).
"""

from __future__ import annotations

import functools
import math
import os
import stat
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.check.facts import format_size
from tasknet_edge.errors import UserError

MAX_FILE_BYTES = 2**31 - 1  # a FlatBuffer cannot address more; compiler 16 predates external buffers
SCHEMA_VERSION = 3  # TFLITE_SCHEMA_VERSION; the interpreter refuses any other
MAX_TABLES = 100_000  # distinct tables read per file: real Edge TPU models hold a few thousand
TABLE_COST = 32  # element-budget units per distinct table: a real table takes more file bytes than that
# Reading stops after this long: a real model (a few thousand tables) reads in well under a second even on a
# busy machine, so only a file built to make the reader work (vectors of repeated offsets) gets here.
READ_DEADLINE_S = 3.0
EDGETPU_CUSTOM_OP = "edgetpu-custom-op"  # what the real compiler puts in place of the ops it mapped

# TensorType codes (tflite.TensorType) and their byte sizes.
FLOAT32, FLOAT16, INT32, UINT8, INT64, INT16, INT8, FLOAT64 = 0, 1, 2, 3, 4, 7, 9, 10
EIGHT_BIT = frozenset({INT8, UINT8})
FLOATS = frozenset({FLOAT32, FLOAT16, FLOAT64, 18})  # 18 = BFLOAT16
ITEMSIZE = {0: 4, 1: 2, 2: 4, 3: 1, 4: 8, 6: 1, 7: 2, 8: 8, 9: 1, 10: 8, 11: 16, 12: 8, 15: 4, 16: 2, 18: 2}


def nbytes(t: Tensor) -> int:
    return math.prod(t.shape) * ITEMSIZE.get(t.type, 1) if t.shape else ITEMSIZE.get(t.type, 1)


MAX_DIMS_SHOWN = 8  # a report line names at most this many dimensions (a hostile file has millions)


def dims_text(shape) -> str:
    """``[1, 28, 28, 1]``, or the first MAX_DIMS_SHOWN dimensions and the count: the report stays bounded."""
    shape = list(shape)
    if len(shape) <= MAX_DIMS_SHOWN:
        return str(shape)
    return f"[{', '.join(map(str, shape[:MAX_DIMS_SHOWN]))}, ... ({len(shape):,} dimensions)]"


class InvalidModelError(UserError):
    """The bytes are not a TFLite model the compiler could even load (truncated, corrupt, wrong format)."""


class Malformed(Exception):
    """Internal: a FlatBuffer offset, length or index that does not fit the file."""


# What the tflite package (flatbuffers' Table, struct.unpack_from, numpy.frombuffer) raises on bytes that
# are not what they claim to be: offsets past the end, negative or >32-bit positions, short vectors.
_READ_ERRORS = (struct.error, TypeError, ValueError, IndexError, OverflowError, MemoryError, RecursionError)


@contextmanager
def guarded(what: str) -> Iterator[None]:
    """Turn a read failure inside the tflite package into :class:`Malformed`, naming what was read."""
    try:
        yield
    except Malformed:
        raise
    except _READ_ERRORS as e:
        raise Malformed(f"{what} cannot be read ({type(e).__name__}: {str(e)[:120]})") from None


class Budget:
    """Caps what a file may make the reader do: vector elements (sized by the file) and tables."""

    __slots__ = ("n", "elements", "tables", "deadline")

    def __init__(self, n: int) -> None:
        self.n = n
        self.elements = n + 65536  # a real model reads far fewer elements than it has bytes
        self.tables = MAX_TABLES
        self.deadline = time.perf_counter() + READ_DEADLINE_S

    def charge(self, count: int, elem_size: int = 1, what: str = "a vector") -> int:
        """Account for ``count`` elements about to be read; refuse lengths the file cannot hold."""
        if count < 0 or count * elem_size > self.n:
            raise Malformed(f"{what}: {count} entries claimed, more than the {self.n}-byte file holds")
        self.elements -= count
        if self.elements < 0:
            raise Malformed("its vectors reference far more data than the file holds (overlapping offsets)")
        return count

    def distinct(self, count: int, get: Callable[[int], Any], read: Callable[[int, Any], Any],
                 what: str) -> list[Any]:
        """Read a vector of ``count`` tables: ``get(i)`` locates table i, ``read(i, table)`` parses it.

        A table that the vector references again (the same position) is parsed once and reused with its own
        index, so repeated offsets cost next to nothing; each distinct table is charged
        TABLE_COST against the element budget and counted against MAX_TABLES, which bounds the work a file
        can ask for by its size (the tflite package reads a table in tens of microseconds).
        """
        self.charge(count, 4, what)
        seen: dict[int, Any] = {}
        out = []
        for i in range(count):
            if i % 512 == 511 and time.perf_counter() > self.deadline:
                raise Malformed(f"reading it takes longer than any real model does ({READ_DEADLINE_S:.0f} s, "
                                 f"{MAX_TABLES - self.tables} tables; {what} alone has {count} entries)")
            with guarded(f"{what} entry {i}"):
                table = get(i)
                pos = table._tab.Pos
                if pos in seen:
                    first = seen[pos]
                    out.append(replace(first, index=i) if hasattr(first, "index") else first)
                    continue
                self.charge(TABLE_COST, 0)
                self.tables -= 1
                if self.tables < 0:
                    raise Malformed(f"it holds more than {MAX_TABLES} distinct tables")
                seen[pos] = item = read(i, table)
            out.append(item)
        return out

    def ints(self, arr: Any, what: str) -> tuple[int, ...]:
        """A tflite ``...AsNumpy()`` result (0 when absent, else a view into the file) as ints."""
        if isinstance(arr, int):
            return ()
        self.charge(int(arr.size), 1, what)
        return tuple(arr.tolist())

    def text(self, raw: bytes | None, limit: int = 200) -> str | None:
        if raw is None:
            return None
        self.charge(len(raw), 0)
        return raw[:limit].decode("utf-8", "replace")


@dataclass(frozen=True)
class Tensor:
    index: int
    name: str
    type: int
    shape: tuple[int, ...]
    signature: tuple[int, ...] | None
    buffer: int
    raw: Any = field(compare=False, repr=False, default=None)  # the tflite Tensor, for fields read lazily


@dataclass(frozen=True)
class Op:
    index: int
    code: int
    name: str
    version: int
    custom: str | None
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    options: Any  # the tflite ``XOptions`` object of this op's BuiltinOptions union, or None

    @property
    def label(self) -> str:
        """The name the compiler's log shows; custom ops also carry their custom code."""
        return f"CUSTOM:{self.custom}" if self.name == "CUSTOM" else self.name

    def opt(self, kind: str, getter: str, default: Any) -> Any:
        """One field of the op's builtin options when they are of type ``kind``, else ``default``."""
        if type(self.options).__name__ != kind:
            return default
        with guarded(f"the {kind} of operator {self.index}"):
            return getattr(self.options, getter)()


@dataclass
class Model:
    budget: Budget
    schema_version: int
    opcodes: list[tuple[int, str, int, str | None]]  # (builtin code, name, version, custom code)
    tensors: list[Tensor]
    buffers: list[np.ndarray]  # each buffer's bytes as uint8 (a view into the file; empty when none)
    ops: list[Op]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    subgraphs: int

    def const(self, t: int) -> bool:
        """A tensor is constant when its buffer holds data (buffer 0 is the empty sentinel)."""
        b = self.tensors[t].buffer
        return b > 0 and len(self.buffers[b]) > 0

    def zero_point(self, t: int) -> int:
        """The tensor's (first) zero point, read only for the few rules that need it."""
        raw = self.tensors[t].raw
        with guarded(f"the quantization of tensor {t}"):
            q = raw.Quantization() if raw is not None else None
            zps = self.budget.ints(q.ZeroPointAsNumpy(), f"the zero points of tensor {t}") if q else ()
        return zps[0] if zps else 0

    def const_bytes(self, t: int) -> np.ndarray:
        return self.buffers[self.tensors[t].buffer]

    def const_ints(self, t: int, limit: int = 1 << 16) -> list[int] | None:
        """The values of a small constant int32/int64 tensor (axes, shapes, paddings), else None."""
        if t < 0 or not self.const(t):
            return None
        dtype = {INT32: "<i4", INT64: "<i8"}.get(self.tensors[t].type)
        if dtype is None:
            return None
        raw = self.const_bytes(t)
        count = len(raw) // np.dtype(dtype).itemsize
        if count > limit:
            return None
        return np.frombuffer(raw, dtype=dtype, count=count).tolist()

    def shape(self, op: Op, k: int = 0, outputs: bool = False) -> tuple[int, ...]:
        """Shape of the op's k-th input (or output); () when it has none."""
        idx = op.outputs if outputs else op.inputs
        return self.tensors[idx[k]].shape if k < len(idx) and idx[k] >= 0 else ()


def _tflite() -> Any:
    """The ``tflite`` package (the FlatBuffer schema, pure Python), or a one-line UserError without it."""
    try:
        import tflite
    except ImportError:
        raise UserError("the Edge TPU check reads models with the 'tflite' package, which is not installed "
                        "(pip install tflite==2.18.0, or 'make venv')") from None
    return tflite


@functools.lru_cache(maxsize=8)
def _enum_names(enum: str) -> dict[int, str]:
    tflite = _tflite()
    return {v: k for k, v in vars(getattr(tflite, enum)).items() if not k.startswith("_") and isinstance(v, int)}


def type_name(code: int) -> str:
    return _enum_names("TensorType").get(code, f"type {code}")


def _options(op: Any) -> Any:
    """The op's BuiltinOptions union as its tflite class (``Conv2DOptions``...), or None."""
    table = op.BuiltinOptions()
    cls = getattr(_tflite(), _enum_names("BuiltinOptions").get(op.BuiltinOptionsType(), ""), None)
    if table is None or not isinstance(cls, type):
        return None
    obj = cls()
    obj.Init(table.Bytes, table.Pos)
    return obj


def parse_model(data: bytes, name: str) -> Model:
    """Read the parts of the model the check needs through ``tflite``, validating every index on the way."""
    if len(data) < 8:
        raise InvalidModelError(f"{name} is not a TFLite model: only {len(data)} bytes")
    if data[4:8] != b"TFL3":
        raise InvalidModelError(f"{name} is not a TFLite model: FlatBuffer identifier {bytes(data[4:8])!r}, "
                                "expected b'TFL3'")
    try:
        with guarded("the model"):
            return _read(data)
    except Malformed as e:
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None


def _read(data: bytes) -> Model:
    tflite = _tflite()
    g = Budget(len(data))
    names = _enum_names("BuiltinOperator")
    with guarded("the model table"):
        model = tflite.Model.GetRootAs(data, 0)
        schema_version = model.Version()
    def opcode(i: int, oc: Any) -> tuple[int, str, int, str | None]:
        code = max(oc.DeprecatedBuiltinCode(), oc.BuiltinCode())  # TFLite's GetBuiltinCode()
        return code, names.get(code, f"BUILTIN_{code}"), oc.Version(), g.text(oc.CustomCode())

    opcodes = g.distinct(model.OperatorCodesLength(), model.OperatorCodes, opcode, "the operator codes")
    empty = np.empty(0, np.uint8)

    def buffer(i: int, b: Any) -> np.ndarray:
        arr = b.DataAsNumpy() if b.DataLength() else empty  # a view into the file, no copy
        offset, ext_size = b.Offset(), b.Size()
        if not arr.size and offset > 1:  # data stored after the FlatBuffer (models > 2 GB)
            if offset + ext_size > len(data):
                raise Malformed(f"buffer {i} lies at offset {offset} (+{ext_size} bytes), outside the file")
            arr = np.frombuffer(data, np.uint8, count=ext_size, offset=offset)
        return arr

    buffers = g.distinct(model.BuffersLength(), model.Buffers, buffer, "the buffers") or [empty]
    n_subgraphs = model.SubgraphsLength()
    if not n_subgraphs:
        raise Malformed("it has no subgraph")
    g.charge(n_subgraphs, 4, "the subgraphs")
    with guarded("the main subgraph"):
        sg = model.Subgraphs(0)

    def tensor(i: int, t: Any) -> Tensor:
        shape = g.ints(t.ShapeAsNumpy(), f"the shape of tensor {i}")
        if any(d < 0 for d in shape):
            raise Malformed(f"tensor {i} has a negative dimension {dims_text(list(shape))}")
        b = t.Buffer()
        if b >= len(buffers):
            raise Malformed(f"tensor {i} refers to buffer {b} of {len(buffers)}")
        sig = g.ints(t.ShapeSignatureAsNumpy(), f"the shape signature of tensor {i}") or None
        return Tensor(i, g.text(t.Name()) or f"tensor_{i}", t.Type(), shape, sig, b, t)

    tensors = g.distinct(sg.TensorsLength(), sg.Tensors, tensor, "the tensors")

    def indices(what: str, idx: tuple[int, ...], allow_optional: bool) -> tuple[int, ...]:
        for j in idx:
            if not (-1 if allow_optional else 0) <= j < len(tensors):
                raise Malformed(f"{what} refers to tensor {j} of {len(tensors)}")
        return idx

    def operator(i: int, o: Any) -> Op:
        oi = o.OpcodeIndex()
        if oi >= len(opcodes):
            raise Malformed(f"operator {i} uses operator code {oi} of {len(opcodes)}")
        code, op_name, version, custom = opcodes[oi]
        ins = indices(f"operator {i}", g.ints(o.InputsAsNumpy(), f"the inputs of operator {i}"), True)
        outs = indices(f"operator {i}", g.ints(o.OutputsAsNumpy(), f"the outputs of operator {i}"), False)
        return Op(i, code, op_name, version, custom, ins, outs, _options(o))

    ops = g.distinct(sg.OperatorsLength(), sg.Operators, operator, "the operators")
    with guarded("the subgraph inputs and outputs"):
        ins = g.ints(sg.InputsAsNumpy(), "the subgraph inputs")
        outs = g.ints(sg.OutputsAsNumpy(), "the subgraph outputs")
    return Model(g, schema_version, opcodes, tensors, buffers, ops, indices("the subgraph inputs", ins, False),
                  indices("the subgraph outputs", outs, False), n_subgraphs)


def read_model_file(path: Path) -> bytes:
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


def _compiled(model: str | os.PathLike[str] | bytes) -> Model:
    data = model if isinstance(model, bytes) else read_model_file(Path(model))
    return parse_model(data, "compiled model" if isinstance(model, bytes) else Path(model).name)


def compiled_cpu_ops(model: str | os.PathLike[str] | bytes) -> Counter[str]:
    """The operations a compiled ``*_edgetpu.tflite`` left on the CPU: every op but ``edgetpu-custom-op``.

    This is how the golden tests read the real compiler's placement (shared/coral-golden/README.md).
    """
    return Counter(op.label for op in _compiled(model).ops if op.custom != EDGETPU_CUSTOM_OP)


def compiled_placement(model: str | os.PathLike[str] | bytes) -> dict[str, bool]:
    """Tensor name -> True when the real compiler computes it on the Edge TPU (an ``edgetpu-custom-op``
    output), False when a CPU op writes it; tensors inside the Edge TPU subgraph are gone from the file."""
    m = _compiled(model)
    return {m.tensors[t].name: op.custom == EDGETPU_CUSTOM_OP for op in m.ops for t in op.outputs}

