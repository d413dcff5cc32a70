"""The emulated Edge TPU compiler check: placement against the real compiler's own output on Coral's models
(tests/data/coral), known verdicts on real converter output, each rule on hand-built FlatBuffers, the log
layout, the real-compiler path (with a fake compiler), and fuzzing for robustness."""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tasknet_edge.check import facts, reader
from tasknet_edge.check.emulator import check_model
from tasknet_edge.check.facts import (
    DATA_TYPE,
    MAPPED,
    NOT_SUPPORTED,
    RANK,
    SUBGRAPH,
    UNSPECIFIED,
    VERSION,
    format_size,
)
from tasknet_edge.check.reader import InvalidModelError, compiled_cpu_ops, compiled_placement
from tasknet_edge.check.real_compiler import parse_compiler_output
from tasknet_edge.check.report import RULE_SET, CheckReport, write_report
from tasknet_edge.check.rules import RULES
from tasknet_edge.errors import UserError

CORAL = Path(__file__).parent / "data" / "coral"
SHARED_CORAL = Path(__file__).resolve().parents[2] / "shared" / "coral-golden"  # more pairs, when present


def _golden_pairs() -> list[Path]:
    """Every model with a compiled twin: the shipped pairs, then ../shared/coral-golden's (a name shipped here
    wins), as benchmarks/golden_agreement.py reads them."""
    from tasknet_edge.benchmarks.golden_agreement import golden_models

    dirs = [d for d in (CORAL, SHARED_CORAL) if d.is_dir()]
    return [model for model, twin in golden_models(dirs) if twin is not None]


GOLDEN_PAIRS = _golden_pairs()
DEEPLAB = CORAL / "deeplabv3_mnv2_pascal_quant.tflite"
SSD_HEAD = CORAL / "tools__ssd_mobilenet_v1_coco_quant_postprocess_head_layers.tflite"

FLOAT32, FLOAT16, INT32, UINT8, INT8 = 0, 1, 2, 3, 9

# --- hand-built FlatBuffers: one rule per model, no TensorFlow needed ------------------------------------


@dataclass
class T:
    """A tensor spec for :func:`build`; ``data`` makes it a constant."""

    shape: tuple[int, ...]
    type: int = INT8
    data: bytes | None = None
    name: str = ""
    signature: tuple[int, ...] | None = None
    zero_point: int = 0


def build(tensors: list[T], ops: list[dict[str, Any]], inputs: list[int], outputs: list[int],
          schema_version: int = 3, repeat_first_tensor: int = 0, share_shapes: bool = False) -> bytes:
    """A minimal TFLite model written with the ``tflite`` package's own builder functions."""
    import flatbuffers
    import tflite

    b = flatbuffers.Builder(1024)

    def ivec(values: Any, dtype: Any = np.int32) -> int:
        return b.CreateNumpyVector(np.asarray(values, dtype=dtype))

    buffers = [None] + [t.data for t in tensors if t.data is not None]
    buf_offs = []
    for data in buffers:
        vec = b.CreateNumpyVector(np.frombuffer(data, np.uint8)) if data else None
        tflite.BufferStart(b)
        if vec is not None:
            tflite.BufferAddData(b, vec)
        buf_offs.append(tflite.BufferEnd(b))
    t_offs, next_buf, shapes = [], 1, {}
    for i, t in enumerate(tensors):
        name = b.CreateString(t.name or f"t{i}")
        if t.shape not in shapes or not share_shapes:
            shapes[t.shape] = ivec(t.shape)
        shape = shapes[t.shape]
        sig = ivec(t.signature) if t.signature is not None else None
        scale, zp = ivec([0.05], np.float32), ivec([t.zero_point], np.int64)
        tflite.QuantizationParametersStart(b)
        tflite.QuantizationParametersAddScale(b, scale)
        tflite.QuantizationParametersAddZeroPoint(b, zp)
        quant = tflite.QuantizationParametersEnd(b)
        tflite.TensorStart(b)
        tflite.TensorAddShape(b, shape)
        tflite.TensorAddType(b, t.type)
        tflite.TensorAddName(b, name)
        if t.type in (INT8, UINT8):
            tflite.TensorAddQuantization(b, quant)
        if sig is not None:
            tflite.TensorAddShapeSignature(b, sig)
        if t.data is not None:
            tflite.TensorAddBuffer(b, next_buf)
            next_buf += 1
        t_offs.append(tflite.TensorEnd(b))
    codes: list[tuple[str, int, str | None]] = []
    for op in ops:
        key = (op["op"], op.get("version", 1), op.get("custom"))
        if key not in codes:
            codes.append(key)
    code_offs = []
    for name, version, custom in codes:
        cc = b.CreateString(custom) if custom else None
        num = getattr(tflite.BuiltinOperator, name)
        tflite.OperatorCodeStart(b)
        tflite.OperatorCodeAddDeprecatedBuiltinCode(b, min(num, 127))
        tflite.OperatorCodeAddBuiltinCode(b, num)
        tflite.OperatorCodeAddVersion(b, version)
        if cc is not None:
            tflite.OperatorCodeAddCustomCode(b, cc)
        code_offs.append(tflite.OperatorCodeEnd(b))
    op_offs = []
    for op in ops:
        opts = None
        if "options" in op:
            kind, fields = op["options"]
            values = {k: ivec(v) if isinstance(v, list) else v for k, v in fields.items()}
            getattr(tflite, f"{kind}Start")(b)
            for k, v in values.items():
                getattr(tflite, f"{kind}Add{k}")(b, v)
            opts = (getattr(tflite.BuiltinOptions, kind), getattr(tflite, f"{kind}End")(b))
        ins, outs = ivec(op["inputs"]), ivec(op["outputs"])
        tflite.OperatorStart(b)
        tflite.OperatorAddOpcodeIndex(b, codes.index((op["op"], op.get("version", 1), op.get("custom"))))
        tflite.OperatorAddInputs(b, ins)
        tflite.OperatorAddOutputs(b, outs)
        if opts:
            tflite.OperatorAddBuiltinOptionsType(b, opts[0])
            tflite.OperatorAddBuiltinOptions(b, opts[1])
        op_offs.append(tflite.OperatorEnd(b))

    def table_vec(start: Any, offs: list[int]) -> int:
        start(b, len(offs))
        for o in reversed(offs):
            b.PrependUOffsetTRelative(o)
        return b.EndVector()

    t_offs = t_offs[:1] * repeat_first_tensor + t_offs
    tv, ov = table_vec(tflite.SubGraphStartTensorsVector, t_offs), table_vec(tflite.SubGraphStartOperatorsVector,
                                                                               op_offs)
    iv, outv = ivec(inputs), ivec(outputs)
    tflite.SubGraphStart(b)
    tflite.SubGraphAddTensors(b, tv)
    tflite.SubGraphAddOperators(b, ov)
    tflite.SubGraphAddInputs(b, iv)
    tflite.SubGraphAddOutputs(b, outv)
    sg = tflite.SubGraphEnd(b)
    sgv = table_vec(tflite.ModelStartSubgraphsVector, [sg])
    cv = table_vec(tflite.ModelStartOperatorCodesVector, code_offs)
    bv = table_vec(tflite.ModelStartBuffersVector, buf_offs)
    tflite.ModelStart(b)
    tflite.ModelAddVersion(b, schema_version)
    tflite.ModelAddOperatorCodes(b, cv)
    tflite.ModelAddSubgraphs(b, sgv)
    tflite.ModelAddBuffers(b, bv)
    b.Finish(tflite.ModelEnd(b), file_identifier=b"TFL3")
    return bytes(b.Output())


def w8(*shape: int, fill: int = 1) -> T:
    return T(shape, INT8, np.full(shape, fill, np.int8).tobytes())


def b32(n: int) -> T:
    return T((n,), INT32, np.zeros(n, np.int32).tobytes())


def i32(values: list[int]) -> T:
    return T((len(values),), INT32, np.asarray(values, np.int32).tobytes())


def conv_model(*, version: int = 3, dilation: tuple[int, int] = (1, 1), signature: tuple[int, ...] | None = None,
               in_type: int = INT8, weight_type: int = INT8) -> bytes:
    w = w8(4, 3, 3, 3) if weight_type == INT8 else T((4, 3, 3, 3), FLOAT32, np.zeros(108, np.float32).tobytes())
    tensors = [T((1, 8, 8, 3), in_type, signature=signature), w, b32(4), T((1, 6, 6, 4), in_type)]
    op = {"op": "CONV_2D", "version": version, "inputs": [0, 1, 2], "outputs": [3],
          "options": ("Conv2DOptions", {"DilationWFactor": dilation[0], "DilationHFactor": dilation[1]})}
    return build(tensors, [op], [0], [3])


def chain(first: dict[str, Any], out_shape: tuple[int, ...], extra: list[T] | None = None) -> bytes:
    """input [1,8,8,3] -> ``first`` (inputs refer to 0 and to ``extra`` from index 2) -> RELU."""
    tensors = [T((1, 8, 8, 3)), T(out_shape), *(extra or []), T(out_shape)]
    relu = {"op": "RELU", "inputs": [1], "outputs": [len(tensors) - 1]}
    return build(tensors, [first, relu], [0], [len(tensors) - 1])


def statuses(report: CheckReport) -> list[str]:
    return [r.status for r in report.ops]


