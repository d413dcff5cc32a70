"""The model-level requirements of the emulated check (Coral's models-intro#model-requirements: schema and op
versions, static shapes, full-integer quantization, the rank rule) and the per-operation verdict that combines
them with the per-operation rules of :mod:`tasknet_edge.check.rules`.
"""

from __future__ import annotations

from tasknet_edge.check import facts
from tasknet_edge.check.facts import DATA_TYPE, NOT_SUPPORTED, RANK, UNSPECIFIED, VERSION
from tasknet_edge.check.reader import (
    EDGETPU_CUSTOM_OP,
    EIGHT_BIT,
    FLOATS,
    INT16,
    INT32,
    SCHEMA_VERSION,
    Model,
    Op,
    dims_text,
    type_name,
)
from tasknet_edge.check.rules import OK, RULES, bad_rank


class Judge:
    """Applies the model-level requirements and the per-operation rules to one parsed model."""

    def __init__(self, m: Model) -> None:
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
    def activations(self, op: Op) -> list[int]:
        skip = set(facts.SHAPE_INPUTS.get(op.name, ()))
        ins = [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and not self.m.const(t)]
        return ins + list(op.outputs)

    def data_constants(self, op: Op) -> list[int]:
        """Constant inputs that are parameters (weights, biases, constant operands), not shapes or axes."""
        skip = set(facts.SHAPE_INPUTS.get(op.name, ()))
        return [t for k, t in enumerate(op.inputs) if t >= 0 and k not in skip and self.m.const(t)]

    def is_input_edge(self, op: Op) -> bool:
        """QUANTIZE of a float model input: the CPU runs it before the Edge TPU subgraph."""
        if op.name != "QUANTIZE" or not op.inputs or op.inputs[0] < 0:
            return False
        t = op.inputs[0]
        return t in self.model_inputs and t not in self.producer and self.m.tensors[t].type in FLOATS

    def is_output_edge(self, op: Op) -> bool:
        """DEQUANTIZE into a float model output that nothing else reads: the CPU runs it after the subgraph."""
        if op.name != "DEQUANTIZE" or not op.inputs or op.inputs[0] < 0 or self.m.const(op.inputs[0]):
            return False
        return bool(op.outputs) and all(t in self.model_outputs and t not in self.consumers for t in op.outputs)

    def is_edge(self, op: Op) -> bool:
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
                            f"tensor '{t.name}' has dynamic dimensions {dims_text(list(sig))}; the Edge TPU needs static "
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
            if any(t.type in FLOATS for t in acts):
                if any(m.tensors[w].type in EIGHT_BIT for w in self.data_constants(op)):
                    return (f"operation #{op.index} {op.name} computes in float with 8-bit weights (a "
                            "dynamic-range model); use full-integer post-training quantization with a "
                            "representative dataset")
            elif acts and all(t.type in EIGHT_BIT for t in acts):
                integer_ops += 1
        if m.ops and integer_ops == 0:
            return ("no operation computes in 8-bit integers (a float model); use full-integer post-training "
                    "quantization (TFLITE_BUILTINS_INT8) with a representative dataset")
        return None

    # -- per-operation rules
    def judge(self, op: Op) -> tuple[str, str, str, str]:
        """(status, reason, what to change, documentation line) for one operation on its own merits, as if
        nothing before it ran on the CPU."""
        m, name = self.m, op.name
        if self.is_input_edge(op):
            return (UNSPECIFIED, "it quantizes the float model input, which runs on the CPU before the Edge TPU "
                    "subgraph without cutting it (assumption 'quantize')",
                    "QUANTIZE (float input): give the model int8/uint8 input (inference_input_type) to skip "
                    "this CPU step", facts.DOC_QUANTIZED)
        if self.is_output_edge(op):
            return (DATA_TYPE, "it dequantizes to the float model output, which runs on the CPU after the Edge "
                    "TPU subgraph (assumption 'quantize')",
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
        return (*verdict, rule.doc) if verdict is not None else (*OK, rule.doc)

    def _generic(self, op: Op) -> tuple[str, str, str, str] | None:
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
            if t.type not in EIGHT_BIT and not (lstm and t.type == INT16):
                return (DATA_TYPE, f"tensor '{t.name}' is {type_name(t.type)}; the Edge TPU computes in "
                        "int8/uint8", f"{name}: quantize it to int8 (full-integer quantization)",
                        facts.DOC_QUANTIZED)
        if not lstm:
            bias = facts.BIAS_INPUT.get(name)
            for t_idx in self.data_constants(op):
                t = m.tensors[t_idx]
                ok = {INT32} if bias is not None and bias < len(op.inputs) and op.inputs[bias] == t_idx \
                    else EIGHT_BIT
                if t.type not in ok:
                    return (DATA_TYPE, f"constant '{t.name}' is {type_name(t.type)}",
                            f"{name}: weights must be int8/uint8 and biases int32 (full-integer quantization)",
                            facts.DOC_QUANTIZED)
        for t_idx in self.activations(op):
            t = m.tensors[t_idx]
            if bad_rank(t.shape):
                return (RANK, f"tensor '{t.name}' has shape {dims_text(list(t.shape))}",
                        f"{name}: keep tensors at most 3-D, or 4-D with a leading 1 (batch 1)", facts.DOC_RANK)
        return None


