"""The per-operation rules of the emulated check: one :class:`Rule` per operation in Coral's supported-operations
table (``facts.SUPPORTED_OPS``), registered in :data:`RULES`, each citing the documentation line it implements.
A rule's ``check`` returns a refusal (status, reason, what to change) or None; ops whose documentation lists no
constraint get a rule without a check.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from tasknet_edge.check import facts
from tasknet_edge.check.facts import MAPPED, UNSPECIFIED, VERSION, format_size
from tasknet_edge.check.reader import EIGHT_BIT, INT8, Model, Op, dims_text, nbytes

_ACTIVATION_NAMES = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6", 4: "TANH", 5: "SIGN_BIT"}

Verdict = tuple[str, str, str]  # (status, reason, what to change)
OK: Verdict = (MAPPED, "", "")


def bad_rank(shape: tuple[int, ...]) -> bool:
    """Edge TPU rule: with more than 3 dimensions, only the 3 innermost may exceed 1."""
    return len(shape) > 3 and any(d != 1 for d in shape[:-3])


def _non_unit(shape: tuple[int, ...]) -> int:
    return sum(d != 1 for d in shape)


def _axes(values: Iterable[int], rank: int) -> set[int]:
    return {v + rank if v < 0 else v for v in values}


Check = Callable[["Model", "Op"], "Verdict | None"]  # a documented constraint: a refusal, or None


@dataclass(frozen=True)
class Rule:
    """The documented constraint of one supported operation: ``check`` returns a refusal or None."""

    op: str
    doc: str  # the line of Coral's supported-operations table it implements (facts.SUPPORTED_OPS)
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


def _refuse(op: Op, reason: str, hint: str, status: str = UNSPECIFIED) -> Verdict:
    return status, reason, f"{op.name}: {hint}"


@_rule("AVERAGE_POOL_2D", "MAX_POOL_2D")
def _pool(m: Model, op: Op) -> Verdict | None:
    act = op.opt("Pool2DOptions", "FusedActivationFunction", 0)
    if act:
        return _refuse(op, f"it has a fused {_ACTIVATION_NAMES.get(act, act)} activation",
                       "apply the activation before the pooling (fused into the convolution), not after")
    return None


@_rule("CONCATENATION")
def _concat(m: Model, op: Op) -> Verdict | None:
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
def _conv(m: Model, op: Op) -> Verdict | None:
    kind = "Conv2DOptions" if op.name == "CONV_2D" else "DepthwiseConv2DOptions"
    dw, dh = op.opt(kind, "DilationWFactor", 1), op.opt(kind, "DilationHFactor", 1)
    if dw != dh:
        return _refuse(op, f"dilation differs in x ({dw}) and y ({dh})", "use the same dilation in x and y")
    return None


@_rule("FULLY_CONNECTED")
def _fully_connected(m: Model, op: Op) -> Verdict | None:
    if op.opt("FullyConnectedOptions", "WeightsFormat", 0) != 0:
        return _refuse(op, "its weights use a shuffled (non-default) format", "use the default weight format")
    out = m.shape(op, outputs=True)
    if out and math.prod(out[:-1]) > 1:
        return _refuse(op, f"its output {dims_text(list(out))} is 2-D (more than one row; assumption "
                       "'fully-connected')",
                       "run it with batch 1 (output [1, N]), or express it as a 1x1 CONV_2D")
    return None


@_rule("MEAN", "SUM", "REDUCE_MAX", "REDUCE_MIN")
def _reduce(m: Model, op: Op) -> Verdict | None:
    shape = m.shape(op)
    axes = _axes(m.const_ints(op.inputs[1]) or [], len(shape)) if len(op.inputs) > 1 else set()
    if len(shape) >= 2 and 0 in axes:
        return _refuse(op, "it reduces over the batch axis", "reduce over the spatial or channel axes only")
    if op.name == "MEAN" and shape and (len(shape) - 1) in axes and shape[-1] % facts.MEAN_Z_MULTIPLE:
        return _refuse(op, f"MEAN over the channel axis needs a multiple of {facts.MEAN_Z_MULTIPLE} channels, "
                       f"not {shape[-1]}", "pad the channels to a multiple of 4 or reduce over other axes")
    return None


@_rule("PAD")
def _pad(m: Model, op: Op) -> Verdict | None:
    pads = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
    if pads and len(m.shape(op)) >= 2 and any(pads[:2]):
        return _refuse(op, "it pads the batch axis", "pad the spatial or channel axes only")
    return None


@_rule("PACK")
def _pack(m: Model, op: Op) -> Verdict | None:
    out_rank = len(m.shape(op, outputs=True))
    axis = op.opt("PackOptions", "Axis", 0)
    if out_rank >= 2 and (axis + out_rank if axis < 0 else axis) == 0:
        return _refuse(op, "it packs along the batch axis", "pack along a spatial or channel axis")
    return None


@_rule("SPLIT")
def _split(m: Model, op: Op) -> Verdict | None:
    shape = m.shape(op, 1)
    axes = _axes(m.const_ints(op.inputs[0]) or [], len(shape)) if op.inputs else set()
    if len(shape) >= 2 and 0 in axes:
        return _refuse(op, "it splits the batch axis", "split along a spatial or channel axis")
    return None


@_rule("PRELU")
def _prelu(m: Model, op: Op) -> Verdict | None:
    alpha = m.shape(op, 1)
    if _non_unit(alpha) > 1:
        return _refuse(op, f"its alpha has shape {dims_text(list(alpha))}, not 1-D", "use a per-channel (1-D) alpha")
    return None


def resize_axis_on_grid(size_in: int, size_out: int, align_corners: bool) -> bool:
    """Whether one resized axis keeps the input's sampling grid (``facts.ASSUMPTIONS`` "resize-grid"): the same
    size, or an integer scale up or down -- of the corner-to-corner spans with align_corners."""
    if size_in == size_out:
        return True
    a, b = (size_in - 1, size_out - 1) if align_corners else (size_in, size_out)
    return a > 0 and b > 0 and (b % a == 0 or a % b == 0)


@_rule("RESIZE_BILINEAR", "RESIZE_NEAREST_NEIGHBOR")
def _resize(m: Model, op: Op) -> Verdict | None:
    kind = "ResizeBilinearOptions" if op.name == "RESIZE_BILINEAR" else "ResizeNearestNeighborOptions"
    if op.opt(kind, "HalfPixelCenters", False):
        return _refuse(op, "it uses half_pixel_centers (TF 2.x resize), which the compiler does not map "
                       "(assumption 'resize-version')",
                       "resize with half_pixel_centers=False (tf.compat.v1.image.resize_* or "
                       "align_corners=True), or move it past the cut", status=VERSION)
    src, dst = m.shape(op), m.shape(op, outputs=True)
    align = bool(op.opt(kind, "AlignCorners", False))
    if len(src) >= 3 and len(dst) >= 3:
        hw_in, hw_out = list(src[-3:-1]), list(dst[-3:-1])
        if not all(resize_axis_on_grid(i, o, align) for i, o in zip(hw_in, hw_out, strict=True)):
            span = " (align_corners: spans of size-1)" if align else ""
            return _refuse(op, f"it resizes {hw_in} -> {hw_out}{span}, not an integer scale of the input grid; "
                           "the emulation assumes such a resize stays on the CPU for precision (assumption "
                           "'resize-grid', from DeepLab's 1x1 -> 33x33 with align_corners)",
                           "resize by integer factors (x2 steps; with align_corners make out-1 a multiple of "
                           "in-1), or do it past the cut")
    out_bytes = nbytes(m.tensors[op.outputs[0]]) if op.outputs else 0
    if out_bytes > facts.RESIZE_MAX_OUTPUT_BYTES:
        return _refuse(op, f"its output is {format_size(out_bytes)}; the emulation assumes resizes to more than "
                       f"{format_size(facts.RESIZE_MAX_OUTPUT_BYTES)} stay on the CPU (assumption "
                       "'resize-size', from edgetpu #31 and compiler 16 on a cityscapes DeepLab)",
                       "resize a smaller tensor (fewer channels or a lower resolution), or past the cut")
    return None


@_rule("SOFTMAX")
def _softmax(m: Model, op: Op) -> Verdict | None:
    shape = m.shape(op)
    if _non_unit(shape) > 1:
        return _refuse(op, f"its input {dims_text(list(shape))} is not 1-D", "apply SOFTMAX to a 1-D vector ([1, N])")
    if shape and math.prod(shape) > facts.SOFTMAX_MAX_ELEMENTS:
        return _refuse(op, f"its input has {math.prod(shape)} elements (at most "
                       f"{facts.SOFTMAX_MAX_ELEMENTS:,})", "apply SOFTMAX to fewer elements, or past the cut")
    return None


@_rule("SQUEEZE")
def _squeeze(m: Model, op: Op) -> Verdict | None:
    shape = m.shape(op)
    dims = _axes(m.budget.ints(op.opt("SqueezeOptions", "SqueezeDimsAsNumpy", 0), "the squeeze dims"),
                 len(shape))
    if not dims:
        dims = {i for i, d in enumerate(shape) if d == 1}
    leading = next((i for i, d in enumerate(shape) if d != 1), len(shape))  # length of the leading run of 1s
    if dims and max(dims) >= leading:
        return _refuse(op, f"it squeezes axes {dims_text(sorted(dims))} of {dims_text(list(shape))}, not only "
                       "leading 1s (assumption 'squeeze')",
                       "squeeze only unit dimensions that precede every non-unit one (or use RESHAPE)")
    return None


@_rule("STRIDED_SLICE")
def _strided_slice(m: Model, op: Op) -> Verdict | None:
    strides = m.const_ints(op.inputs[3]) if len(op.inputs) > 3 else None
    if strides and any(s != 1 for s in strides):
        return _refuse(op, f"its strides {strides} are not all 1", "use strides of 1 (or SLICE)")
    if op.opt("StridedSliceOptions", "EllipsisMask", 0) or op.opt("StridedSliceOptions", "NewAxisMask", 0):
        return _refuse(op, "it uses an ellipsis or new-axis mask", "use plain begin/end/strides")
    return None


@_rule("TRANSPOSE")
def _transpose(m: Model, op: Op) -> Verdict | None:
    shape = m.shape(op)
    perm = m.const_ints(op.inputs[1]) if len(op.inputs) > 1 else None
    moved = [p for p in (perm or []) if 0 <= p < len(shape) and shape[p] != 1]
    if perm is None or moved != sorted(moved):
        return _refuse(op, "TRANSPOSE that moves non-unit dimensions: real compilers disagree on mapping it "
                       "(#193, #317), so the emulation assumes it stays on the CPU (assumption 'transpose')",
                       "keep one layout (NHWC) through the robot side so no transpose is needed")
    return None


for _name, _doc in facts.SUPPORTED_OPS.items():  # the ops whose documentation lists no constraint
    RULES.setdefault(_name, Rule(_name, _doc))


def _all_zero(m: Model, t: int) -> bool:
    tensor, raw = m.tensors[t], m.const_bytes(t)
    if tensor.type in EIGHT_BIT:
        vals = raw.view(np.int8 if tensor.type == INT8 else np.uint8)
        return bool(np.all(vals == m.zero_point(t)))
    return not raw.any()