def check(data: bytes, **kw: Any) -> CheckReport:
    return check_model(data, real_compiler=False, model_name="m.tflite", **kw)


def test_repeated_offsets_are_read_once() -> None:
    """A tensor vector that points 3,000 times at one tensor with a 3,000-long shape would make a naive reader
    build 9 M ints; each distinct table is parsed once, so it answers as fast as the same 3,000 tensors with a
    one-long shape (timed side by side in this run: a limit in seconds would depend on the machine's load)."""
    import time

    def model(dims: int) -> bytes:
        return build([T((1,) * dims), T((1, 4))], [{"op": "RELU", "inputs": [0], "outputs": [1]}], [0], [1],
                     repeat_first_tensor=3000)

    def seconds(data: bytes) -> float:
        t0 = time.perf_counter()
        _outcome(data)
        return time.perf_counter() - t0

    long, short = model(3000), model(1)
    times = [(seconds(long), seconds(short)) for _ in range(3)]
    assert min(t for t, _ in times) < 3 * min(t for _, t in times), times


def test_shared_vectors_exhaust_the_element_budget() -> None:
    """2,000 distinct tensors sharing one 3,000-long shape vector (a 150 KB file asking for 6 M ints)."""
    tensors = [T((1,) * 3000) for _ in range(2000)] + [T((1, 4))]
    data = build(tensors, [{"op": "RELU", "inputs": [0], "outputs": [2000]}], [0], [2000], share_shapes=True)
    assert len(data) < 200_000
    with pytest.raises(InvalidModelError, match="far more data than the file holds"):
        check(data)


def test_reading_stops_at_the_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(reader, "READ_DEADLINE_S", -1.0)
    data = build([T((1, 4)), T((1, 4))], [{"op": "RELU", "inputs": [0], "outputs": [1]}], [0], [1],
                 repeat_first_tensor=600)
    with pytest.raises(InvalidModelError, match="takes longer than any real model"):
        check(data)


def test_mapped_conv_and_report_keys() -> None:
    r = check(conv_model())
    assert (r.exit_code, statuses(r), r.fatal) == (0, [MAPPED], None)
    assert r.param_bytes == 108 + 16 and r.on_chip_param_bytes == r.param_bytes and r.off_chip_param_bytes == 0
    d = r.to_dict()
    for key in ("ops_total", "ops_on_edgetpu", "ops_on_cpu", "param_bytes", "on_chip_param_bytes",
                "off_chip_param_bytes", "verdict", "fatal", "operators", "exit_code", "emulated", "rule_set"):
        assert key in d
    assert d["emulated"] is True and d["real_compiler"] is None and d["verdict"] == "mapped"
    assert d["operators"] == [{"op": "CONV_2D", "count": 1, "status": MAPPED}]
    json.dumps(d)


@pytest.mark.parametrize(("data", "fatal", "log_line"), [
    (conv_model(version=6), "Model could not be parsed",
     "ERROR: Didn't find op for builtin opcode 'CONV_2D' version '6'."),
    (conv_model(in_type=FLOAT32), "Model not quantized", "Model not quantized"),
    (conv_model(in_type=FLOAT32, weight_type=INT8), "Model not quantized", "Model not quantized"),
    (conv_model(signature=(1, -1, -1, 3)), "Compilation failed: Model failed in Tflite interpreter",
     "Compilation failed!"),
    (build([T((1, 4), FLOAT32), T((4, 4), FLOAT16, np.zeros(16, np.float16).tobytes()),
            T((4, 4), FLOAT32), T((1, 4), FLOAT32)],
           [{"op": "DEQUANTIZE", "version": 2, "inputs": [1], "outputs": [2]},
            {"op": "FULLY_CONNECTED", "inputs": [0, 2, -1], "outputs": [3]}], [0], [3]),
     "Model not quantized", "Model not quantized"),
    (build([T((1, 4)), T((1, 4))], [{"op": "RELU", "inputs": [0], "outputs": [1]}], [0], [1], schema_version=2),
     "Model could not be parsed",
     "ERROR: Model provided is schema version 2 not equal to supported version 3."),
], ids=["op-version", "float", "dynamic-range", "dynamic-shape", "float16-weights", "schema"])
def test_fatal_rejections(data: bytes, fatal: str, log_line: str) -> None:
    r = check(data)
    assert r.exit_code == 2 and r.fatal == fatal and r.verdict == "rejected"
    assert r.ops_on_edgetpu == 0 and r.operators == []
    log = r.to_log()
    assert log_line in log and "Invalid model: m.tflite" in log or "Compilation failed!" in log


def test_dynamic_batch_only_is_a_warning() -> None:
    r = check(conv_model(signature=(-1, 8, 8, 3)))
    assert r.exit_code == 0 and any("dynamic batch" in w for w in r.warnings)


@pytest.mark.parametrize(("data", "expected"), [
    (conv_model(dilation=(2, 1)), UNSPECIFIED),
    (conv_model(dilation=(2, 2)), MAPPED),
    (chain({"op": "MAX_POOL_2D", "inputs": [0], "outputs": [1],
            "options": ("Pool2DOptions", {"FusedActivationFunction": 1, "FilterWidth": 2, "FilterHeight": 2})},
           (1, 4, 4, 3)), UNSPECIFIED),
    (chain({"op": "MEAN", "version": 2, "inputs": [0, 2], "outputs": [1]}, (1, 1, 1, 3), [i32([1, 2])]), MAPPED),
    (chain({"op": "MEAN", "version": 2, "inputs": [0, 2], "outputs": [1]}, (1, 8, 8, 1), [i32([3])]),
     UNSPECIFIED),  # over z with 3 channels (not a multiple of 4)
    (chain({"op": "MEAN", "version": 2, "inputs": [0, 2], "outputs": [1]}, (8, 8, 3), [i32([0])]), UNSPECIFIED),
    (chain({"op": "PAD", "version": 2, "inputs": [0, 2], "outputs": [1]}, (1, 10, 10, 3),
           [T((4, 2), INT32, np.array([[0, 0], [1, 1], [1, 1], [0, 0]], np.int32).tobytes())]), MAPPED),
    (chain({"op": "PAD", "version": 2, "inputs": [0, 2], "outputs": [1]}, (3, 8, 8, 3),
           [T((4, 2), INT32, np.array([[1, 1], [0, 0], [0, 0], [0, 0]], np.int32).tobytes())]), RANK),
    (chain({"op": "CONCATENATION", "inputs": [0, 2], "outputs": [1], "options": ("ConcatenationOptions",
                                                                               {"Axis": 3})},
           (1, 8, 8, 6), [T((1, 8, 8, 3), INT8, bytes(192))]), MAPPED),
    (chain({"op": "CONCATENATION", "inputs": [0, 2], "outputs": [1], "options": ("ConcatenationOptions",
                                                                               {"Axis": 3})},
           (1, 8, 8, 6), [w8(1, 8, 8, 3, fill=5)]), UNSPECIFIED),
    (chain({"op": "SQUEEZE", "inputs": [0], "outputs": [1], "options": ("SqueezeOptions", {"SqueezeDims": [0]})},
           (8, 8, 3)), MAPPED),
    (chain({"op": "STRIDED_SLICE", "version": 2, "inputs": [0, 2, 3, 4], "outputs": [1]}, (1, 4, 8, 3),
           [i32([0, 0, 0, 0]), i32([1, 8, 8, 3]), i32([1, 2, 1, 1])]), UNSPECIFIED),
    (chain({"op": "TRANSPOSE", "version": 2, "inputs": [0, 2], "outputs": [1]}, (1, 3, 8, 8),
           [i32([0, 3, 1, 2])]), UNSPECIFIED),
    (chain({"op": "SOFTMAX", "version": 2, "inputs": [0], "outputs": [1]}, (1, 8, 8, 3)), UNSPECIFIED),
    (chain({"op": "HARD_SWISH", "inputs": [0], "outputs": [1]}, (1, 8, 8, 3)), NOT_SUPPORTED),
    (chain({"op": "CUSTOM", "custom": "MyOp", "inputs": [0], "outputs": [1]}, (1, 8, 8, 3)), NOT_SUPPORTED),
    (chain({"op": "RESHAPE", "inputs": [0, 2], "outputs": [1]}, (1, 2, 4, 8, 3), [i32([1, 2, 4, 8, 3])]), RANK),
    (chain({"op": "ADD", "version": 2, "inputs": [0, 2], "outputs": [1]}, (1, 8, 8, 3),
           [T((1, 8, 8, 3), INT32)]), DATA_TYPE),
], ids=["dilation-differs", "dilation-same", "pool-fused-relu", "mean-hw", "mean-z-not-4", "mean-batch",
        "pad-hw", "pad-batch-makes-rank-4", "concat-const-zero", "concat-const-nonzero", "squeeze-leading", "stride-2",
        "transpose-moves", "softmax-3d", "hard-swish", "custom", "rank-5", "int32-activation"])
def test_per_op_rules(data: bytes, expected: str) -> None:
    r = check(data)
    assert r.ops[0].status == expected, r.ops[0]
    if expected == MAPPED:
        assert r.exit_code == 0 and r.cut is None
    else:
        assert r.exit_code == 1 and r.cut is not None and r.cut.index == 0
        assert all(x.status in (SUBGRAPH, expected) for x in r.ops[1:])  # after the cut
        assert r.ops[0].hint and r.ops[0].reason


