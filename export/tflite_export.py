"""PyTorch module -> TFLite: the path that works on this stack, without any network access.

PyTorch -> ONNX (TorchScript exporter, opset 17, batch 1) -> onnx2tf (NCHW becomes NHWC) ->
``tf.lite.TFLiteConverter`` with post-training full-integer quantization calibrated on real
training samples.  onnx2tf's own ``-oiqt`` quantization is never used: for 3-channel images it
downloads calibration samples from the internet.  Batch is fixed at 1 because the Edge TPU needs
static shapes and a robot encodes one frame at a time.

Images enter in [0, 1]; a feature-map output leaves channels-last (NHWC), like the input, so that no
TRANSPOSE op ends the model (:func:`channels_last_output`).  The calibration set is made to span exactly the data's pixel grid so
that the input quantization is the natural one (scale 1/255 for camera bytes / 255, 1/256 for
the MNIST pickle's k/256; zero point -128 for int8, 0 for uint8, so raw bytes are the uint8 input).
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import atomic_path

if TYPE_CHECKING:
    from torch import nn

INPUT_TYPES = ("int8", "uint8", "float")
ONNX_OPSET = 17


def to_tf_layout(x: np.ndarray) -> np.ndarray:
    """Channels-first batch (N, C, H, W) / (N, C, L) -> the channels-last layout onnx2tf gives the model."""
    if x.ndim == 4:
        return np.ascontiguousarray(np.transpose(x, (0, 2, 3, 1)))
    if x.ndim == 3:
        return np.ascontiguousarray(np.transpose(x, (0, 2, 1)))
    return np.ascontiguousarray(x)


def pixel_grid(calib: np.ndarray) -> int | None:
    """255 when the inputs are k/255 (camera bytes / 255), 256 for k/256 (the MNIST pickle), else None."""
    for n in (255, 256):
        k = calib * n
        if np.all(np.abs(k - np.rint(k)) < 1e-3):
            return n
    return None


def pin_input_range(calib: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Make the calibrated input range exactly [0, 255/n] for images on a k/n pixel grid (else [0, 1]).

    The converter derives the input quantization from the calibration minimum and maximum.  Pinned
    to the data's own grid, the input scale is 1/n and every pixel is represented exactly (an
    input scale of 1/255 for k/256 data would already round every pixel); for n = 255, raw camera
    bytes are the uint8 input.  The pin appends one real sample with two pixels set to the ends of
    the range.  Inputs outside [0, 1] (features, say) keep their calibrated range.
    """
    lo, hi = float(calib.min()), float(calib.max())
    if lo < 0.0 or hi > 1.0:
        return calib, {"pinned": False, "pixel_grid": None}
    n = pixel_grid(calib)
    top = 255.0 / n if n is not None else 1.0
    info = {"pinned": True, "pixel_grid": f"1/{n}" if n else None, "range": [0.0, top]}
    if lo == 0.0 and hi == top:
        return calib, info
    extra = calib[:1].copy().reshape(1, -1)
    extra[0, 0], extra[0, -1] = 0.0, top
    return np.concatenate([calib, extra.reshape(calib[:1].shape)]), info


def torch_to_onnx(module: nn.Module, example: np.ndarray, path: str | os.PathLike, *,
                  input_name: str = "x", output_name: str = "z", dynamic_batch: bool = False,
                  input_dtype: Any = None) -> Path:
    """Export ``module`` to ONNX with the TorchScript exporter (``dynamo=False``, opset 17) that onnx2tf reads."""
    import torch

    x = torch.from_numpy(np.asarray(example))
    if input_dtype is not None:
        x = x.to(input_dtype)
    axes = {input_name: {0: "batch"}, output_name: {0: "batch"}} if dynamic_batch else None
    module = module.eval()
    with torch.no_grad(), contextlib.redirect_stderr(io.StringIO()), _quiet_warnings():
        if not isinstance(module, torch.jit.ScriptModule) and any(
                isinstance(m, torch.jit.ScriptModule) for m in module.modules()):
            # a TorchScript task net inside: the exporter's own trace refuses scripted submodules
            # (pytorch/pytorch#86261); torch.jit.trace takes them, and the exporter takes its result
            module = torch.jit.trace(module, (x,))
        torch.onnx.export(module, (x,), os.fspath(path), dynamo=False, opset_version=ONNX_OPSET,
                          input_names=[input_name], output_names=[output_name], dynamic_axes=axes)
    return Path(path)


@contextlib.contextmanager
def _quiet_warnings() -> Iterator[None]:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


ONNX_ATOL, ONNX_RTOL = 1e-4, 1e-5


