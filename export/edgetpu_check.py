"""Emulated Edge TPU compiler check: judge a ``.tflite`` file the way ``edgetpu_compiler`` 16.0 would.

Why it exists: the real compiler ships only from Coral's apt repository, which these machines cannot reach,
yet every ``--target edgetpu`` export needs a verdict (which operations map, where the graph is cut, whether
the parameters fit on-chip).  This module reads the FlatBuffer through the ``tflite`` package -- no
TensorFlow, so it runs anywhere -- applies the public rules gathered in ``edgetpu_facts`` (one rule per
supported operation, registered in :data:`RULES`, each citing the documentation line it implements),
partitions the graph by data dependency as the real compiler does, and labels its output as an emulation
with the rule-set version.  When a real ``edgetpu_compiler`` is on PATH it runs that as well and reports both
verdicts side by side.  ``benchmarks/golden_agreement.py`` measures the placement against the real
compiler's output on Coral's own models.

Files come from strangers, so the reader trusts nothing: every call into ``tflite`` runs under
:func:`_guarded`, which turns the package's ``struct``/``numpy``/range errors into :class:`InvalidModelError`;
every vector is charged to a budget sized by the file (overlapping offsets cannot make a small file cost
quadratic time or memory); every index (operator code, tensor, buffer) is range-checked.  A truncated,
oversized or fuzzed file therefore ends in :class:`InvalidModelError` (a ``UserError``: one line, exit 2),
never in another exception, a hang, or a read outside the file.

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
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tasknet_edge.export import edgetpu_facts as facts
from tasknet_edge.export.edgetpu_facts import (
    DATA_TYPE,
    DEFAULT_ON_CHIP_BUDGET_BYTES,
    EMULATED_COMPILER_VERSION,
    MAPPED,
    MIB,
    NOT_SUPPORTED,
    ON_CHIP_SRAM_BYTES,
    RANK,
    SUBGRAPH,
    UNSPECIFIED,
    VERSION,
)

from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import write_json, write_text

__all__ = ["DATA_TYPE", "MAPPED", "NOT_SUPPORTED", "RANK", "SUBGRAPH", "UNSPECIFIED", "VERSION", "RULES",
           "CheckReport", "InvalidModelError", "OpResult", "check_model", "compiled_cpu_ops",
           "compiled_placement", "format_size",
           "parse_compiler_output", "run_real_compiler", "write_report"]

RULE_SET = (f"tasknet-edgetpu-emu 2.0 (Edge TPU Compiler {EMULATED_COMPILER_VERSION}, TFLite 2.5.0 op versions, "
            "partition by data dependency)")
KIB = 1024
MAX_FILE_BYTES = 2**31 - 1  # a FlatBuffer cannot address more; compiler 16 predates external buffers
SCHEMA_VERSION = 3  # TFLITE_SCHEMA_VERSION; the interpreter refuses any other
REAL_COMPILER_TIMEOUT_S = 300.0
MAX_TABLES = 100_000  # distinct tables read per file: real Edge TPU models hold a few thousand
TABLE_COST = 32  # element-budget units per distinct table: a real table takes more file bytes than that
# Reading stops after this long: a real model (a few thousand tables) reads in well under a second even on a
# busy machine, so only a file built to make the reader work (vectors of repeated offsets) gets here.
READ_DEADLINE_S = 3.0
EDGETPU_CUSTOM_OP = "edgetpu-custom-op"  # what the real compiler puts in place of the ops it mapped

LIMITATIONS = (
    "It decides from the file alone: full-integer or not, operation and operation-version support, static "
    "shapes, the rank rule, the documented per-operation constraints, the partition by data dependency (an "
    "operation runs on the CPU when it cannot be mapped or reads the output of a CPU operation), and "
    "parameter bytes against a budget.",
    "It cannot promise that the real compiler maps the same operations: the compiler has undisclosed size and "
    "precision limits (large RESHAPEs, the RESIZE size limits assumed here, TRANSPOSE, very large "
    "activations).",
    f"It cannot promise the exact on-chip/off-chip split: caching is modelled {facts.CACHING_MODEL}; the room "
    "the real compiler offers varies by model (6.9-7.9 MiB in most real logs, 1.1-1.9 MiB in some).",
    "It gives no latency; run the model on a real Edge TPU for that.",
)

# TensorType codes (tflite.TensorType) and their byte sizes.
_FLOAT32, _FLOAT16, _INT32, _UINT8, _INT64, _INT16, _INT8, _FLOAT64 = 0, 1, 2, 3, 4, 7, 9, 10
_EIGHT_BIT = frozenset({_INT8, _UINT8})
_FLOATS = frozenset({_FLOAT32, _FLOAT16, _FLOAT64, 18})  # 18 = BFLOAT16
_ITEMSIZE = {0: 4, 1: 2, 2: 4, 3: 1, 4: 8, 6: 1, 7: 2, 8: 8, 9: 1, 10: 8, 11: 16, 12: 8, 15: 4, 16: 2, 18: 2}
_ACTIVATION_NAMES = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6", 4: "TANH", 5: "SIGN_BIT"}


class InvalidModelError(UserError):
    """The bytes are not a TFLite model the compiler could even load (truncated, corrupt, wrong format)."""


class _Malformed(Exception):
    """Internal: a FlatBuffer offset, length or index that does not fit the file."""


# What the tflite package (flatbuffers' Table, struct.unpack_from, numpy.frombuffer) raises on bytes that
# are not what they claim to be: offsets past the end, negative or >32-bit positions, short vectors.
_READ_ERRORS = (struct.error, TypeError, ValueError, IndexError, OverflowError, MemoryError, RecursionError)


@contextmanager
def _guarded(what: str) -> Iterator[None]:
    """Turn a read failure inside the tflite package into :class:`_Malformed`, naming what was read."""
    try:
        yield
    except _Malformed:
        raise
    except _READ_ERRORS as e:
        raise _Malformed(f"{what} cannot be read ({type(e).__name__}: {str(e)[:120]})") from None


class _Budget:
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
            raise _Malformed(f"{what}: {count} entries claimed, more than the {self.n}-byte file holds")
        self.elements -= count
        if self.elements < 0:
            raise _Malformed("its vectors reference far more data than the file holds (overlapping offsets)")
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
                raise _Malformed(f"reading it takes longer than any real model does ({READ_DEADLINE_S:.0f} s, "
                                 f"{MAX_TABLES - self.tables} tables; {what} alone has {count} entries)")
            with _guarded(f"{what} entry {i}"):
                table = get(i)
                pos = table._tab.Pos
                if pos in seen:
                    first = seen[pos]
                    out.append(replace(first, index=i) if hasattr(first, "index") else first)
                    continue
                self.charge(TABLE_COST, 0)
                self.tables -= 1
                if self.tables < 0:
                    raise _Malformed(f"it holds more than {MAX_TABLES} distinct tables")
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
class _Tensor:
    index: int
    name: str
    type: int
    shape: tuple[int, ...]
    signature: tuple[int, ...] | None
    buffer: int
    raw: Any = field(compare=False, repr=False, default=None)  # the tflite Tensor, for fields read lazily


@dataclass(frozen=True)
class _Op:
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
        with _guarded(f"the {kind} of operator {self.index}"):
            return getattr(self.options, getter)()


@dataclass
class _Model:
    budget: _Budget
    schema_version: int
    opcodes: list[tuple[int, str, int, str | None]]  # (builtin code, name, version, custom code)
    tensors: list[_Tensor]
    buffers: list[np.ndarray]  # each buffer's bytes as uint8 (a view into the file; empty when none)
    ops: list[_Op]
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
        with _guarded(f"the quantization of tensor {t}"):
            q = raw.Quantization() if raw is not None else None
            zps = self.budget.ints(q.ZeroPointAsNumpy(), f"the zero points of tensor {t}") if q else ()
        return zps[0] if zps else 0

    def const_bytes(self, t: int) -> np.ndarray:
        return self.buffers[self.tensors[t].buffer]

    def const_ints(self, t: int, limit: int = 1 << 16) -> list[int] | None:
        """The values of a small constant int32/int64 tensor (axes, shapes, paddings), else None."""
        if t < 0 or not self.const(t):
            return None
        dtype = {_INT32: "<i4", _INT64: "<i8"}.get(self.tensors[t].type)
        if dtype is None:
            return None
        raw = self.const_bytes(t)
        count = len(raw) // np.dtype(dtype).itemsize
        if count > limit:
            return None
        return np.frombuffer(raw, dtype=dtype, count=count).tolist()

    def shape(self, op: _Op, k: int = 0, outputs: bool = False) -> tuple[int, ...]:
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


def _type_name(code: int) -> str:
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


def _parse(data: bytes, name: str) -> _Model:
    """Read the parts of the model the check needs through ``tflite``, validating every index on the way."""
    if len(data) < 8:
        raise InvalidModelError(f"{name} is not a TFLite model: only {len(data)} bytes")
    if data[4:8] != b"TFL3":
        raise InvalidModelError(f"{name} is not a TFLite model: FlatBuffer identifier {bytes(data[4:8])!r}, "
                                "expected b'TFL3'")
    try:
        with _guarded("the model"):
            return _read(data)
    except _Malformed as e:
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None


def _read(data: bytes) -> _Model:
    tflite = _tflite()
    g = _Budget(len(data))
    names = _enum_names("BuiltinOperator")
    with _guarded("the model table"):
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
                raise _Malformed(f"buffer {i} lies at offset {offset} (+{ext_size} bytes), outside the file")
            arr = np.frombuffer(data, np.uint8, count=ext_size, offset=offset)
        return arr

    buffers = g.distinct(model.BuffersLength(), model.Buffers, buffer, "the buffers") or [empty]
    n_subgraphs = model.SubgraphsLength()
    if not n_subgraphs:
        raise _Malformed("it has no subgraph")
    g.charge(n_subgraphs, 4, "the subgraphs")
    with _guarded("the main subgraph"):
        sg = model.Subgraphs(0)

    def tensor(i: int, t: Any) -> _Tensor:
        shape = g.ints(t.ShapeAsNumpy(), f"the shape of tensor {i}")
        if any(d < 0 for d in shape):
            raise _Malformed(f"tensor {i} has a negative dimension {_dims(list(shape))}")
        b = t.Buffer()
        if b >= len(buffers):
            raise _Malformed(f"tensor {i} refers to buffer {b} of {len(buffers)}")
        sig = g.ints(t.ShapeSignatureAsNumpy(), f"the shape signature of tensor {i}") or None
        return _Tensor(i, g.text(t.Name()) or f"tensor_{i}", t.Type(), shape, sig, b, t)

    tensors = g.distinct(sg.TensorsLength(), sg.Tensors, tensor, "the tensors")

    def indices(what: str, idx: tuple[int, ...], allow_optional: bool) -> tuple[int, ...]:
        for j in idx:
            if not (-1 if allow_optional else 0) <= j < len(tensors):
                raise _Malformed(f"{what} refers to tensor {j} of {len(tensors)}")
        return idx

    def operator(i: int, o: Any) -> _Op:
        oi = o.OpcodeIndex()
        if oi >= len(opcodes):
            raise _Malformed(f"operator {i} uses operator code {oi} of {len(opcodes)}")
        code, op_name, version, custom = opcodes[oi]
        ins = indices(f"operator {i}", g.ints(o.InputsAsNumpy(), f"the inputs of operator {i}"), True)
        outs = indices(f"operator {i}", g.ints(o.OutputsAsNumpy(), f"the outputs of operator {i}"), False)
        return _Op(i, code, op_name, version, custom, ins, outs, _options(o))

    ops = g.distinct(sg.OperatorsLength(), sg.Operators, operator, "the operators")
    with _guarded("the subgraph inputs and outputs"):
        ins = g.ints(sg.InputsAsNumpy(), "the subgraph inputs")
        outs = g.ints(sg.OutputsAsNumpy(), "the subgraph outputs")
    return _Model(g, schema_version, opcodes, tensors, buffers, ops, indices("the subgraph inputs", ins, False),
                  indices("the subgraph outputs", outs, False), n_subgraphs)


def _compiled(model: str | os.PathLike[str] | bytes) -> _Model:
    data = model if isinstance(model, bytes) else _read_file(Path(model))
    return _parse(data, "compiled model" if isinstance(model, bytes) else Path(model).name)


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
    rule: str = ""  # the documentation line behind the status (see RULES and edgetpu_facts)
    custom: str | None = None
    outputs: tuple[str, ...] = ()  # names of all output tensors (``output`` is the first)

    @property
    def on_edgetpu(self) -> bool:
        return self.status == MAPPED

    @property
    def label(self) -> str:
        """The op name, with the custom code for custom ops (how golden placements are compared)."""
        return f"CUSTOM:{self.custom}" if self.op == "CUSTOM" else self.op

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "op": self.op, "custom": self.custom, "version": self.version,
                "status": self.status, "on_edgetpu": self.on_edgetpu, "reason": self.reason, "hint": self.hint,
                "output": self.output, "rule": self.rule}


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
    off_chip_min_param_bytes: int = 0  # what any layer-wise packing must stream: max(0, params - budget)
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
        """The first operation that cannot be mapped for its own reasons (not for depending on the CPU)."""
        return None if self.cut_index is None else self.ops[self.cut_index]

    def placement(self) -> dict[str, bool]:
        """Output tensor name -> whether the emulation computes it on the Edge TPU (compare with
        :func:`compiled_placement`)."""
        return {name: r.on_edgetpu for r in self.ops for name in r.outputs}

    def cpu_ops(self) -> Counter[str]:
        """The multiset of operations left on the CPU, labelled as in a compiled model (golden tests)."""
        return Counter(r.label for r in self.ops if not r.on_edgetpu)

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
            "off_chip_min_param_bytes": self.off_chip_min_param_bytes,
            "caching_model": facts.CACHING_MODEL,
            "partition_rule": facts.DOC_PARTITION,
            "on_chip_budget_bytes": self.on_chip_budget_bytes,
            "on_chip_remaining_bytes": self.on_chip_remaining_bytes,
            "model_param_bytes": self.model_param_bytes,
            "largest_activation_bytes": self.largest_activation_bytes,
            "operators": self.operators,
            "cut": None if cut is None else cut.to_dict(),
            "cpu_ops": dict(sorted(self.cpu_ops().items())),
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
                f"Model compiled successfully in {self.elapsed_ms:.0f} ms (emulated: analysed, nothing was "
                "compiled).",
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
                    "Model successfully compiled (emulated) but not all operations are supported by the Edge "
                    "TPU. A "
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
        lines += self._cut_lines()
        if self.changes:
            lines.append("What to change:")
            lines += [f"  - {c}" for c in self.changes]
        if self.warnings:
            lines.append("Warnings:")
            lines += [f"  - {w}" for w in self.warnings]
        lines += ["", *self._real_lines(), "", "What this emulation cannot promise:"]
        lines += [f"  - {x}" for x in LIMITATIONS]
        return "\n".join(lines) + "\n"

    def _cut_lines(self) -> list[str]:
        """Where the graph is cut, what depends on the cut, and what maps after it in file order."""
        cut = self.cut
        if cut is None:
            return []
        later = self.ops[cut.index + 1:]
        dependent = sum(r.status == SUBGRAPH for r in self.ops)
        after_mapped = sum(r.on_edgetpu for r in later)
        where = f" (output '{cut.output}')" if cut.output else ""
        lines = [f"Graph cut: the Edge TPU subgraph stops at operation #{cut.index} {cut.label} v{cut.version}"
                 f"{where}: {cut.status}: {cut.reason}. The {dependent} operation(s) that depend on a CPU "
                 f"operation run on the CPU too; {after_mapped} later operation(s) that do not depend on one "
                 "still map."]
        own = [r for r in later if not r.on_edgetpu and r.status != SUBGRAPH]
        if own:
            lines.append("Also on the CPU for their own reasons: " + ", ".join(
                f"#{r.index} {r.label} ({r.status})" for r in own[:8]) + (" ..." if len(own) > 8 else ""))
        return lines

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

Verdict = tuple[str, str, str]  # (status, reason, what to change)
_OK: Verdict = (MAPPED, "", "")


def _nbytes(t: _Tensor) -> int:
    return math.prod(t.shape) * _ITEMSIZE.get(t.type, 1) if t.shape else _ITEMSIZE.get(t.type, 1)


MAX_DIMS_SHOWN = 8  # a report line names at most this many dimensions (a hostile file has millions)


def _dims(shape) -> str:
    """``[1, 28, 28, 1]``, or the first MAX_DIMS_SHOWN dimensions and the count: the report stays bounded."""
    shape = list(shape)
    if len(shape) <= MAX_DIMS_SHOWN:
        return str(shape)
    return f"[{', '.join(map(str, shape[:MAX_DIMS_SHOWN]))}, ... ({len(shape):,} dimensions)]"


def _bad_rank(shape: tuple[int, ...]) -> bool:
    """Edge TPU rule: with more than 3 dimensions, only the 3 innermost may exceed 1."""
    return len(shape) > 3 and any(d != 1 for d in shape[:-3])


def _non_unit(shape: tuple[int, ...]) -> int:
    return sum(d != 1 for d in shape)


def _axes(values: Iterable[int], rank: int) -> set[int]:
    return {v + rank if v < 0 else v for v in values}


Check = Callable[["_Model", "_Op"], "Verdict | None"]  # a documented constraint: a refusal, or None


@dataclass(frozen=True)
class Rule:
    """The documented constraint of one supported operation: ``check`` returns a refusal or None."""

    op: str
    doc: str  # the line of Coral's supported-operations table it implements (edgetpu_facts.SUPPORTED_OPS)
    check: Check | None = None


RULES: dict[str, Rule] = {}


def _rule(*ops: str) -> Callable[[Check], Check]:
    """Register ``fn`` as the rule of ``ops``; its documentation line comes from ``SUPPORTED_OPS``."""
    def register(fn: Check) -> Check:
        for op in ops:
            if op in RULES:
                raise RuntimeError(f"two rules for {op}")
            RULES[op] = Rule(op, facts.SUPPORTED_OPS[op], fn)
        return fn
    return register


def _refuse(op: _Op, reason: str, hint: str, status: str = UNSPECIFIED) -> Verdict:
    return status, reason, f"{op.name}: {hint}"


@_rule("AVERAGE_POOL_2D", "MAX_POOL_2D")
def _pool(m: _Model, op: _Op) -> Verdict | None:
    act = op.opt("Pool2DOptions", "FusedActivationFunction", 0)
    if act:
        return _refuse(op, f"it has a fused {_ACTIVATION_NAMES.get(act, act)} activation",
                       "apply the activation before the pooling (fused into the convolution), not after")
    return None


@_rule("CONCATENATION")
def _concat(m: _Model, op: _Op) -> Verdict | None:
    act = op.opt("ConcatenationOptions", "FusedActivationFunction", 0)
    if act:
        return _refuse(op, f"it has a fused {_ACTIVATION_NAMES.get(act, act)} activation",
                       "apply the activation before the concatenation")
    consts = [t for t in op.inputs if t >= 0 and m.const(t)]
    if consts and (len(op.inputs) != 2 or not all(_all_zero(m, t) for t in consts)):
        return _refuse(op, "a constant input is allowed only with exactly 2 inputs and all zeros",
                       "concatenate activations only (or a single all-zero constant)")
    return None


@_rule("CONV_2D", "DEPTHWISE_CONV_2D")
def _conv(m: _Model, op: _Op) -> Verdict | None:
    kind = "Conv2DOptions" if op.name == "CONV_2D" else "DepthwiseConv2DOptions"
    dw, dh = op.opt(kind, "DilationWFactor", 1), op.opt(kind, "DilationHFactor", 1)
    if dw != dh:
        return _refuse(op, f"dilation differs in x ({dw}) and y ({dh})", "use the same dilation in x and y")
    return None


@_rule("FULLY_CONNECTED")
def _fully_connected(m: _Model, op: _Op) -> Verdict | None:
    if op.opt("FullyConnectedOptions", "WeightsFormat", 0) != 0:
        return _refuse(op, "its weights use a shuffled (non-default) format", "use the default weight format")
    out = m.shape(op, outputs=True)
    if out and math.prod(out[:-1]) > 1:
        return _refuse(op, f"its output {_dims(list(out))} is 2-D (more than one row)",
                       "run it with batch 1 (output [1, N]), or express it as a 1x1 CONV_2D")
    return None


@_rule("MEAN", "SUM", "REDUCE_MAX", "REDUCE_MIN")
def _reduce(m: _Model, op: _Op) -> Verdict | None:
    shape = m.shape(op)
    axes = _axes(m.const_ints(op.inputs[1]) or [], len(shape)) if len(op.inputs) > 1 else set()
    if len(shape) >= 2 and 0 in axes:
        return _refuse(op, "it reduces over the batch axis", "reduce over the spatial or channel axes only")
    if op.name == "MEAN" and shape and (len(shape) - 1) in axes and shape[-1] % facts.MEAN_Z_MULTIPLE:
        return _refuse(op, f"MEAN over the channel axis needs a multiple of {facts.MEAN_Z_MULTIPLE} channels, "
                       f"not {shape[-1]}", "pad the channels to a multiple of 4 or reduce over other axes")
    return None


@_rule("PAD")
def _pad(m: _Model, op: _Op) -> Verdict | None:
    pads = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
    if pads and len(m.shape(op)) >= 2 and any(pads[:2]):
        return _refuse(op, "it pads the batch axis", "pad the spatial or channel axes only")
    return None


@_rule("PACK")
def _pack(m: _Model, op: _Op) -> Verdict | None:
    out_rank = len(m.shape(op, outputs=True))
    axis = op.opt("PackOptions", "Axis", 0)
    if out_rank >= 2 and (axis + out_rank if axis < 0 else axis) == 0:
        return _refuse(op, "it packs along the batch axis", "pack along a spatial or channel axis")
    return None


@_rule("SPLIT")
def _split(m: _Model, op: _Op) -> Verdict | None:
    shape = m.shape(op, 1)
    axes = _axes(m.const_ints(op.inputs[0]) or [], len(shape)) if op.inputs else set()
    if len(shape) >= 2 and 0 in axes:
        return _refuse(op, "it splits the batch axis", "split along a spatial or channel axis")
    return None


@_rule("PRELU")
def _prelu(m: _Model, op: _Op) -> Verdict | None:
    alpha = m.shape(op, 1)
    if _non_unit(alpha) > 1:
        return _refuse(op, f"its alpha has shape {_dims(list(alpha))}, not 1-D", "use a per-channel (1-D) alpha")
    return None


@_rule("RESIZE_BILINEAR", "RESIZE_NEAREST_NEIGHBOR")
def _resize(m: _Model, op: _Op) -> Verdict | None:
    kind = "ResizeBilinearOptions" if op.name == "RESIZE_BILINEAR" else "ResizeNearestNeighborOptions"
    if op.opt(kind, "HalfPixelCenters", False):
        return _refuse(op, "it uses half_pixel_centers (TF 2.x resize), which the compiler does not map",
                       "resize with half_pixel_centers=False (tf.compat.v1.image.resize_* or "
                       "align_corners=True), or move it past the cut", status=VERSION)
    src, dst = m.shape(op), m.shape(op, outputs=True)
    if len(src) >= 3 and len(dst) >= 3:
        factors = [o / i for i, o in zip(src[-3:-1], dst[-3:-1], strict=True) if i > 0]
        if factors and max(factors) > facts.RESIZE_MAX_UPSCALE:
            return _refuse(op, f"it upsamples {list(src[-3:-1])} -> {list(dst[-3:-1])} (x{max(factors):.3g}); "
                           f"the emulation assumes the compiler keeps upscales above x{facts.RESIZE_MAX_UPSCALE} "
                           "on the CPU for precision (the real compiler did so for DeepLab's x33)",
                           "upsample in steps of x2 (or with TRANSPOSE_CONV), or past the cut")
    out_bytes = _nbytes(m.tensors[op.outputs[0]]) if op.outputs else 0
    if out_bytes >= facts.RESIZE_MAX_OUTPUT_BYTES:
        return _refuse(op, f"its output is {format_size(out_bytes)}; the emulation assumes resizes to "
                       f"{format_size(facts.RESIZE_MAX_OUTPUT_BYTES)} or more stay on the CPU (edgetpu #31)",
                       "resize a smaller tensor (fewer channels or a lower resolution)")
    return None


@_rule("SOFTMAX")
def _softmax(m: _Model, op: _Op) -> Verdict | None:
    shape = m.shape(op)
    if _non_unit(shape) > 1:
        return _refuse(op, f"its input {_dims(list(shape))} is not 1-D", "apply SOFTMAX to a 1-D vector ([1, N])")
    if shape and math.prod(shape) > facts.SOFTMAX_MAX_ELEMENTS:
        return _refuse(op, f"its input has {math.prod(shape)} elements (at most "
                       f"{facts.SOFTMAX_MAX_ELEMENTS:,})", "apply SOFTMAX to fewer elements, or past the cut")
    return None


@_rule("SQUEEZE")
def _squeeze(m: _Model, op: _Op) -> Verdict | None:
    shape = m.shape(op)
    dims = _axes(m.budget.ints(op.opt("SqueezeOptions", "SqueezeDimsAsNumpy", 0), "the squeeze dims"),
                 len(shape))
    if not dims:
        dims = {i for i, d in enumerate(shape) if d == 1}
    leading = next((i for i, d in enumerate(shape) if d != 1), len(shape))  # length of the leading run of 1s
    if dims and max(dims) >= leading:
        return _refuse(op, f"it squeezes axes {_dims(sorted(dims))} of {_dims(list(shape))}, not only leading 1s",
                       "squeeze only unit dimensions that precede every non-unit one (or use RESHAPE)")
    return None


@_rule("STRIDED_SLICE")
def _strided_slice(m: _Model, op: _Op) -> Verdict | None:
    strides = m.const_ints(op.inputs[3]) if len(op.inputs) > 3 else None
    if strides and any(s != 1 for s in strides):
        return _refuse(op, f"its strides {strides} are not all 1", "use strides of 1 (or SLICE)")
    if op.opt("StridedSliceOptions", "EllipsisMask", 0) or op.opt("StridedSliceOptions", "NewAxisMask", 0):
        return _refuse(op, "it uses an ellipsis or new-axis mask", "use plain begin/end/strides")
    return None


@_rule("TRANSPOSE")
def _transpose(m: _Model, op: _Op) -> Verdict | None:
    shape = m.shape(op)
    perm = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
    moved = [p for p in (perm or []) if 0 <= p < len(shape) and shape[p] != 1]
    if perm is None or moved != sorted(moved):
        return _refuse(op, "TRANSPOSE that moves non-unit dimensions: real compilers disagree on mapping it "
                       "(#193, #317), so the emulation assumes it stays on the CPU",
                       "keep one layout (NHWC) through the robot side so no transpose is needed")
    return None


for _name, _doc in facts.SUPPORTED_OPS.items():  # the ops whose documentation lists no constraint
    RULES.setdefault(_name, Rule(_name, _doc))


def _all_zero(m: _Model, t: int) -> bool:
    tensor, raw = m.tensors[t], m.const_bytes(t)
    if tensor.type in _EIGHT_BIT:
        vals = raw.view(np.int8 if tensor.type == _INT8 else np.uint8)
        return bool(np.all(vals == m.zero_point(t)))
    return not raw.any()


class _Judge:
    """Applies the model-level requirements and the per-operation rules to one parsed model."""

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
        skip = set(facts.SHAPE_INPUTS.get(op.name, ()))
        ins = [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and not self.m.const(t)]
        return ins + list(op.outputs)

    def data_constants(self, op: _Op) -> list[int]:
        """Constant inputs that are parameters (weights, biases, constant operands), not shapes or axes."""
        skip = set(facts.SHAPE_INPUTS.get(op.name, ()))
        return [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and self.m.const(t)]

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

    def is_edge(self, op: _Op) -> bool:
        return self.is_input_edge(op) or self.is_output_edge(op)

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
            lo_hi = facts.OP_VERSIONS.get(op_name)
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
                            f"tensor '{t.name}' has dynamic dimensions {_dims(list(sig))}; the Edge TPU needs static "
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
        """Why the compiler would say "Model not quantized" (float, dynamic-range or float16 models), or None.

        Custom ops are left out: they run on the CPU whatever their types, so a TFLite_Detection_PostProcess
        with uint8 inputs, uint8 anchors and float outputs does not make a uint8 SSD a dynamic-range model.
        """
        m, integer_ops = self.m, 0
        for op in m.ops:
            if self.is_edge(op) or op.name == "CUSTOM":
                continue
            if op.name == "DEQUANTIZE" and op.inputs and op.inputs[0] >= 0 and m.const(op.inputs[0]):
                return (f"operation #{op.index} DEQUANTIZE turns constant weights into float (a float16 or "
                        "weights-only model); use full-integer post-training quantization with a "
                        "representative dataset")
            acts = [m.tensors[t] for t in self.activations(op)]
            if any(t.type in _FLOATS for t in acts):
                if any(m.tensors[w].type in _EIGHT_BIT for w in self.data_constants(op)):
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
    def judge(self, op: _Op) -> tuple[str, str, str, str]:
        """(status, reason, what to change, documentation line) for one operation on its own merits, as if
        nothing before it ran on the CPU."""
        m, name = self.m, op.name
        if self.is_input_edge(op):
            return (UNSPECIFIED, "it quantizes the float model input, which runs on the CPU",
                    "QUANTIZE (float input): give the model int8/uint8 input (inference_input_type) to skip "
                    "this CPU step", facts.DOC_QUANTIZED)
        if self.is_output_edge(op):
            return (DATA_TYPE, "it dequantizes to the float model output, which runs on the CPU",
                    "DEQUANTIZE (float output): give the model int8/uint8 output (inference_output_type) to "
                    "skip this CPU step", facts.DOC_QUANTIZED)
        if name == "CUSTOM":
            if op.custom == EDGETPU_CUSTOM_OP:
                return (NOT_SUPPORTED, "this model is already compiled for the Edge TPU",
                        "check the model before compiling it, not the *_edgetpu.tflite output", facts.DOC_SUPPORTED)
            return NOT_SUPPORTED, f"custom operation '{op.custom}'", facts.HINTS["CUSTOM"], facts.DOC_SUPPORTED
        rule = RULES.get(name)
        if rule is None:
            return (NOT_SUPPORTED, f"{name} is not among the Edge TPU's supported operations",
                    f"{name}: {facts.HINTS.get(name, facts.GENERIC_HINT)}", facts.DOC_SUPPORTED)
        generic = self._generic(op)
        if generic is not None:
            return generic
        verdict = rule.check(m, op) if rule.check is not None else None
        return (*verdict, rule.doc) if verdict is not None else (*_OK, rule.doc)

    def _generic(self, op: _Op) -> tuple[str, str, str, str] | None:
        """The model requirements every supported operation must meet (models-intro#model-requirements)."""
        m, name = self.m, op.name
        top = facts.MAPPED_OP_VERSIONS.get(name)
        if top is not None and op.version > top:
            return (VERSION, f"{name} version {op.version} (the Edge TPU maps versions up to {top}; v3 of a "
                    "resize means half_pixel_centers)", f"{name}: convert so that it keeps version <= {top}",
                    facts.SUPPORTED_OPS[name])
        for k in facts.SHAPE_INPUTS.get(name, ()):
            if k < len(op.inputs) and op.inputs[k] >= 0 and not m.const(op.inputs[k]):
                if name == "RESHAPE" and op.outputs and m.tensors[op.outputs[0]].shape:
                    continue  # the converter often keeps a computed shape input; the output shape is static
                t = m.tensors[op.inputs[k]]
                return (UNSPECIFIED, f"input '{t.name}' (a shape/axis/index operand) is not constant",
                        f"{name}: make its shape/axis operands constants (static shapes, fixed batch size)",
                        facts.DOC_STATIC)
        for k in facts.WEIGHT_INPUTS.get(name, ()):
            if k < len(op.inputs) and op.inputs[k] >= 0 and not m.const(op.inputs[k]):
                t = m.tensors[op.inputs[k]]
                return (UNSPECIFIED, f"its weights/bias '{t.name}' are not constant",
                        f"{name}: the Edge TPU needs constant parameters; multiply by constant weights",
                        facts.DOC_CONSTANT)
        lstm = name in facts.LSTM_OPS
        for t_idx in self.activations(op):
            t = m.tensors[t_idx]
            if t.type not in _EIGHT_BIT and not (lstm and t.type == _INT16):
                return (DATA_TYPE, f"tensor '{t.name}' is {_type_name(t.type)}; the Edge TPU computes in "
                        "int8/uint8", f"{name}: quantize it to int8 (full-integer quantization)",
                        facts.DOC_QUANTIZED)
        if not lstm:
            bias = facts.BIAS_INPUT.get(name)
            for t_idx in self.data_constants(op):
                t = m.tensors[t_idx]
                ok = {_INT32} if bias is not None and bias < len(op.inputs) and op.inputs[bias] == t_idx \
                    else _EIGHT_BIT
                if t.type not in ok:
                    return (DATA_TYPE, f"constant '{t.name}' is {_type_name(t.type)}",
                            f"{name}: weights must be int8/uint8 and biases int32 (full-integer quantization)",
                            facts.DOC_QUANTIZED)
        for t_idx in self.activations(op):
            t = m.tensors[t_idx]
            if _bad_rank(t.shape):
                return (RANK, f"tensor '{t.name}' has shape {_dims(list(t.shape))}",
                        f"{name}: keep tensors at most 3-D, or 4-D with a leading 1 (batch 1)", facts.DOC_RANK)
        return None


def _partition(m: _Model, judge: _Judge) -> tuple[list[OpResult], int | None]:
    """One verdict per op in execution order, partitioned by data dependency (``facts.DOC_PARTITION``): an op
    runs on the CPU when it cannot be mapped or reads a tensor a CPU op wrote; the float-input QUANTIZE and
    float-output DEQUANTIZE edges run on the CPU without pulling their neighbours along."""
    results: list[OpResult] = []
    on_cpu: dict[int, int] = {}  # tensor -> the CPU op that wrote it
    cut: int | None = None
    for op in m.ops:
        status, reason, hint, doc = judge.judge(op)
        output = m.tensors[op.outputs[0]].name if op.outputs else ""
        edge = judge.is_edge(op)
        if not edge:
            dep = next((t for t in op.inputs if t in on_cpu), None)
            if status == MAPPED and dep is not None:
                status, hint, doc = SUBGRAPH, "", facts.DOC_PARTITION
                reason = (f"it reads '{m.tensors[dep].name}', written by operation #{on_cpu[dep]} on the CPU, "
                          "and the compiler makes a single Edge TPU subgraph")
            elif status != MAPPED and cut is None:
                cut = op.index
            if status != MAPPED:
                on_cpu.update(dict.fromkeys(op.outputs, op.index))
        results.append(OpResult(op.index, op.name, op.version, status, reason, hint, output, doc, op.custom,
                                tuple(m.tensors[t].name for t in op.outputs)))
    return results, cut


def _analyse(m: _Model, report: CheckReport) -> None:
    """Fill ``report``: model-level rejections first (as the compiler meets them), else the partition, the
    parameter split and the warnings."""
    judge = _Judge(m)
    report.model_param_bytes = sum(len(b) for b in m.buffers[1:])
    findings = judge.fatal_findings(report.model_name)
    if findings:
        report.fatal = findings[0][0]
        report.fatal_details = [f"{line}: {detail}" for line, detail, _ in findings]
        report.fatal_log = findings[0][2]
        report.changes = list(dict.fromkeys(detail for _, detail, _ in findings))
        return
    report.ops, report.cut_index = _partition(m, judge)
    report.changes = list(dict.fromkeys(r.hint for r in report.ops if r.hint))
    _cache(m, judge, report)
    _warn(m, report)


def _cache(m: _Model, judge: _Judge, report: CheckReport) -> None:
    """Parameters of the Edge TPU subgraph, cached per layer, all or nothing (``facts.CACHING_MODEL``)."""
    seen: set[int] = set()
    on_chip = off_chip = largest = 0
    for op, res in zip(m.ops, report.ops, strict=True):
        if not res.on_edgetpu:
            continue
        layer = 0
        for t in judge.data_constants(op):
            b = m.tensors[t].buffer
            if b not in seen:
                seen.add(b)
                layer += len(m.buffers[b])
        if on_chip + layer <= report.on_chip_budget_bytes:
            on_chip += layer
        else:
            off_chip += layer
        for t in judge.activations(op):
            largest = max(largest, _nbytes(m.tensors[t]))
    report.on_chip_param_bytes, report.off_chip_param_bytes = on_chip, off_chip
    report.param_bytes = on_chip + off_chip
    report.off_chip_min_param_bytes = max(0, report.param_bytes - report.on_chip_budget_bytes)
    report.largest_activation_bytes = largest


def _warn(m: _Model, report: CheckReport) -> None:
    room = ON_CHIP_SRAM_BYTES - report.on_chip_param_bytes
    if report.largest_activation_bytes > room:
        report.warnings.append(
            f"the largest activation on the Edge TPU is {format_size(report.largest_activation_bytes)}, more "
            f"than the {format_size(room)} of on-chip memory left after cached parameters; the real compiler "
            "may fail with 'Compilation failed due to large activation tensors in model.' or an internal error; "
            "reduce the input resolution or the channels before the cut")
    if report.off_chip_param_bytes:
        report.warnings.append(
            f"{format_size(report.off_chip_param_bytes)} of parameters do not fit the "
            f"{format_size(report.on_chip_budget_bytes)} on-chip budget and would stream from host memory on "
            f"every inference (slower); with whole layers cached first-fit in execution order (an assumed "
            f"order), any packing streams at least {format_size(report.off_chip_min_param_bytes)}; shrink the "
            "robot side or raise --budget-mib if the real compiler offers more room")
    if any(r.on_edgetpu and r.op.startswith("RESIZE_") for r in report.ops):
        report.warnings.append(
            f"RESIZE_BILINEAR/RESIZE_NEAREST_NEIGHBOR map here up to x{facts.RESIZE_MAX_UPSCALE} upsampling and "
            f"{format_size(facts.RESIZE_MAX_OUTPUT_BYTES)} outputs; the real compiler's size/precision limit is "
            "not public, so it may keep them on the CPU")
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


def _read_file(path: Path) -> bytes:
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


def _printable(name: str) -> str:
    """The model name with control characters escaped, so that an error about it stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in name)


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
        name = _printable(model_name or "model.tflite")
    else:
        path = Path(model)
        name = _printable(model_name or path.name)
        data = _read_file(path)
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
    from tasknet_edge.store.artifacts import ensure_writable_dir

    ensure_writable_dir(out_dir)
    log_path, json_path = report_paths(report, out_dir)
    write_text(log_path, report.to_log())
    write_json(json_path, report.to_dict())
    return log_path, json_path