@pytest.mark.parametrize(("rows", "status"), [(1, MAPPED), (4, UNSPECIFIED)])
def test_fully_connected_batch_one_maps_more_rows_do_not(rows: int, status: str) -> None:
    data = build([T((rows, 16)), w8(10, 16), b32(10), T((rows, 10))],
                 [{"op": "FULLY_CONNECTED", "version": 4, "inputs": [0, 1, 2], "outputs": [3]}], [0], [3])
    assert check(data).ops[0].status == status


def test_float_io_edges_run_on_cpu_without_cutting() -> None:
    """QUANTIZE of a float input and DEQUANTIZE to a float output are CPU ops at the edges, not a cut."""
    tensors = [T((1, 8, 8, 3), FLOAT32), T((1, 8, 8, 3)), w8(4, 3, 3, 3), b32(4), T((1, 6, 6, 4)),
               T((1, 6, 6, 4), FLOAT32)]
    ops = [{"op": "QUANTIZE", "inputs": [0], "outputs": [1]},
           {"op": "CONV_2D", "version": 3, "inputs": [1, 2, 3], "outputs": [4]},
           {"op": "DEQUANTIZE", "version": 2, "inputs": [4], "outputs": [5]}]
    r = check(build(tensors, ops, [0], [5]))
    assert statuses(r) == [UNSPECIFIED, MAPPED, DATA_TYPE]
    assert r.cut is None and r.exit_code == 1 and (r.ops_on_edgetpu, r.ops_on_cpu) == (1, 2)


def test_budget_streams_whole_layers() -> None:
    """Caching is per layer, all or nothing: a 124-byte layer (108 weights + 16 bias) does not fit 100 bytes,
    so all of it streams, and the report gives the least any packing must stream."""
    r = check(conv_model(), on_chip_budget_bytes=100)
    assert r.exit_code == 1 and r.ops_on_cpu == 0
    assert (r.on_chip_param_bytes, r.off_chip_param_bytes, r.off_chip_min_param_bytes) == (0, 124, 24)
    assert "Off-chip memory used for streaming uncached model parameters: 124.00B" in r.to_log()
    assert "all or nothing" in r.to_dict()["caching_model"]


def test_a_later_smaller_layer_is_still_cached() -> None:
    """First fit in execution order: a big first layer streams, the small second one is cached."""
    tensors = [T((1, 16)), w8(64, 16), b32(64), T((1, 64)), w8(4, 64), b32(4), T((1, 4))]
    ops = [{"op": "FULLY_CONNECTED", "version": 4, "inputs": [0, 1, 2], "outputs": [3]},
           {"op": "FULLY_CONNECTED", "version": 4, "inputs": [3, 4, 5], "outputs": [6]}]
    r = check(build(tensors, ops, [0], [6]), on_chip_budget_bytes=1000)
    assert (r.on_chip_param_bytes, r.off_chip_param_bytes) == (4 * 64 + 16, 64 * 16 + 256)
    assert r.off_chip_min_param_bytes == r.param_bytes - 1000


def test_large_activation_warns() -> None:
    tensors = [T((1, 1024, 1024, 9)), T((1, 1024, 1024, 9))]
    r = check(build(tensors, [{"op": "RELU", "inputs": [0], "outputs": [1]}], [0], [1]))
    assert r.exit_code == 0 and r.largest_activation_bytes == 9 * 2**20
    assert any("large activation" in w for w in r.warnings)


@pytest.mark.parametrize(("budget"), [0, -1, 9 * 2**20, float("nan"), True])
def test_bad_budget_is_a_user_error(budget: Any) -> None:
    with pytest.raises(UserError, match="budget"):
        check(conv_model(), on_chip_budget_bytes=budget)


@pytest.mark.parametrize("what", ["opcode", "tensor", "buffer"])
def test_out_of_range_indices_are_rejected(what: str) -> None:
    """Index fields are checked against their tables instead of being trusted."""
    with pytest.raises(InvalidModelError, match="refers to|uses operator code"):
        model = chain({"op": "HARD_SWISH", "inputs": [0], "outputs": [1]}, (1, 8, 8, 3)) if what == "opcode" \
            else conv_model()
        check(_set_field(model, what))


def _set_field(data: bytes, what: str) -> bytes:
    """Rewrite one index inside a valid model to 99 (beyond its table), at the position tflite reads it from."""
    import tflite

    sg = tflite.Model.GetRootAs(data, 0).Subgraphs(0)
    if what == "opcode":  # the second op's opcode index (1); a 0 is not stored
        tab = sg.Operators(sg.OperatorsLength() - 1)._tab
        pos = tab.Pos + tab.Offset(4)
    elif what == "tensor":  # the first input of the first op
        tab = sg.Operators(0)._tab
        pos = tab.Vector(tab.Offset(6))
    else:  # the buffer of tensor 1 (the weights)
        tab = sg.Tensors(1)._tab
        pos = tab.Pos + tab.Offset(8)
    out = bytearray(data)
    out[pos:pos + 4] = (99).to_bytes(4, "little")
    return bytes(out)


def test_format_size_matches_the_compiler() -> None:
    assert [format_size(x) for x in (0, 512, 1024, 7.75 * 1024, 6.86 * 2**20)] == \
        ["0.00B", "512.00B", "1.00KiB", "7.75KiB", "6.86MiB"]


# --- golden: the real compiler's own placement on Coral's models -----------------------------------------


def _twin(model: Path) -> Path:
    return model.with_name(f"{model.stem}_edgetpu.tflite")


def test_golden_pairs_are_shipped() -> None:
    assert {p.name for p in GOLDEN_PAIRS} >= {DEEPLAB.name,
                                              "posenet__posenet_mobilenet_v1_075_481_641_quant_decoder.tflite"}
    if SHARED_CORAL.is_dir():  # the classifier pairs are read from there, not shipped
        assert {p.name for p in GOLDEN_PAIRS} >= {"mobilenet_v2_1.0_224_quant.tflite",
                                                  "mobilenet_edgetpu_0.75_224_post_training_quant.tflite"}


@pytest.mark.parametrize("model", GOLDEN_PAIRS, ids=lambda p: f"{p.parent.name}/{p.stem[:24]}")
def test_golden_cpu_placement_matches_the_real_compiler(model: Path) -> None:
    """The multiset of CPU ops, and where each tensor the compiled file still shows is computed, agree with
    what the real edgetpu_compiler produced (every op of X_edgetpu.tflite but edgetpu-custom-op)."""
    r = check_model(model, real_compiler=False)
    assert r.fatal is None
    assert r.cpu_ops() == compiled_cpu_ops(_twin(model))
    real_at, ours = compiled_placement(_twin(model)), r.placement()
    shared = [name for name in real_at if name in ours]
    assert shared and {n: ours[n] for n in shared} == {n: real_at[n] for n in shared}


def test_deeplab_keeps_an_independent_op_after_the_cut_on_the_edgetpu() -> None:
    """The real compiler mapped ops that come after its first unmapped op in file order but do not read its
    output (DeepLab's 'aspp0' CONV_2D after the 1x1 -> 33x33 RESIZE_BILINEAR); the emulation does too."""
    real_at = compiled_placement(_twin(DEEPLAB))
    r = check_model(DEEPLAB, real_compiler=False)
    assert r.cut is not None and r.cut.op == "RESIZE_BILINEAR" and r.cut.status == UNSPECIFIED
    assert real_at[r.cut.output] is False  # the real compiler left the cut on the CPU too
    later_on_tpu = [x for x in r.ops[r.cut.index + 1:] if x.on_edgetpu]
    assert later_on_tpu and all(real_at.get(x.output, True) for x in later_on_tpu)
    assert any(real_at.get(x.output) is True for x in later_on_tpu)  # visible as an edgetpu-custom-op output
    dependent = [x for x in r.ops if x.status == SUBGRAPH]
    assert dependent and all(real_at.get(x.output, False) is False for x in dependent)
    log = r.to_log()
    assert f"stops at operation #{r.cut.index} RESIZE_BILINEAR" in log
    assert f"{len(later_on_tpu)} later operation(s) that do not depend on one still map" in log


def test_uint8_ssd_head_compiles_with_the_postprocess_on_the_cpu() -> None:
    """A custom op with uint8 inputs (and uint8 anchors) and float outputs does not make the model
    'dynamic range': the real compiler compiles the SSD head and leaves the custom op on the CPU."""
    r = check_model(SSD_HEAD, real_compiler=False)
    assert r.fatal is None and r.exit_code == 1
    assert r.cpu_ops() == Counter({"CUSTOM:TFLite_Detection_PostProcess": 1})
    assert r.ops[-1].status == NOT_SUPPORTED and r.ops_on_edgetpu == r.ops_total - 1


def test_golden_agreement_benchmark_counts_every_pair(tmp_path: Path) -> None:
    from tasknet_edge.benchmarks import golden_agreement as ga

    rows = [ga.compare(m, t) for m, t in ga.golden_models([d for d in (CORAL, SHARED_CORAL) if d.is_dir()])]
    pairs = [r for r in rows if r["real_cpu_ops"] is not None]
    assert len(pairs) == len(GOLDEN_PAIRS) and all(r["agrees"] for r in rows), rows