def check_onnx(module: nn.Module, onnx_path: str | os.PathLike, x: np.ndarray, *, atol: float = ONNX_ATOL,
               rtol: float = ONNX_RTOL) -> float:
    """Run the ONNX file with onnxruntime against PyTorch on ``x``; returns the max abs difference.

    The tolerance scales with the outputs' magnitude, ``atol + rtol * max |output|``: float32 rounding
    grows with the values (a trained EfficientNet's deep features reach ~40, where a correct export
    differs by ~1e-4 and an absolute 1e-4 failed it), while a wrong export is off by far more.
    """
    import onnxruntime as ort
    import torch

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(os.fspath(onnx_path), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    with torch.no_grad():
        ref = np.concatenate([module(torch.from_numpy(x[i:i + 1])).numpy() for i in range(len(x))])
    got = np.concatenate([sess.run(None, {name: x[i:i + 1]})[0] for i in range(len(x))])
    diff = float(np.max(np.abs(got - ref))) if ref.size else 0.0
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    tol = atol + rtol * scale
    if not diff <= tol:
        raise RuntimeError(f"ONNX export disagrees with PyTorch: max abs diff {diff:.3g} > {tol:.3g} "
                           f"({atol:g} + {rtol:g} x max |output| {scale:.3g})")
    return diff


def channels_last_output(module: nn.Module, example: np.ndarray) -> nn.Module:
    """``module`` with a 3-D/4-D output permuted to channels-last, the layout onnx2tf computes in.

    onnx2tf works in NHWC and, for an NCHW output, ends the model in a TRANSPOSE back to NCHW, an op the
    Edge TPU check does not map (so a prefix cut at any block would end on the CPU).  Permuted in PyTorch,
    the two transposes cancel and the output stays NHWC, the same layout as the input (:func:`to_tf_layout`
    gives a PyTorch reference the same order).  Other modules are returned as they are.
    """
    import torch
    from torch import nn

    with torch.no_grad():
        out = module.eval()(torch.from_numpy(np.asarray(example[:1], dtype=np.float32)))
    if not isinstance(out, torch.Tensor) or out.ndim not in (3, 4):
        return module
    order = (0, 2, 3, 1) if out.ndim == 4 else (0, 2, 1)

    class ChannelsLastOutput(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = module

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.inner(x).permute(*order)

    return ChannelsLastOutput().eval()


def onnx_to_keras(onnx_path: str | os.PathLike, work_dir: str | os.PathLike,
                  sample_nhwc: np.ndarray | None = None) -> Any:
    """onnx2tf: ONNX -> a tf_keras model in NHWC (built in memory; nothing of it is saved).

    onnx2tf 1.29 downloads 20 sample images from GitHub for *every* model whose input is 4-D with 3
    channels (even without ``-oiqt``), to feed its per-op ONNX/TF comparison, and fails offline.  Its
    downloader is replaced for the call by one that returns ``sample_nhwc`` (our real samples).
    """
    import sys

    with _tf_quiet():
        import onnx2tf

        mod = sys.modules["onnx2tf.onnx2tf"]
        original = mod.download_test_image_data
        samples = None if sample_nhwc is None else np.ascontiguousarray(sample_nhwc[:20], dtype=np.float32)

        def offline() -> np.ndarray:
            if samples is None:
                raise RuntimeError("onnx2tf asked for sample images and none were given (no network access)")
            return samples

        mod.download_test_image_data = offline
        try:
            # disable_model_save: the Keras model is all we use; saving it (SavedModel + float32 and float16
            # TFLite files) took half of every conversion.  onnxsim is not installed (onnx2tf would spawn it
            # three times and carry on without it): said so instead.  Same bytes either way (measured).
            return onnx2tf.convert(input_onnx_file_path=os.fspath(onnx_path),
                                   output_folder_path=os.fspath(work_dir), non_verbose=True, verbosity="error",
                                   disable_model_save=True, not_use_onnxsim=True)
        finally:
            mod.download_test_image_data = original


@contextlib.contextmanager
def _tf_quiet() -> Iterator[None]:
    """TensorFlow, its C++ converter and onnx2tf talk a lot; keep it out of the CLI's report.

    Python-level stdout is swallowed; file descriptor 2 (where the C++ code writes) goes to a
    temporary file that is replayed on stderr only if the step fails, so errors stay visible.
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    with tempfile.TemporaryFile(mode="w+b") as cap:
        saved = os.dup(2)
        try:
            os.dup2(cap.fileno(), 2)
            with contextlib.redirect_stdout(io.StringIO()), _quiet_warnings():
                yield
        except BaseException:
            os.dup2(saved, 2)
            cap.seek(0)
            tail = cap.read()[-4000:].decode(errors="replace")
            if tail.strip():
                os.write(2, f"--- converter output (last lines) ---\n{tail}\n".encode())
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _convert(keras_model: Any, *, calib_nhwc: np.ndarray | None, input_type: str, output_int8: bool) -> bytes:
    import tensorflow as tf

    # From the model's concrete function, frozen, not through from_keras_model: that one first saves the
    # Keras model as a SavedModel, and serialising onnx2tf's many-layer Keras model was ~80% of a conversion
    # (8 of 10 s per model here) for the same graph.
    (spec,) = [tf.TensorSpec(t.shape, t.dtype) for t in keras_model.inputs]
    func = tf.function(lambda x: keras_model(x, training=False)).get_concrete_function(spec)
    conv = tf.lite.TFLiteConverter.from_concrete_functions([func], keras_model)
    conv.experimental_lower_to_saved_model = False
    if calib_nhwc is not None:
        conv.optimizations = [tf.lite.Optimize.DEFAULT]

        def representative() -> Iterator[list[np.ndarray]]:
            for i in range(len(calib_nhwc)):
                yield [calib_nhwc[i:i + 1].astype(np.float32)]

        conv.representative_dataset = representative
        conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
        conv.inference_input_type = {"int8": tf.int8, "uint8": tf.uint8, "float": tf.float32}[input_type]
        conv.inference_output_type = tf.int8 if output_int8 else tf.float32
        conv._experimental_disable_per_channel = False  # per-channel int8 weights (the default; stated)
    with _tf_quiet():
        return conv.convert()


def fold_onnx_constants(path: str | os.PathLike) -> Path:
    """Fold constant subgraphs in place (onnx-graphsurgeon), so onnx2tf sees literal pads and shapes.

    The TorchScript exporter writes ``nn.ZeroPad2d`` (EfficientNet's static same padding) as a
    Concat/Reshape/Slice/Transpose/Cast chain that computes the pads; onnx2tf 1.29 reorders such
    computed NCHW pads wrongly for NHWC and the model comes out with garbage shapes
    ([4, 32, 29, 16] for a [1, 16, 32, 32] EfficientNet stem).  Folded, the pads are a constant it reads.
    """
    import onnx
    import onnx_graphsurgeon as gs

    graph = gs.import_onnx(onnx.load(os.fspath(path)))
    graph.fold_constants().cleanup().toposort()
    onnx.save(gs.export_onnx(graph), os.fspath(path))
    return Path(path)


def _prepare(module: nn.Module, example_nchw: np.ndarray, work: Path) -> tuple[Any, float]:
    module = channels_last_output(module, example_nchw)
    onnx_path = fold_onnx_constants(torch_to_onnx(module, example_nchw[:1], work / "model.onnx"))
    diff = check_onnx(module, onnx_path, example_nchw[: min(4, len(example_nchw))])
    sample = to_tf_layout(example_nchw[:20]) if example_nchw.ndim == 4 else None
    return onnx_to_keras(onnx_path, work / "onnx2tf", sample), diff


@contextlib.contextmanager
def _work_dir(work_dir: str | os.PathLike | None) -> Iterator[Path]:
    if work_dir is not None:
        p = Path(work_dir)
        p.mkdir(parents=True, exist_ok=True)
        yield p
    else:
        with tempfile.TemporaryDirectory(prefix="tasknet-tflite-") as d:
            yield Path(d)


def torch_to_int8_tflite(module: nn.Module, calib_nchw: np.ndarray, out_path: str | os.PathLike, *,
                         input_type: str = "int8", full_integer: bool = True,
                         work_dir: str | os.PathLike | None = None) -> Path:
    """Quantize ``module`` to an int8 TFLite model calibrated on ``calib_nchw`` (real samples in [0, 1]).

    Per-channel int8 weights, int32 biases, TFLITE_BUILTINS_INT8 only (a float op fails the
    conversion instead of slipping through).  ``input_type`` is the input tensor type; with
    ``full_integer`` the output is int8 too (for the robot: the message itself), otherwise it is
    dequantized to float.  The file appears at ``out_path`` only when everything succeeded.
    """
    if input_type not in INPUT_TYPES:
        raise UserError(f"unknown input type {input_type!r}; valid: {', '.join(INPUT_TYPES)}")
    calib = np.asarray(calib_nchw, dtype=np.float32)
    if calib.ndim < 2 or len(calib) == 0:
        raise UserError(f"calibration data must be a non-empty batch (N, C, H, W), got shape {calib.shape}")
    calib, _ = pin_input_range(calib)
    with _work_dir(work_dir) as work:
        keras_model, _ = _prepare(module, calib, work)
        data = _convert(keras_model, calib_nhwc=to_tf_layout(calib), input_type=input_type,
                        output_int8=full_integer)
    with atomic_path(out_path) as tmp:
        tmp.write_bytes(data)
    return Path(out_path)


def torch_to_float_tflite(module: nn.Module, example_nchw: np.ndarray, out_path: str | os.PathLike, *,
                          work_dir: str | os.PathLike | None = None) -> Path:
    """A float32 TFLite model for a robot CPU (``--target cpu``): no quantization, no Edge TPU rules.

    Its output is float z; :mod:`tasknet_edge.export.runtime` rounds it onto the int8 message grid.
    """
    example = np.asarray(example_nchw, dtype=np.float32)
    with _work_dir(work_dir) as work:
        keras_model, _ = _prepare(module, example, work)
        data = _convert(keras_model, calib_nhwc=None, input_type="float", output_int8=False)
    with atomic_path(out_path) as tmp:
        tmp.write_bytes(data)
    return Path(out_path)


# --- reading a .tflite file back -------------------------------------------------------------------

def _enum_names(enum_cls: Any) -> dict[int, str]:
    return {v: k for k, v in vars(enum_cls).items() if not k.startswith("_") and isinstance(v, int)}


def tflite_summary(model: str | os.PathLike | bytes) -> dict[str, Any]:
    """What is in a .tflite file, from the flatbuffer alone: operators, tensor types, I/O quantization, sizes.

    Used to prove "int8 everywhere" (every activation and weight int8/uint8, biases int32) and for
    the op and parameter counts of a model the Edge TPU check does not judge (``--target cpu``).
    """
    import tflite

    buf = bytes(model) if isinstance(model, bytes | bytearray) else Path(model).read_bytes()
    m = tflite.Model.GetRootAsModel(buf, 0)
    ops_names, type_names = _enum_names(tflite.BuiltinOperator), _enum_names(tflite.TensorType)
    sg = m.Subgraphs(0)
    operators: list[dict[str, Any]] = []
    last_inputs: list[int] = []
    for i in range(sg.OperatorsLength()):
        op = sg.Operators(i)
        oc = m.OperatorCodes(op.OpcodeIndex())
        code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
        operators.append({"op": ops_names.get(code, str(code)), "version": int(oc.Version())})
        last_inputs = [int(op.Inputs(j)) for j in range(op.InputsLength())]
    tensors: list[dict[str, Any]] = []
    param_bytes = 0
    for i in range(sg.TensorsLength()):
        t = sg.Tensors(i)
        nbytes = m.Buffers(t.Buffer()).DataLength() if t.Buffer() < m.BuffersLength() else 0
        q = t.Quantization()
        scale = q.ScaleAsNumpy() if q is not None and q.ScaleLength() else None
        zero = q.ZeroPointAsNumpy() if q is not None and q.ZeroPointLength() else None
        tensors.append({"name": t.Name().decode(errors="replace"), "type": type_names.get(t.Type(), str(t.Type())),
                        "shape": [int(d) for d in t.ShapeAsNumpy()] if t.ShapeLength() else [],
                        "const_bytes": int(nbytes),
                        "scale": [float(s) for s in scale] if scale is not None else None,
                        "zero_point": [int(z) for z in zero] if zero is not None else None})
        param_bytes += int(nbytes)

    def io(idx: int) -> dict[str, Any]:
        t = tensors[idx]
        one = t["scale"] is not None and len(t["scale"]) == 1
        return {"name": t["name"], "type": t["type"], "shape": t["shape"],
                "scale": t["scale"][0] if one else None, "zero_point": t["zero_point"][0] if one else None}

    counts: dict[str, int] = {}
    for t in tensors:
        counts[t["type"]] = counts.get(t["type"], 0) + 1
    # Integer-only: activations/weights 8-bit, biases (and shape/paddings constants) int32; nothing float.
    non_int = [t["name"] for t in tensors if t["type"] not in ("INT8", "UINT8", "INT32")]
    int32_act = [t["name"] for t in tensors if t["type"] == "INT32" and not t["const_bytes"]]
    # the int8 grid the final TANH reads (the message's resolution limit), when the model ends in one
    tanh_input = io(last_inputs[0]) if operators and operators[-1]["op"] == "TANH" and last_inputs else None
    return {"operators": operators, "ops_total": len(operators), "tensor_types": counts, "tanh_input": tanh_input,
            "full_integer": not non_int, "non_integer_tensors": non_int[:20],
            "int32_activations": int32_act[:20], "param_bytes": param_bytes,
            "input": io(sg.Inputs(0)), "output": io(sg.Outputs(0)), "bytes": len(buf)}