@pytest.mark.skipif(not SHARED_CORAL.is_dir(), reason=f"{SHARED_CORAL} is absent (pairs not shipped here)")
def test_requantizing_quantize_ops_map_as_in_the_real_compiler() -> None:
    """MobileNet-EdgeTPU's uint8 -> int8 input QUANTIZE and int8 -> uint8 output QUANTIZE are inside the
    real compiler's edgetpu-custom-op; the emulation maps both (the only golden QUANTIZEs that are not a
    float input edge)."""
    model = SHARED_CORAL / "mobilenet_edgetpu_0.75_224_post_training_quant.tflite"
    r = check_model(model, real_compiler=False)
    quantize = [x for x in r.ops if x.op == "QUANTIZE"]
    assert [x.index for x in quantize] == [0, r.ops_total - 1] and all(x.on_edgetpu for x in quantize)
    assert compiled_cpu_ops(_twin(model)) == Counter() == r.cpu_ops()


def test_explain_follows_a_dependency_back_to_the_cut() -> None:
    """DeepLab's second CONV_2D after the cut: on the CPU because it reads the CONCATENATION, which reads the
    align_corners 1x1 -> 33x33 resize the real compiler also left on the CPU."""
    from tasknet_edge.check.explanation import explain, format_explanation

    r = check_model(DEEPLAB, real_compiler=False)
    e = explain(r, 66)
    assert e["where"] == "the CPU" and e["status"] == SUBGRAPH and not e["is_cut"]
    assert [(x["index"], x["op"]) for x in e["chain"]] == [(65, "CONCATENATION"), (63, "RESIZE_BILINEAR")]
    assert [a["name"] for a in e["assumptions"]] == ["partition", "resize-grid"]
    assert all(a["derived_from"] for a in e["assumptions"])
    text = format_explanation(e)
    assert "#66 CONV_2D" in text and "<- #63 RESIZE_BILINEAR" in text and "emulated" in text
    cut = explain(r, 63)
    assert cut["is_cut"] and cut["chain"] == [] and "resize-grid" in cut["why"]
    mapped = explain(r, 64)  # 'aspp0': after the cut in file order, independent of it
    assert mapped["where"] == "the Edge TPU" and mapped["inputs_from"] == "#60 CONV_2D (on the Edge TPU)"


def test_explain_a_float_input_edge_and_a_bad_index() -> None:
    from tasknet_edge.check.explanation import explain

    tensors = [T((1, 8, 8, 3), FLOAT32), T((1, 8, 8, 3)), T((1, 8, 8, 3))]
    ops = [{"op": "QUANTIZE", "inputs": [0], "outputs": [1]}, {"op": "RELU", "inputs": [1], "outputs": [2]}]
    r = check(build(tensors, ops, [0], [2]))
    edge = explain(r, 0)
    assert edge["where"] == "the CPU" and [a["name"] for a in edge["assumptions"]] == ["quantize"]
    assert explain(r, 1)["where"] == "the Edge TPU" and explain(r, 1)["inputs_from"].startswith("#0 QUANTIZE")
    with pytest.raises(UserError, match="has 2 operations; valid: 0 to 1"):
        explain(r, 2)


def test_cli_explain_prints_one_operation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = _cli([str(DEEPLAB), "--out", str(tmp_path / "o"), "--explain", "63"], monkeypatch, tmp_path)
    assert res.exit_code == 1 and res.stdout.startswith("Operation #63 RESIZE_BILINEAR"), res.output
    assert "assumption 'resize-grid'" in res.stdout
    bad = _cli([str(DEEPLAB), "--out", str(tmp_path / "bad"), "--explain", "71"], monkeypatch, tmp_path)
    assert bad.exit_code == 2 and "valid: 0 to 70" in bad.output and not (tmp_path / "bad").exists()
    js = _cli([str(DEEPLAB), "--out", str(tmp_path / "o"), "--explain", "66", "--json"], monkeypatch, tmp_path)
    assert json.loads(js.stdout)["chain"][-1]["index"] == 63


def test_every_assumption_names_its_source_and_every_named_one_exists() -> None:
    """The report lists each assumption with what it was derived from; every rule reason that applies one
    names an assumption that exists."""
    names = [n for n, _, _ in facts.ASSUMPTIONS]
    assert len(names) == len(set(names)) and all(src and st for _, st, src in facts.ASSUMPTIONS)
    r = check_model(DEEPLAB, real_compiler=False)
    assert [a["name"] for a in r.to_dict()["assumptions"]] == names
    assert "What it assumes where Coral's documentation is silent" in r.to_log()
    source = "".join(p.read_text() for p in Path(facts.__file__).parent.glob("*.py"))
    assert set(re.findall(r"assumption '([a-z-]+)'", source)) <= set(names)


def test_a_compiled_model_is_not_checked_as_a_model() -> None:
    r = check_model(_twin(DEEPLAB), real_compiler=False)
    assert r.ops[0].status == NOT_SUPPORTED and "already compiled" in r.ops[0].reason


# --- partition, resize, squeeze, custom ops: hand-built ------------------------------------------------


def test_an_op_that_does_not_read_a_cpu_output_still_maps() -> None:
    """input -> HARD_SWISH (CPU); input -> CONV_2D (after it in the file, independent) maps; CONCATENATION of
    both reads a CPU output and follows it to the CPU."""
    tensors = [T((1, 8, 8, 3)), T((1, 8, 8, 3)), w8(3, 1, 1, 3), b32(3), T((1, 8, 8, 3)), T((1, 8, 8, 6))]
    ops = [{"op": "HARD_SWISH", "inputs": [0], "outputs": [1]},
           {"op": "CONV_2D", "version": 3, "inputs": [0, 2, 3], "outputs": [4]},
           {"op": "CONCATENATION", "inputs": [1, 4], "outputs": [5],
            "options": ("ConcatenationOptions", {"Axis": 3})}]
    r = check(build(tensors, ops, [0], [5]))
    assert statuses(r) == [NOT_SUPPORTED, MAPPED, SUBGRAPH] and r.cut is not None and r.cut.index == 0
    assert "operation #0" in r.ops[2].reason and r.ops[2].rule == facts.DOC_PARTITION
    assert "1 later operation(s) that do not depend on one still map" in r.to_log()
    # a dependency verdict has its one reason and no change of its own to suggest (the cut's hint says it)
    name = r.ops[0].output
    assert r.ops[2].reason == (f"it reads '{name}', written by operation #0 on the CPU, and the compiler makes a "
                               "single Edge TPU subgraph (assumption 'partition')")
    assert r.ops[2].hint == "" and r.changes == [r.ops[0].hint]


def test_an_op_with_no_outputs_names_no_output_tensor() -> None:
    tensors = [T((1, 8, 8, 3)), T((1, 8, 8, 3))]
    ops = [{"op": "RELU", "inputs": [0], "outputs": [1]}, {"op": "RELU", "inputs": [1], "outputs": []}]
    r = check(build(tensors, ops, [0], [1]))
    assert [(x.output, x.outputs) for x in r.ops] == [(r.ops[0].outputs[0], r.ops[0].outputs), ("", ())]
    assert r.ops[0].output


def _resize(op: str, src: tuple[int, ...], dst: tuple[int, ...], version: int = 1, **options: Any) -> bytes:
    kind = "ResizeBilinearOptions" if op == "RESIZE_BILINEAR" else "ResizeNearestNeighborOptions"
    tensors = [T(src), i32(list(dst[1:3])), T(dst)]
    return build(tensors, [{"op": op, "version": version, "inputs": [0, 1], "outputs": [2],
                            "options": (kind, options)}], [0], [2])


@pytest.mark.parametrize(("data", "expected"), [
    (_resize("RESIZE_BILINEAR", (1, 8, 8, 3), (1, 16, 16, 3)), MAPPED),
    (_resize("RESIZE_NEAREST_NEIGHBOR", (1, 8, 8, 3), (1, 16, 16, 3), version=2), MAPPED),
    (_resize("RESIZE_BILINEAR", (1, 1, 1, 8), (1, 33, 33, 8), AlignCorners=True), UNSPECIFIED),  # DeepLab's
    (_resize("RESIZE_BILINEAR", (1, 8, 8, 3), (1, 16, 16, 3), version=3, HalfPixelCenters=True), VERSION),
    (_resize("RESIZE_NEAREST_NEIGHBOR", (1, 8, 8, 3), (1, 16, 16, 3), version=3), VERSION),
    (_resize("RESIZE_BILINEAR", (1, 256, 256, 32), (1, 512, 512, 32)), UNSPECIFIED),  # 8 MiB output, #31
], ids=["bilinear-x2", "nearest-x2", "x33", "half-pixel-centers", "nearest-v3", "8mib-output"])
def test_resize_limits(data: bytes, expected: str) -> None:
    r = check(data)
    assert r.ops[0].status == expected, r.ops[0]
    assert r.ops[0].rule.startswith("RESIZE_")
    if expected == MAPPED:
        assert any("RESIZE_BILINEAR/RESIZE_NEAREST_NEIGHBOR map here" in w for w in r.warnings)


def _resize_row(op: str, hw_in: tuple[int, int], hw_out: tuple[int, int], channels: int, align: bool,
                half_pixel: bool) -> bytes:
    return _resize(op, (1, *hw_in, channels), (1, *hw_out, channels), version=3 if half_pixel else 1,
                   AlignCorners=align, HalfPixelCenters=half_pixel)


@pytest.mark.parametrize("row", facts.RESIZE_EVIDENCE, ids=lambda r: r[0][:40])
def test_resize_rule_reproduces_every_evidence_row(row: tuple[Any, ...]) -> None:
    """Each published or real-compiler observation the resize rule rests on, rebuilt as a model: the rule
    must place it where the real compiler did."""
    _source, op, hw_in, hw_out, channels, align, half_pixel, where = row
    r = check(_resize_row(op, hw_in, hw_out, channels, align, half_pixel))
    assert ("edgetpu" if r.ops[0].on_edgetpu else "cpu") == where, r.ops[0]


@pytest.mark.parametrize(("op", "hw_in", "hw_out", "channels", "align", "expected"), [
    ("RESIZE_BILINEAR", (16, 16), (32, 32), 8, False, MAPPED),  # x2: the common upsampling
    ("RESIZE_BILINEAR", (1, 1), (33, 33), 256, False, MAPPED),  # x33, integer: the old "above x8" guess refused
    ("RESIZE_BILINEAR", (1, 1), (33, 33), 256, True, UNSPECIFIED),  # DeepLab's: no span on a 1-pixel axis
    ("RESIZE_BILINEAR", (17, 17), (33, 33), 8, True, MAPPED),  # align_corners, spans 16 -> 32
    ("RESIZE_BILINEAR", (16, 16), (32, 32), 8, True, UNSPECIFIED),  # align_corners, spans 15 -> 31
    ("RESIZE_BILINEAR", (20, 20), (30, 30), 8, False, UNSPECIFIED),  # x1.5
    ("RESIZE_BILINEAR", (32, 32), (16, 16), 8, False, MAPPED),  # integer downscale
    ("RESIZE_BILINEAR", (30, 30), (20, 20), 8, False, UNSPECIFIED),  # x2/3
    ("RESIZE_BILINEAR", (33, 33), (33, 33), 21, True, MAPPED),  # identity (DeepLab's op 68 shape)
    ("RESIZE_BILINEAR", (33, 33), (513, 513), 8, True, MAPPED),  # x16 on the grid, 2 MiB
    ("RESIZE_BILINEAR", (33, 33), (513, 513), 21, True, UNSPECIFIED),  # the same at 5.3 MiB (DeepLab's op 69)
    ("RESIZE_BILINEAR", (64, 64), (128, 128), 256, False, MAPPED),  # exactly 4 MiB
    ("RESIZE_BILINEAR", (64, 64), (128, 128), 257, False, UNSPECIFIED),  # 4 MiB + 16 KiB
    ("RESIZE_NEAREST_NEIGHBOR", (20, 20), (40, 40), 128, False, MAPPED),
    ("RESIZE_NEAREST_NEIGHBOR", (1, 1), (33, 33), 16, True, UNSPECIFIED),
], ids=lambda v: str(v).replace(" ", ""))
def test_resize_rule_per_hypothesis(op: str, hw_in: tuple[int, int], hw_out: tuple[int, int], channels: int,
                                    align: bool, expected: str) -> None:
    """One model per hypothesis the rule makes, scale, size and flags varied: integer grid scales (both
    ways, with and without align_corners) map, off-grid ones do not, and the output size caps both."""
    r = check(_resize_row(op, hw_in, hw_out, channels, align, False))
    assert r.ops[0].status == expected, r.ops[0]
    if expected != MAPPED:
        assert "assumption 'resize-" in r.ops[0].reason


def _segmentation_model() -> bytes:
    """The structure of a MobileNet-EdgeTPU DeepLab on city scenes: a backbone at 33x33, an image-pooling
    branch upsampled x33 from 1x1 (no align_corners), a decoder x2 nearest resize with align_corners, and the
    final 19-class upscale to 513x513 (4.77 MiB) before ARG_MAX."""
    tensors = [T((1, 65, 65, 3)), w8(16, 3, 3, 3), b32(16), T((1, 33, 33, 16)),  # 0-3 input, stem conv
               T((1, 1, 1, 16)), w8(16, 1, 1, 16), b32(16), T((1, 1, 1, 16)),  # 4-7 pool, 1x1 conv
               i32([33, 33]), T((1, 33, 33, 16)), T((1, 33, 33, 32)),  # 8-10 image-pool resize, concat
               w8(19, 1, 1, 32), b32(19), T((1, 33, 33, 19)),  # 11-13 logits
               i32([65, 65]), T((1, 65, 65, 19)), i32([513, 513]), T((1, 513, 513, 19)),  # 14-17 resizes
               i32([3]), T((1, 513, 513), INT32)]  # 18-19 arg-max
    conv = {"op": "CONV_2D", "version": 3, "options": ("Conv2DOptions", {"StrideW": 2, "StrideH": 2})}
    ops = [{**conv, "inputs": [0, 1, 2], "outputs": [3]},
           {"op": "AVERAGE_POOL_2D", "inputs": [3], "outputs": [4],
            "options": ("Pool2DOptions", {"FilterWidth": 33, "FilterHeight": 33})},
           {"op": "CONV_2D", "version": 3, "inputs": [4, 5, 6], "outputs": [7]},
           {"op": "RESIZE_BILINEAR", "inputs": [7, 8], "outputs": [9],
            "options": ("ResizeBilinearOptions", {"AlignCorners": False})},
           {"op": "CONCATENATION", "inputs": [3, 9], "outputs": [10],
            "options": ("ConcatenationOptions", {"Axis": 3})},
           {"op": "CONV_2D", "version": 3, "inputs": [10, 11, 12], "outputs": [13]},
           {"op": "RESIZE_NEAREST_NEIGHBOR", "version": 2, "inputs": [13, 14], "outputs": [15],
            "options": ("ResizeNearestNeighborOptions", {"AlignCorners": True})},
           {"op": "RESIZE_BILINEAR", "inputs": [15, 16], "outputs": [17],
            "options": ("ResizeBilinearOptions", {"AlignCorners": True})},
           {"op": "ARG_MAX", "inputs": [17, 18], "outputs": [19]}]
    return build(tensors, ops, [0], [19])


def test_segmentation_resizes_of_several_scales_leave_only_the_final_upscale_on_the_cpu() -> None:
    """Real compiler 16 on a cityscapes MobileNet-EdgeTPU DeepLab (a pair not held here, compared op by op)
    left exactly the final large RESIZE_BILINEAR and ARG_MAX on the CPU and mapped its smaller resizes;
    DeepLab-pascal's pair keeps its align_corners 1x1 -> 33x33 on the CPU (test_resize_rule_per_hypothesis)."""
    r = check(_segmentation_model())
    assert r.cpu_ops() == Counter({"RESIZE_BILINEAR": 1, "ARG_MAX": 1}), [(x.op, x.status) for x in r.ops]
    assert r.cut is not None and r.cut.index == 7 and "resize-size" in r.cut.reason
    resizes = [x for x in r.ops if x.op.startswith("RESIZE_")]
    assert [x.on_edgetpu for x in resizes] == [True, True, False]


def _pose_model() -> bytes:
    """A pose network's shape: a uint8 camera input requantized to int8 by QUANTIZE, a conv backbone (CONV_2D,
    DEPTHWISE_CONV_2D, ADD, an x2 RESIZE_BILINEAR, LOGISTIC heatmaps), and a post-processing head the Edge TPU
    cannot run (ARG_MAX, FLOOR_DIV, CAST, DEQUANTIZE and float arithmetic)."""
    tensors = [T((1, 32, 32, 3), UINT8, zero_point=128), T((1, 32, 32, 3)),  # 0-1 input, requantized
               w8(8, 3, 3, 3), b32(8), T((1, 16, 16, 8)),  # 2-4 conv
               w8(1, 3, 3, 8), b32(8), T((1, 16, 16, 8)), T((1, 16, 16, 8)),  # 5-8 depthwise, add
               i32([32, 32]), T((1, 32, 32, 8)), T((1, 32, 32, 8)),  # 9-11 resize, logistic
               i32([3]), T((1, 32, 32), INT32), i32([4]), T((1, 32, 32), INT32),  # 12-15 arg-max, floor-div
               T((1, 32, 32), FLOAT32), T((1, 32, 32, 8), FLOAT32),  # 16-17 cast, dequantize
               T((1,), FLOAT32, np.float32([0.5]).tobytes()), T((1, 32, 32, 8), FLOAT32)]  # 18-19 mul
    ops = [{"op": "QUANTIZE", "inputs": [0], "outputs": [1]},
           {"op": "CONV_2D", "version": 3, "inputs": [1, 2, 3], "outputs": [4],
            "options": ("Conv2DOptions", {"StrideW": 2, "StrideH": 2})},
           {"op": "DEPTHWISE_CONV_2D", "version": 3, "inputs": [4, 5, 6], "outputs": [7]},
           {"op": "ADD", "inputs": [4, 7], "outputs": [8]},
           {"op": "RESIZE_BILINEAR", "inputs": [8, 9], "outputs": [10]},
           {"op": "LOGISTIC", "inputs": [10], "outputs": [11]},
           {"op": "ARG_MAX", "inputs": [11, 12], "outputs": [13]},
           {"op": "FLOOR_DIV", "inputs": [13, 14], "outputs": [15]},
           {"op": "CAST", "inputs": [15], "outputs": [16]},
           {"op": "DEQUANTIZE", "inputs": [11], "outputs": [17]},
           {"op": "MUL", "inputs": [17, 18], "outputs": [19]}]
    return build(tensors, ops, [0], [16, 19])


def test_pose_model_requantized_uint8_input_maps_with_its_backbone() -> None:
    """A QUANTIZE that requantizes the uint8 input to int8 maps (Coral's table lists QUANTIZE; the
    MobileNet-EdgeTPU pair maps exactly this op; real compiler 16 maps a pose model's backbone behind it):
    only the head runs on the CPU."""
    r = check(_pose_model())
    assert r.fatal is None
    assert [x.on_edgetpu for x in r.ops[:6]] == [True] * 6, [(x.op, x.status, x.reason) for x in r.ops]
    assert r.cpu_ops() == Counter({"ARG_MAX": 1, "FLOOR_DIV": 1, "CAST": 1, "DEQUANTIZE": 1, "MUL": 1})
    assert r.cut is not None and r.cut.op == "ARG_MAX"


@pytest.mark.parametrize(("shape", "dims", "out", "expected"), [
    ((1, 1, 1, 16), [1, 2], (1, 16), MAPPED),  # pool-then-squeeze
    ((1, 1, 1, 16), [], (16,), MAPPED),
    ((1, 1, 1, 16), [-3, -2], (1, 16), MAPPED),
    ((1, 8, 1, 3), [2], (1, 8, 3), UNSPECIFIED),
    ((1, 8, 1, 3), [], (8, 3), UNSPECIFIED),
])
def test_squeeze_of_leading_ones(shape: tuple[int, ...], dims: list[int], out: tuple[int, ...],
                                 expected: str) -> None:
    data = build([T(shape), T(out)], [{"op": "SQUEEZE", "inputs": [0], "outputs": [1],
                                       "options": ("SqueezeOptions", {"SqueezeDims": dims})}], [0], [1])
    assert check(data).ops[0].status == expected


def test_custom_op_with_int_inputs_and_float_outputs_is_not_dynamic_range() -> None:
    tensors = [T((1, 8), UINT8), T((1, 8), UINT8), T((8,), UINT8, bytes(range(8))), T((1, 8), FLOAT32)]
    ops = [{"op": "RELU", "inputs": [0], "outputs": [1]},
           {"op": "CUSTOM", "custom": "TFLite_Detection_PostProcess", "inputs": [1, 2], "outputs": [3]}]
    r = check(build(tensors, ops, [0], [3]))
    assert r.fatal is None and r.exit_code == 1 and statuses(r) == [MAPPED, NOT_SUPPORTED]


def test_every_supported_op_has_one_rule_citing_its_documentation_line() -> None:
    assert set(RULES) == set(facts.SUPPORTED_OPS)
    for name, rule in RULES.items():
        assert rule.op == name and rule.doc == facts.SUPPORTED_OPS[name] and rule.doc.startswith(name)
    assert "HARD_SWISH" not in RULES and "ARG_MAX" not in RULES
    constrained = {n for n, r in RULES.items() if r.check is not None}
    assert constrained >= {"CONV_2D", "RESIZE_BILINEAR", "SQUEEZE", "SOFTMAX", "CONCATENATION"}
    assert all("no constraints" in RULES[n].doc for n in set(RULES) - constrained - {"LSTM", "RESHAPE",
                                                                                              "UNIDIRECTIONAL_SEQUENCE_LSTM"})


def test_facts_import_without_numpy_or_torch() -> None:
    code = ("import sys; sys.modules['numpy'] = sys.modules['torch'] = None; "
            "import tasknet_edge.check.facts as f; print(len(f.SUPPORTED_OPS), len(f.OP_VERSIONS))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == [str(len(facts.SUPPORTED_OPS)), str(len(facts.OP_VERSIONS))]


def test_package_exports_are_the_public_functions_and_classes() -> None:
    import types

    import tasknet_edge.check as pkg

    for name in pkg.__all__:
        assert not isinstance(getattr(pkg, name), types.ModuleType), name
    assert pkg.check_model is check_model


def test_log_says_emulated_on_the_compiled_lines() -> None:
    log = check(chain({"op": "HARD_SWISH", "inputs": [0], "outputs": [1]}, (1, 8, 8, 3))).to_log()
    compiled = [ln for ln in log.splitlines() if "compiled successfully" in ln or "successfully compiled" in ln]
    assert len(compiled) == 2 and all("(emulated" in ln for ln in compiled)
    assert re.search(r"^Model compiled successfully in \d+ ms \(emulated", log, re.M)
    assert log.count("Model successfully compiled (emulated) but not all operations") == 1


# --- real converter output (TensorFlow, built once per session) ----------------------------------------


@pytest.fixture(scope="session")
def tf_models(shared_tmp: Path) -> dict[str, Path]:
    """Tiny Keras models converted once per run (shared by the pytest-xdist workers, behind a file lock):
    full int8, float, dynamic-range, LEAKY_RELU mid-graph, 5-D tensor."""
    from filelock import FileLock

    with FileLock(str(shared_tmp / "tf_models.lock")):
        return _tf_models(shared_tmp / "tf_models")


def _tf_models(out: Path) -> dict[str, Path]:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    names = ["cnn_int8", "cnn_uint8", "cnn_float", "dense_dynamic", "leaky_int8", "rank5_int8"]
    paths = {name: out / f"{name}.tflite" for name in names}
    if (out / ".ready").is_file():
        return paths
    tf = pytest.importorskip("tensorflow")
    L = tf.keras.layers
    out.mkdir(exist_ok=True)

    def convert(model: Any, quant: str) -> bytes:
        conv = tf.lite.TFLiteConverter.from_keras_model(model)
        if quant in ("int8", "uint8", "dynamic"):
            conv.optimizations = [tf.lite.Optimize.DEFAULT]
        if quant in ("int8", "uint8"):
            shape = [1, *model.input_shape[1:]]

            def rep() -> Any:
                rng = np.random.default_rng(0)
                for _ in range(4):
                    yield [rng.standard_normal(shape).astype(np.float32)]

            conv.representative_dataset = rep
            conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
            conv.inference_input_type = conv.inference_output_type = getattr(tf, quant)
        return conv.convert()

    def cnn() -> Any:
        return tf.keras.Sequential([L.Input((16, 16, 3), batch_size=1), L.Conv2D(8, 3, activation="relu"),
                                    L.DepthwiseConv2D(3, activation="relu6"), L.MaxPooling2D(), L.Conv2D(8, 1),
                                    L.GlobalAveragePooling2D(), L.Dense(4), L.Softmax()])

    def leaky() -> Any:
        return tf.keras.Sequential([L.Input((8, 8, 3), batch_size=1), L.Conv2D(4, 3), L.LeakyReLU(0.1),
                                    L.Conv2D(4, 3, activation="relu"), L.Reshape((64,)), L.Dense(3)])

    def rank5() -> Any:
        i = L.Input((4, 4, 8), batch_size=1)
        a = L.Reshape((2, 2, 4, 16))(L.Conv2D(16, 1)(i))
        b = L.Reshape((2, 2, 4, 16))(L.Conv2D(16, 1)(i))
        x = L.Reshape((4, 4, 32))(L.Concatenate(axis=1)([a, b]))
        return tf.keras.Model(i, L.Conv2D(4, 1)(x))

    def dense() -> Any:  # big enough (2,048 weights) for dynamic-range quantization to apply
        return tf.keras.Sequential([L.Input((64,), batch_size=1), L.Dense(32, activation="relu"), L.Dense(4)])

    for name, make, quant in [("cnn_int8", cnn, "int8"), ("cnn_uint8", cnn, "uint8"), ("cnn_float", cnn, "float"),
                              ("dense_dynamic", dense, "dynamic"), ("leaky_int8", leaky, "int8"),
                              ("rank5_int8", rank5, "int8")]:
        paths[name].write_bytes(convert(make(), quant))
    (out / ".ready").touch()
    return paths


def test_tf_int8_cnn_maps_fully(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["cnn_int8"], real_compiler=False)
    assert r.exit_code == 0, r.to_log()
    assert r.ops_total == r.ops_on_edgetpu == 7 and r.cut is None
    assert {row["op"] for row in r.operators} >= {"CONV_2D", "DEPTHWISE_CONV_2D", "FULLY_CONNECTED", "SOFTMAX"}


def test_tf_uint8_io_model_requantizes_on_the_edgetpu(tf_models: dict[str, Path]) -> None:
    """The converter's uint8 input/output (inference_input_type=tf.uint8) adds a QUANTIZE uint8 -> int8 before
    the first convolution and int8 -> uint8 after the last op: both map, as in the MobileNet-EdgeTPU pair."""
    r = check_model(tf_models["cnn_uint8"], real_compiler=False)
    quantize = [x for x in r.ops if x.op == "QUANTIZE"]
    assert quantize and quantize[0].index == 0 and r.ops[1].op == "CONV_2D", [x.op for x in r.ops]
    assert r.ops_on_edgetpu == r.ops_total and r.exit_code == 0, [(x.op, x.status) for x in r.ops]


def test_tf_float_model_is_not_quantized(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["cnn_float"], real_compiler=False)
    assert (r.exit_code, r.fatal) == (2, "Model not quantized")


def test_tf_dynamic_range_model_is_rejected(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["dense_dynamic"], real_compiler=False)
    assert r.exit_code == 2
    assert any(d.startswith("Model not quantized") and "dynamic-range" in d for d in r.fatal_details)


def test_tf_unsupported_op_cuts_the_graph(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["leaky_int8"], real_compiler=False)
    assert r.exit_code == 1
    assert [(x.op, x.status) for x in r.ops] == [
        ("CONV_2D", MAPPED), ("LEAKY_RELU", NOT_SUPPORTED), ("CONV_2D", SUBGRAPH), ("RESHAPE", SUBGRAPH),
        ("FULLY_CONNECTED", SUBGRAPH)]
    assert r.cut is not None and r.cut.op == "LEAKY_RELU"
    log = r.to_log()
    assert "stops at operation #1 LEAKY_RELU" in log and "LEAKY_RELU: use RELU/RELU6" in log


def test_tf_five_d_tensor_breaks_the_rank_rule(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["rank5_int8"], real_compiler=False)
    assert r.exit_code == 1 and r.cut is not None and r.cut.status == RANK and r.cut.op == "RESHAPE"
    # the second branch's CONV_2D comes after the cut in file order but reads only the model input: it maps;
    # the last CONV_2D reads the CPU's 5-D reshape back to 3-D, so it follows it to the CPU
    convs = [x for x in r.ops if x.op == "CONV_2D"]
    assert [c.status for c in convs] == [MAPPED, MAPPED, SUBGRAPH] and convs[1].index > r.cut.index
    assert "RESHAPE" in convs[2].reason or "reshape" in convs[2].reason


def test_tf_tiny_budget_streams(tf_models: dict[str, Path]) -> None:
    r = check_model(tf_models["cnn_int8"], on_chip_budget_bytes=64, real_compiler=False)
    assert r.exit_code == 1 and r.ops_on_cpu == 0 and r.off_chip_param_bytes > 0
    assert r.on_chip_param_bytes + r.off_chip_param_bytes == r.param_bytes


def test_log_layout(tf_models: dict[str, Path]) -> None:
    """Header, counts and the Operator/Count/Status table follow edgetpu_compiler -s."""
    r = check_model(tf_models["leaky_int8"], real_compiler=False)
    lines = r.to_log().splitlines()
    assert lines[0].startswith("EMULATION") and RULE_SET in lines[0]
    assert lines[1] == "Edge TPU Compiler version 16.0.384591198 (emulated)"
    size = r"\d+\.\d\d(MiB|KiB|B)"
    for pattern in ["Input model: leaky_int8.tflite", f"Input size: {size}",
                    f"On-chip memory used for caching model parameters: {size}",
                    f"On-chip memory remaining for caching model parameters: {size}",
                    f"Off-chip memory used for streaming uncached model parameters: {size}",
                    "Number of Edge TPU subgraphs: 1", "Total number of operations: 5",
                    "Operation log: leaky_int8_edgetpu_check.log",
                    "Number of operations that will run on Edge TPU: 1",
                    "Number of operations that will run on CPU: 4"]:
        assert any(re.fullmatch(pattern, ln) for ln in lines), pattern
    head = lines.index("Operator                       Count      Status")
    assert lines[head + 1] == ""
    rows = lines[head + 2:head + 2 + len(r.operators)]
    for row, expected in zip(rows, r.operators, strict=True):
        assert row[:31].rstrip() == expected["op"] and len(row[:31]) == 31
        assert row[31:42].rstrip() == str(expected["count"])
        assert row[42:] == expected["status"]
    assert "What this emulation cannot promise:" in lines
    # our own log reads back through the parser written for the real compiler's output
    back = parse_compiler_output("\n".join(lines), 0)
    assert (back["ops_total"], back["ops_on_edgetpu"], back["ops_on_cpu"], back["exit_code"]) == (5, 1, 4, 1)


def test_truncated_file_is_rejected(tf_models: dict[str, Path], tmp_path: Path) -> None:
    data = tf_models["cnn_int8"].read_bytes()
    bad = tmp_path / "cut.tflite"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidModelError, match="corrupt or truncated"):
        check_model(bad, real_compiler=False)


# --- CLI ------------------------------------------------------------------------------------------------


def _cli(args: list[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Any:
    from tasknet_edge.cli.main import main

    empty = tmp_path / "empty_path"
    empty.mkdir(exist_ok=True)
    monkeypatch.setenv("PATH", str(empty))  # no real edgetpu_compiler, whatever the machine has
    return CliRunner().invoke(main, ["check", *args])


def test_cli_writes_log_and_json(tf_models: dict[str, Path], tmp_path: Path,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    res = _cli([str(tf_models["leaky_int8"]), "--out", str(tmp_path / "o")], monkeypatch, tmp_path)
    assert res.exit_code == 1, res.output
    log = tmp_path / "o" / "leaky_int8_edgetpu_check.log"
    js = json.loads((tmp_path / "o" / "leaky_int8_edgetpu_check.json").read_text())
    assert log.read_text() in res.output and js["exit_code"] == 1 and js["cut"]["op"] == "LEAKY_RELU"
    res = _cli([str(tf_models["cnn_int8"]), "--out", str(tmp_path / "o"), "--json", "--budget-mib", "0.0001"],
               monkeypatch, tmp_path)
    assert res.exit_code == 1 and json.loads(res.stdout)["off_chip_param_bytes"] > 0
    res = _cli([str(tf_models["cnn_int8"]), "--out", str(tmp_path / "o")], monkeypatch, tmp_path)
    assert res.exit_code == 0


@pytest.mark.parametrize("content", [None, b"", b"not a model at all", b"\x1c\x00\x00\x00TFL3" + bytes(20)])
def test_cli_bad_files_exit_2_with_one_line(content: bytes | None, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "x.tflite"
    if content is not None:
        path.write_bytes(content)
    res = _cli([str(path)], monkeypatch, tmp_path)
    assert res.exit_code == 2
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("error: ") and "Traceback" not in res.output


def test_cli_rejects_bad_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "m.tflite"
    path.write_bytes(conv_model())
    assert _cli([str(path), "--budget-mib", "12"], monkeypatch, tmp_path).exit_code == 2


def _budget_commands() -> list[tuple[str, click.Command]]:
    """Every tasknet command (sub-commands of groups included) that takes --budget-mib."""
    from tasknet_edge.cli.main import main

    found, todo = [], [("", main)]
    while todo:
        prefix, cmd = todo.pop()
        if isinstance(cmd, click.Group):
            todo += [(f"{prefix} {name}".strip(), sub) for name, sub in cmd.commands.items()]
        elif any("--budget-mib" in p.opts for p in cmd.params):
            found.append((prefix, cmd))
    return sorted(found, key=lambda x: x[0])


def test_budget_mib_is_one_rule_in_every_command() -> None:
    """check, export and bench split accept and refuse the same --budget-mib values (0 included: refused)."""
    from tasknet_edge.cli.budget import BUDGET_MIB

    commands = _budget_commands()
    assert {name for name, _ in commands} >= {"check", "export", "bench split"}
    for name, cmd in commands:
        (param,) = [p for p in cmd.params if "--budget-mib" in p.opts]
        assert param.type is BUDGET_MIB, name
    for bad in ("0", "-1", "8.5", "nan", "inf", "x"):
        with pytest.raises(click.BadParameter, match="more than 0 and at most 8 MiB"):
            BUDGET_MIB.convert(bad, None, None)
    assert [BUDGET_MIB.convert(v, None, None) for v in ("0.0001", "6", "8")] == [0.0001, 6.0, 8.0]


def test_cli_refuses_a_zero_budget_in_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "m.tflite"
    path.write_bytes(conv_model())
    res = _cli([str(path), "--budget-mib", "0"], monkeypatch, tmp_path)
    assert res.exit_code == 2 and "--budget-mib" in res.output and not (tmp_path / "m_edgetpu_check.log").exists()


def test_cli_help_states_the_exit_code_convention(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = _cli(["--help"], monkeypatch, tmp_path)
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    for needle in ("0: every operation maps", "1: some operations run on the CPU", "2: the compiler would reject",
                   "this tool's own convention", "EMULATION"):
        assert needle in text, needle


# --- a real compiler on PATH (faked) ------------------------------------------------------------------

_FAKE_OK = """Edge TPU Compiler version 16.0.384591198
Started a compilation timeout timer of 180 seconds.

Model compiled successfully in 12 ms.

Input model: m.tflite
Input size: 1.20KiB
Output model: m_edgetpu.tflite
Output size: 60.00KiB
On-chip memory used for caching model parameters: 3.25KiB
On-chip memory remaining for caching model parameters: 7.00MiB
Off-chip memory used for streaming uncached model parameters: 0.00B
Number of Edge TPU subgraphs: 1
Total number of operations: 1
Operation log: m_edgetpu.log

Operator                       Count      Status

CONV_2D                        1          Mapped to Edge TPU
Compilation child process completed within timeout period.
Compilation succeeded!
"""

_FAKE_BAD = "Edge TPU Compiler version 16.0.384591198\nInvalid model: m.tflite\nModel not quantized\n"


def _fake_compiler(tmp_path: Path, stdout: str, rc: int) -> Path:
    d = tmp_path / "bin"
    d.mkdir()
    (d / "out.txt").write_text(stdout)
    exe = d / "edgetpu_compiler"
    exe.write_text(f"#!/bin/sh\n# args: -s -o DIR MODEL\n[ \"$1\" = -s ] && [ \"$2\" = -o ] && [ -d \"$3\" ] "
                   f"&& [ -f \"$4\" ] || exit 9\ncat '{d / 'out.txt'}'\nexit {rc}\n")
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    return d


def test_real_compiler_on_path_runs_and_agrees(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", f"{_fake_compiler(tmp_path, _FAKE_OK, 0)}{os.pathsep}{os.environ['PATH']}")
    r = check_model(conv_model(), model_name="m.tflite")
    real = r.real_compiler
    assert real is not None and real["version"] == "16.0.384591198"
    assert (real["ops_total"], real["ops_on_edgetpu"], real["ops_on_cpu"], real["exit_code"]) == (1, 1, 0, 0)
    assert real["on_chip_param_bytes"] == round(3.25 * 1024) and real["agrees_with_emulation"] is True
    assert real["operators"] == [{"op": "CONV_2D", "count": 1, "status": MAPPED}]
    log = r.to_log()
    assert "Side by side with the real edgetpu_compiler" in log and "The verdicts agree." in log
    assert r.to_dict()["real_compiler"]["verdict"] == "mapped"


def test_real_compiler_verdict_wins_when_they_differ(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", f"{_fake_compiler(tmp_path, _FAKE_BAD, 1)}{os.pathsep}{os.environ['PATH']}")
    path = tmp_path / "m.tflite"
    path.write_bytes(conv_model())
    r = check_model(path)
    assert r.emulated_exit_code == 0 and r.exit_code == 2 and r.verdict == "rejected"
    assert r.real_compiler is not None and "Model not quantized" in r.real_compiler["fatal"]
    assert "The verdicts DIFFER" in r.to_log()
    log_path, json_path = write_report(r, tmp_path / "out")
    assert json.loads(json_path.read_text())["real_compiler"]["exit_code"] == 2 and log_path.exists()


def test_no_real_compiler_means_null(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))
    assert check_model(conv_model()).to_dict()["real_compiler"] is None
    with pytest.raises(UserError, match="no edgetpu_compiler"):
        check_model(conv_model(), real_compiler=True)


# --- robustness: truncated, mutated and random files ---------------------------------------------------

_SEED_MODELS: list[bytes] = []


def _seeds() -> list[bytes]:
    """Valid models whose tables cover options, quantization, constants and several ops."""
    if not _SEED_MODELS:
        _SEED_MODELS.extend([
            conv_model(dilation=(2, 1)),
            chain({"op": "CONCATENATION", "inputs": [0, 2], "outputs": [1],
                   "options": ("ConcatenationOptions", {"Axis": 3})}, (1, 8, 8, 6), [T((1, 8, 8, 3), INT8,
                                                                                     bytes(192))]),
            chain({"op": "SQUEEZE", "inputs": [0], "outputs": [1],
                   "options": ("SqueezeOptions", {"SqueezeDims": [0]})}, (8, 8, 3)),
            chain({"op": "STRIDED_SLICE", "version": 2, "inputs": [0, 2, 3, 4], "outputs": [1]}, (1, 4, 8, 3),
                  [i32([0, 0, 0, 0]), i32([1, 8, 8, 3]), i32([1, 2, 1, 1])]),
        ])
    return _SEED_MODELS


def _outcome(data: bytes) -> None:
    """Every input ends in a report with exit code 0/1/2 or a clean InvalidModelError; nothing else."""
    try:
        r = check(data)
    except InvalidModelError as e:
        assert str(e) and "\n" not in str(e)
        return
    assert r.exit_code in (0, 1, 2)
    json.dumps(r.to_dict())
    assert r.to_log()


@st.composite
def _mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(draw(st.sampled_from(_seeds())))
    kind = draw(st.sampled_from(["truncate", "bytes", "words", "random"]))
    if kind == "truncate":
        return bytes(data[: draw(st.integers(0, len(data) - 1))])
    if kind == "random":
        return b"\x10\x00\x00\x00TFL3" + draw(st.binary(max_size=400))
    for _ in range(draw(st.integers(1, 12))):
        pos = draw(st.integers(0, len(data) - 4))
        if kind == "bytes":
            data[pos] = draw(st.integers(0, 255))
        else:  # plausible-looking offsets and lengths are what break lazy readers
            value = draw(st.sampled_from([0, 1, 2, 4, 0x7FFFFFFF, 0xFFFFFFFF, 0x80000000, len(data),
                                          len(data) - 4, 99, 127]))
            data[pos:pos + 4] = value.to_bytes(4, "little")
    return bytes(data)


@settings(max_examples=1000, deadline=1000, suppress_health_check=[HealthCheck.too_slow])
@given(_mutated())
def test_fuzz_never_crashes(data: bytes) -> None:
    _outcome(data)


def _assert_fuzz_contract(res: dict[str, Any], count: int) -> None:
    assert sum(res["exit_codes"].values()) + sum("ran past" in b["breach"] for b in res["breaches"]) == count
    assert not res["breaches"], res["breaches"][:3]
    assert set(res["exit_codes"]) <= {"0", "1", "2"} and res["slowest_s"] < 5.0


def test_fuzz_cli_on_mutants_of_a_real_model() -> None:
    """300 mutants of the SSD head through 'tasknet check': exit 0/1/2, one error line, no traceback."""
    from tasknet_edge.benchmarks import check_fuzz

    res = check_fuzz.run([SSD_HEAD], 300, seed=1)
    _assert_fuzz_contract(res, 300)


def test_fuzz_every_truncation_of_a_real_model(tf_models: dict[str, Path]) -> None:
    data = tf_models["cnn_int8"].read_bytes()
    for n in range(0, len(data), 7):
        _outcome(data[:n])


def test_devices_and_directories_are_refused(tmp_path: Path) -> None:
    for path in ("/dev/zero", tmp_path):  # /dev/zero would never end if read
        with pytest.raises(UserError, match="not a regular file|is a directory"):
            check_model(path, real_compiler=False)


def test_oversized_file_is_refused_without_reading(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "big.tflite"
    path.write_bytes(conv_model())
    monkeypatch.setattr(reader, "MAX_FILE_BYTES", 100)
    with pytest.raises(InvalidModelError, match="larger than"):
        check_model(path, real_compiler=False)


def test_a_file_name_with_a_newline_still_gives_one_error_line(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "bad\nname.tflite"
    path.write_bytes(b"\x1c\x00\x00\x00TFL3" + bytes(20))
    res = _cli([str(path)], monkeypatch, tmp_path)
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and "bad\\nname" in res.stderr


def test_report_of_a_huge_rank_tensor_stays_small():
    """A 200,000-dimension tensor used to put every dimension into the report (600 kB of log; 1.2 GB at
    13M dimensions); the report names the first few and the count."""
    shape = (2,) + (1,) * 199_999
    rep = check(build([T(shape), T(shape)], [{"op": "RELU", "inputs": [0], "outputs": [1]}], [0], [1]))
    assert len(rep.to_log()) < 20_000 and len(json.dumps(rep.to_dict())) < 40_000
    assert "200,000 dimensions" in rep.to_log()


def test_only_a_dequantize_into_an_unread_model_output_is_an_edge() -> None:
    """A DEQUANTIZE is a CPU op at the edge (no cut) only when it writes a model output nothing else reads;
    mid-graph, or feeding another op as well, it is where the Edge TPU subgraph stops."""
    edge = build([T((1, 6, 6, 4)), T((1, 8, 8, 3)), w8(4, 3, 3, 3), b32(4), T((1, 6, 6, 4), FLOAT32)],
                 [{"op": "CONV_2D", "version": 3, "inputs": [1, 2, 3], "outputs": [0]},
                  {"op": "DEQUANTIZE", "version": 2, "inputs": [0], "outputs": [4]}],
                 [1], [4])  # the DEQUANTIZE reads tensor 0: an index, not a missing input (-1)
    r = check(edge)
    assert r.cut is None and statuses(r) == [MAPPED, DATA_TYPE]
    half = T((1,), FLOAT32, np.float32([0.5]).tobytes())
    tensors = [T((1, 8, 8, 3)), w8(4, 3, 3, 3), b32(4), T((1, 6, 6, 4)), T((1, 6, 6, 4), FLOAT32), half,
               T((1, 6, 6, 4), FLOAT32)]
    ops = [{"op": "CONV_2D", "version": 3, "inputs": [0, 1, 2], "outputs": [3]},
           {"op": "DEQUANTIZE", "version": 2, "inputs": [3], "outputs": [4]},
           {"op": "MUL", "inputs": [4, 5], "outputs": [6]}]
    for outputs in ([6], [4, 6]):  # read by MUL only, or a model output that MUL reads as well
        r = check(build(tensors, ops, [0], outputs))
        assert r.cut is not None and (r.cut.op, r.cut.index, r.cut.version) == ("DEQUANTIZE", 1, 2), outputs
        assert [x.version for x in r.ops] == [3, 2, 1]
