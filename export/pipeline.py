"""Export a trained robot/server pair and prove the deployed pair does what the PyTorch one did.

One call writes, atomically, into ``out_dir``:

- ``robot.tflite``: the robot side (``--target edgetpu``: full-integer int8, the candidate one feeds
  to ``edgetpu_compiler``, which would write ``robot_edgetpu.tflite`` beside it; ``--target cpu``:
  float32 for a robot CPU).  Its output tensor is the message: int8, scale 1/128, zero point 0
  (scalar messages), or the code logits whose argmax per byte is the message (categorical).
- ``server.onnx``: the server side, int8 message [N, Z] -> task output.
- ``robot_edgetpu_check.log`` (edgetpu target): the emulated Edge TPU compiler report.
- ``export.json``: what was measured; ``manifest.json``: config, versions and hashes.

Everything is built in a temporary directory beside ``out_dir`` and renamed into place only when
every step succeeded, so a failed export leaves nothing behind.  An op the Edge TPU cannot map is
not a failure: the export finishes and the report names the op.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tasknet_edge.export.runtime import RobotEncoder, interpreter_name

from tasknet_edge.check.facts import DEFAULT_ON_CHIP_BUDGET_BYTES
from tasknet_edge.codec import message as msg
from tasknet_edge.errors import UserError, choices
from tasknet_edge.store.artifacts import (
    atomic_dir,
    check_output_dir,
    manifest,
    sha256_bytes,
    sha256_file,
    state_dict_sha256,
    write_json,
    write_text,
)

if TYPE_CHECKING:
    from torch import nn

TARGETS = ("edgetpu", "cpu")
EDGETPU_INPUT_TYPES = ("int8", "uint8")
ROBOT_FILE = "robot.tflite"
SERVER_FILE = "server.onnx"
PRIOR_FILE = "prior.json"  # the integer prior table both ends entropy-code with (tasknet_edge.codec.message)
CODED_BLOCK = 256  # messages per entropy-coded block in the export's own measurement (one batch frame's worth)
CHECK_LOG = "robot_edgetpu_check.log"
EXPORT_KEYS = ("target", "input_type", "robot_tflite", "robot_tflite_bytes", "server_onnx", "server_onnx_bytes",
               "message_bytes", "int8_test_accuracy", "float_test_accuracy", "message_agreement", "ops_total",
               "ops_on_edgetpu", "param_bytes", "on_chip_param_bytes", "off_chip_param_bytes", "edgetpu_check",
               "export_seconds")


# The int8 TANH that ends the robot model sees its input on one uniform int8 grid: the calibrated range of
# the pre-tanh value u (|u| up to ~13 in an untrained codec), capped by a clamp to [-C, C*127/128].  Near
# u = 0 one input level is (range / 256) * 128 message steps, so no int8 TANH reproduces every byte there.
# C = 3.15 is the smallest clamp that changes no byte in float arithmetic (128 * tanh(3.15 * 127/128) still
# rounds to 127); a codec whose u stays inside it keeps its finer calibrated grid.
KEEP_BYTES_CLAMP = 3.15


def grid_messages(u: np.ndarray, scale: float | None, zero_point: int = 0) -> np.ndarray:
    """The message an int8 TANH sends for pre-tanh ``u`` on input grid (scale, zero point), with no other error.

    ``scale=None`` is the float reference, ``message.scalar_bytes(tanh(u))``.
    """
    if scale is not None:
        u = (np.clip(np.rint(u / scale) + zero_point, -128, 127) - zero_point) * scale
    return msg.scalar_bytes(np.tanh(u)).astype(np.float64)


def robot_for_export(robot: nn.Module, check_x: np.ndarray, *,
                     pre_tanh_clamp: float | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """An export-friendly form of a :class:`RobotSide` whose int8 model sends (nearly) PyTorch's bytes.

    Two rewrites.  The flatten before the encoder's MLP happens in NHWC order with permuted weights,
    so onnx2tf emits no TRANSPOSE (which the Edge TPU restricts); it is kept only if the float
    messages on ``check_x`` stay the same.  The pre-tanh value is clamped to [-C, C*127/128] (see
    ``KEEP_BYTES_CLAMP``; ``pre_tanh_clamp`` overrides C).  Any other module is exported as it is.
    Returns the module and a description for export.json.
    """
    import torch
    from torch import nn

    from tasknet_edge.codec.codec import Encoder, RobotSide

    if not (isinstance(robot, RobotSide) and isinstance(robot.encoder, Encoder)):
        return robot, {"rewrites": [], "tanh_input_clamp": None}
    enc = robot.encoder
    categorical = msg.kind(enc.message).learned_codes  # the robot model ends in the code logits: no tanh to clamp
    fc = list(enc.fc)
    c, h, w = enc.conv_shape
    nhwc = (len(fc) >= 2 and isinstance(fc[0], nn.Flatten) and isinstance(fc[1], nn.Linear)
            and fc[1].in_features == c * h * w)

    class _ExportRobot(nn.Module):
        def __init__(self, use_nhwc: bool, clamp: float | None) -> None:
            super().__init__()
            self.prefix, self.convs, self.mean, self.use_nhwc, self.clamp = robot.prefix, enc.convs, enc.mean, \
                use_nhwc, clamp
            self.message = enc.message
            # pre-tanh standardisation, if the encoder has one (RobotSide folds it into ``mean``: Identity)
            self.post = getattr(enc, "standardize", None) or nn.Identity()
            if use_nhwc:
                lin = fc[1]
                self.lin = nn.Linear(lin.in_features, lin.out_features, bias=lin.bias is not None)
                with torch.no_grad():
                    self.lin.weight.copy_(lin.weight.view(-1, c, h, w).permute(0, 2, 3, 1).reshape(lin.weight.shape))
                    if lin.bias is not None:
                        self.lin.bias.copy_(lin.bias)
                self.rest = nn.Sequential(*fc[2:])
            else:
                self.fc = enc.fc

        def pre_tanh(self, x: torch.Tensor) -> torch.Tensor:
            f = self.convs(self.prefix(x))
            if self.use_nhwc:
                return self.post(self.mean(self.rest(self.lin(f.permute(0, 2, 3, 1).reshape(f.shape[0], -1)))))
            return self.post(self.mean(self.fc(f)))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            u = self.pre_tanh(x)
            if categorical:
                return u
            if self.clamp is not None:
                u = torch.clamp(u, -self.clamp, self.clamp * 127.0 / 128.0)
            return torch.tanh(u)

    ref = _torch_messages(robot, check_x).astype(int)

    def same(m: nn.Module) -> bool:  # a permuted sum may round differently at a .5 boundary, nothing more
        d = np.abs(_torch_messages(m, check_x).astype(int) - ref)
        return bool(d.max() <= 1 and np.mean(d == 0) >= 0.99)  # a wrong permutation moves most bytes by more

    nhwc = nhwc and same(_ExportRobot(True, None).eval())
    probe = _ExportRobot(nhwc, None).eval()
    if not same(probe):
        return robot, {"rewrites": [], "tanh_input_clamp": None}  # not the structure this rewrite assumes
    rewrites = ["encoder flatten in NHWC order with permuted weights (no TRANSPOSE op)"] if nhwc else []
    if categorical:
        return probe, {"rewrites": rewrites, "tanh_input_clamp": None}
    clamp = float(pre_tanh_clamp) if pre_tanh_clamp is not None else KEEP_BYTES_CLAMP
    if not clamp > 0:
        raise UserError(f"pre-tanh clamp must be > 0, got {clamp}")
    info = {"rewrites": rewrites + [f"pre-tanh clamp to [-{clamp:g}, {clamp * 127 / 128:g}] (int8 TANH input at most {clamp:g}/128 "
               f"per level)"],
            "tanh_input_clamp": clamp, "clamp_keeps_float_bytes": clamp >= KEEP_BYTES_CLAMP}
    return _ExportRobot(nhwc, clamp).eval(), info


def tanh_grid_bound(export_robot: nn.Module, x: np.ndarray, tanh_input: dict[str, Any] | None) -> dict[str, Any] | None:
    """How well the exported TANH input grid alone could match PyTorch on ``x`` (everything else exact).

    Separates the disagreement the int8 TANH input forces from the int8 rounding upstream of it.
    """
    if tanh_input is None or tanh_input.get("scale") is None or not hasattr(export_robot, "pre_tanh"):
        return None
    import torch

    with torch.no_grad():
        u = np.concatenate([export_robot.pre_tanh(torch.from_numpy(x[i:i + 256])).numpy()
                            for i in range(0, len(x), 256)])
    d = np.abs(grid_messages(u, tanh_input["scale"], tanh_input["zero_point"]) - grid_messages(u, None))
    return {"samples": int(len(x)), "exact_fraction": float(np.mean(d == 0)), "mean_abs_steps": float(d.mean()),
            "max_abs_steps": int(d.max()), "scale": tanh_input["scale"], "zero_point": tanh_input["zero_point"],
            "range": [(-128 - tanh_input["zero_point"]) * tanh_input["scale"],
                      (127 - tanh_input["zero_point"]) * tanh_input["scale"]]}


def _check_out_dir(out_dir: Path) -> None:
    """Refuse to replace a directory that is not a previous export (atomic_dir replaces ``out_dir`` whole)."""
    if out_dir.exists():
        if not out_dir.is_dir():
            raise UserError(f"output {str(out_dir)!r} exists and is not a directory")
        entries = [p.name for p in out_dir.iterdir()]
        if entries and "export.json" not in entries:
            raise UserError(f"output directory {str(out_dir)!r} is not empty and holds no previous export; "
                            f"choose a new --out")
    check_output_dir(out_dir.parent)  # the staging directory is created beside out_dir, once all is checked


def _as_batch(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)
    if a.ndim < 2 or len(a) == 0:
        raise UserError(f"{name} must be a non-empty batch (N, C, H, W) or (N, D), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise UserError(f"{name} holds NaN or infinite values")
    return a


def _torch_messages(robot: nn.Module, x: np.ndarray, batch: int = 256) -> np.ndarray:
    """What training sends: ``codec.to_message(robot(x))`` as int8 [N, Z]."""
    import torch

    from tasknet_edge.codec.codec import to_message

    kind = getattr(robot, "message", "scalar")
    with torch.no_grad():
        out = [to_message(robot(torch.from_numpy(x[i:i + batch])), kind).numpy() for i in range(0, len(x), batch)]
    return np.concatenate(out).reshape(len(x), -1)


def _torch_server(server: nn.Module, q: np.ndarray, batch: int = 256) -> np.ndarray:
    import torch

    with torch.no_grad():
        return np.concatenate([server(torch.from_numpy(q[i:i + batch])).numpy() for i in range(0, len(q), batch)])


def _message_histogram(robot: nn.Module, x: np.ndarray) -> np.ndarray:
    """Byte histogram [Z, 256] of what the robot side sends for ``x`` (PyTorch, as training sends it)."""
    q = _torch_messages(robot, x).astype(np.int64) + 128
    return np.stack([np.bincount(q[:, j], minlength=msg.CODES) for j in range(q.shape[1])])


def _coded_check(q: np.ndarray, table: np.ndarray) -> dict[str, Any]:
    """The deployed test messages entropy-coded in blocks of ``CODED_BLOCK`` and decoded again: payload bytes
    per message (frames not counted), the ideal bits, and whether every block decoded to its messages."""
    total, exact = 0, True
    for i in range(0, len(q), CODED_BLOCK):
        block = msg.code_block(q[i:i + CODED_BLOCK], table)
        total += len(block)
        exact &= bool(np.array_equal(msg.decode_block(block, len(q[i:i + CODED_BLOCK]), table), q[i:i + CODED_BLOCK]))
    return {"block_messages": CODED_BLOCK, "payload_bytes_per_message": total / len(q),
            "ideal_bits_per_message": float(msg.message_bits(q, table).mean()), "roundtrip_exact": exact}


def message_agreement(got: np.ndarray, ref: np.ndarray) -> dict[str, Any]:
    """How exported message bytes compare with PyTorch's: exact fraction and distance in int8 steps, and the
    mean signed step (a systematic shift, which a within-one-step fraction alone hides)."""
    signed = got.astype(np.int16) - ref.astype(np.int16)
    d = np.abs(signed)
    return {"samples": int(d.shape[0]), "values": int(d.size), "exact_fraction": float(np.mean(d == 0)),
            "samples_all_exact_fraction": float(np.mean(np.all(d == 0, axis=1))),
            "within_1_step_fraction": float(np.mean(d <= 1)), "max_abs_steps": int(d.max()),
            "mean_abs_steps": float(d.mean()), "mean_signed_steps": float(signed.mean())}


def input_rounding(enc: Any, x: np.ndarray) -> dict[str, Any] | None:
    """What the robot runtime feeds the int8/uint8 model for frames ``x``, read back with the model's own
    input scale and zero point, against the frames, in input steps (None for a float input).  Rounding
    keeps every value within half a step and the mean near 0; a zero point off by one moves it a whole step."""
    if enc.input_dtype == np.float32:
        return None
    scale, zero = enc.input_quantization
    info = np.iinfo(enc.input_dtype)
    q = np.stack([enc.input_tensor(f) for f in x]).astype(np.float64)
    ref = np.stack([enc._layout(f) for f in x]).astype(np.float64)  # the frames in the model's layout
    inside = (ref >= (info.min - zero) * scale) & (ref <= (info.max - zero) * scale)  # clipping is no bias
    d = ((q - zero) * scale - ref)[inside] / scale
    return {"values": int(d.size), "mean_signed_steps": float(d.mean()), "max_abs_steps": float(np.abs(d).max()),
            "scale": float(scale), "zero_point": int(zero)}


def _task_metrics(out_int8: np.ndarray, out_float: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Accuracy for class labels (int y), mean squared error for float targets."""
    if np.issubdtype(y.dtype, np.integer):
        p8, pf = out_int8.argmax(axis=1), out_float.argmax(axis=1)
        return {"task": "classification", "int8_test_accuracy": float(np.mean(p8 == y)),
                "float_test_accuracy": float(np.mean(pf == y)), "prediction_agreement": float(np.mean(p8 == pf))}
    if y.size != out_int8.size:
        raise UserError(f"test targets have {y.size} values, the server outputs {out_int8.size}")
    yy = y.reshape(out_int8.shape).astype(np.float32)
    return {"task": "regression", "int8_test_accuracy": None, "float_test_accuracy": None,
            "int8_test_mse": float(np.mean((out_int8 - yy) ** 2)), "float_test_mse": float(np.mean((out_float - yy) ** 2)),
            "prediction_agreement": None}


def _edgetpu_check(model_path: Path, budget_bytes: int) -> tuple[dict[str, Any], str]:
    """Run the emulated Edge TPU compiler check: (its report as a dict, its log).  The check is part of the
    package: an import failure is a bug and propagates, never an export without its check."""
    from tasknet_edge.check.emulator import check_model

    rep = check_model(model_path, on_chip_budget_bytes=budget_bytes)
    d = dict(rep.to_dict())
    d.setdefault("exit_code", int(rep.exit_code))
    return d, rep.to_log()


@dataclass
class _Pair:
    """What an export is of, checked once: the two halves, their data and the deployment's settings."""

    robot: nn.Module
    server: nn.Module
    calib: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    target: str
    input_type: str
    budget: int
    message: str
    width: int  # the robot's output: Z, or Z x 256 code logits
    z: int
    pre_tanh_clamp: float | None = None


def _pair(robot: nn.Module, server: nn.Module, calib_x: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
          target: str, input_type: str, on_chip_budget_bytes: int | None, pre_tanh_clamp: float | None) -> _Pair:
    import torch

    if target not in TARGETS:
        raise choices("target", target, TARGETS)
    if target == "edgetpu" and input_type not in EDGETPU_INPUT_TYPES:
        raise choices("input type", input_type, EDGETPU_INPUT_TYPES)
    calib, tx = _as_batch("calibration data", calib_x), _as_batch("test inputs", test_x)
    ty = np.asarray(test_y)
    if len(ty) != len(tx):
        raise UserError(f"test labels ({len(ty)}) and test inputs ({len(tx)}) differ in length")
    if calib.shape[1:] != tx.shape[1:]:
        raise UserError(f"calibration inputs {calib.shape[1:]} and test inputs {tx.shape[1:]} differ in shape")
    robot, server = robot.eval(), server.eval()
    with torch.no_grad():
        probe = robot(torch.from_numpy(tx[:1]))
    if probe.ndim != 2:  # a 4-D output would come back from onnx2tf in NHWC order: other bytes
        raise UserError(f"the robot side must output z as [N, Z], got shape {tuple(probe.shape)}")
    message = getattr(robot, "message", msg.SCALAR.name)
    width = int(probe.shape[1])
    z = width // msg.CODES if msg.kind(message).learned_codes else width
    budget = int(on_chip_budget_bytes if on_chip_budget_bytes is not None else DEFAULT_ON_CHIP_BUDGET_BYTES)
    return _Pair(robot, server, calib, tx, ty, target, input_type, budget, message, width, z, pre_tanh_clamp)


@dataclass
class _Robot:
    path: Path
    summary: dict[str, Any]  # tflite_summary of the written model
    rewrite: dict[str, Any]  # robot_for_export's graph rewrites and tanh-input clamp
    model: nn.Module  # the module that was converted


def _export_robot(p: _Pair, model: nn.Module, rewrite: dict[str, Any], stage: Path, work: Path,
                  say: Callable[[str], None]) -> _Robot:
    """Step 1: the robot side (``model``, rewritten for export) to TFLite (int8 for the Edge TPU, float32 for
    a CPU), its shapes checked."""
    from .tflite_export import tflite_summary, to_tf_layout, torch_to_float_tflite, torch_to_int8_tflite

    path = stage / ROBOT_FILE
    if p.target == "edgetpu":
        say(f"robot: PyTorch -> ONNX -> onnx2tf -> int8 TFLite ({len(p.calib)} calibration samples; ~20-60 s)")
        torch_to_int8_tflite(model, p.calib, path, input_type=p.input_type, work_dir=work / "robot")
    else:
        say("robot: PyTorch -> ONNX -> onnx2tf -> float32 TFLite (~20-60 s)")
        torch_to_float_tflite(model, p.calib[:8], path, work_dir=work / "robot")
    summary = tflite_summary(path)
    want_in = list(to_tf_layout(p.calib[:1]).shape)
    if summary["output"]["shape"] != [1, p.width] or summary["input"]["shape"] != want_in:
        raise RuntimeError(f"the converter changed the robot's shapes: input {summary['input']['shape']} "
                           f"(expected {want_in}), output {summary['output']['shape']} (expected [1, {p.width}])")
    out_q = (summary["output"]["scale"], summary["output"]["zero_point"])
    if p.target == "edgetpu" and not msg.kind(p.message).learned_codes and (
            summary["output"]["type"] != "INT8" or out_q != msg.TFLITE_QUANT):
        raise UserError(f"robot output tensor is {summary['output']['type']} with quantization {out_q}, "
                        f"not the int8 message (1/128, 0): the robot side must end in tanh")
    return _Robot(path, summary, rewrite, model)


def _check_robot(p: _Pair, robot: _Robot, stage: Path, log: Callable[[str], None] | None,
                 say: Callable[[str], None]) -> tuple[dict[str, Any] | None, bool]:
    """Step 3 (edgetpu): the emulated compiler check; (report, whether its log was written)."""
    if p.target != "edgetpu":
        return None, False
    say("robot: emulated Edge TPU compiler check")
    check, check_log = _edgetpu_check(robot.path, p.budget)
    write_text(stage / CHECK_LOG, check_log if check_log.endswith("\n") else check_log + "\n")
    if log is not None:
        log(check_log)
    return check, True


@dataclass
class _Parity:
    agreement: dict[str, Any]  # deployed message bytes against PyTorch's
    rounding: dict[str, Any] | None  # what the runtime feeds the int8/uint8 input, against the frames
    metrics: dict[str, Any]  # task accuracy (or MSE) of the deployed pair and of the float one
    coded: dict[str, Any]  # the deployed messages entropy-coded and decoded back
    prior_source: str
    ort_vs_torch: float  # server.onnx against the PyTorch server on the same (PyTorch) messages


def _parity(p: _Pair, robot: _Robot, stage: Path, ref_msgs: np.ndarray, prior: np.ndarray | None,
            say: Callable[[str], None], steps: dict[str, float]) -> _Parity:
    """Step 4: the test split through robot.tflite -> bytes -> server.onnx, and through PyTorch; the
    entropy coder's prior written and its coding checked on the deployed messages."""
    from .server_export import run_server_onnx
    from .tflite_export import _tf_quiet

    say(f"parity: {len(p.tx)} test samples through robot.tflite -> bytes -> server.onnx, and through PyTorch")
    with _tf_quiet():  # the interpreter announces its XNNPACK delegate on stderr
        enc = RobotEncoder(robot.path, message=p.message)
    got_msgs = enc.encode_many(p.tx)
    agreement = message_agreement(got_msgs, ref_msgs)
    rounding = input_rounding(enc, p.tx)
    t0 = time.perf_counter()
    table = msg.check_prior(prior if prior is not None else msg.prior_table(_message_histogram(p.robot, p.calib)),
                            p.z)
    write_json(stage / PRIOR_FILE, msg.prior_to_json(table, p.message))
    coded = _coded_check(got_msgs, table)
    steps["entropy_coding"] = round(time.perf_counter() - t0, 3)
    out_float = _torch_server(p.server, ref_msgs)
    metrics = _task_metrics(run_server_onnx(stage / SERVER_FILE, got_msgs), out_float, p.ty)
    ort_diff = float(np.max(np.abs(run_server_onnx(stage / SERVER_FILE, ref_msgs) - out_float)))
    return _Parity(agreement, rounding, metrics, coded, "training split" if prior is not None else "calibration inputs",
                   ort_diff)


@dataclass
class ExportReport:
    """What an export measured (``export.json``), assembled from its steps."""

    pair: _Pair
    robot: _Robot
    server_check: dict[str, Any]
    check: dict[str, Any] | None
    check_logged: bool
    parity: _Parity
    tanh_grid_agreement: Any
    steps: dict[str, float]
    export_seconds: float = 0.0

    def _ops(self) -> dict[str, Any]:
        c, s, cpu = self.check, self.robot.summary, self.pair.target == "cpu"
        return {"ops_total": c.get("ops_total") if c else s["ops_total"],
                "ops_on_edgetpu": c.get("ops_on_edgetpu") if c else None,
                "ops_on_cpu": c.get("ops_on_cpu") if c else (s["ops_total"] if cpu else None),
                "param_bytes": c.get("param_bytes") if c else s["param_bytes"],
                "on_chip_param_bytes": c.get("on_chip_param_bytes") if c else None,
                "off_chip_param_bytes": c.get("off_chip_param_bytes") if c else None,
                "on_chip_budget_bytes": self.pair.budget if self.pair.target == "edgetpu" else None,
                "edgetpu_verdict": c.get("verdict") if c else None}

    def to_dict(self) -> dict[str, Any]:
        p, r, par = self.pair, self.robot, self.parity
        return {
            "target": p.target, "input_type": p.input_type if p.target == "edgetpu" else "float",
            "robot_tflite": ROBOT_FILE, "robot_tflite_bytes": r.path.stat().st_size,
            "robot_input": r.summary["input"], "robot_output": r.summary["output"],
            "robot_graph_rewrites": r.rewrite["rewrites"],
            "tanh_input": {**{k: v for k, v in r.rewrite.items() if k != "rewrites"},
                           "grid_only_agreement": self.tanh_grid_agreement},
            "robot_full_integer": r.summary["full_integer"], "robot_tensor_types": r.summary["tensor_types"],
            "server_onnx": SERVER_FILE, "server_onnx_bytes": (r.path.parent / SERVER_FILE).stat().st_size,
            "server_check": self.server_check, "server_ort_vs_torch_max_abs_diff": par.ort_vs_torch,
            "message": p.message, "message_bytes": p.z, **par.metrics, "message_agreement": par.agreement,
            "input_rounding": par.rounding,
            "prior": PRIOR_FILE, "prior_source": par.prior_source, "entropy_coded": par.coded,
            **self._ops(), "edgetpu_check": self.check,
            "edgetpu_check_log": CHECK_LOG if self.check_logged else None,
            "robot_operators": r.summary["operators"],
            "interpreter": interpreter_name(), "calib_samples": len(p.calib), "test_samples": len(p.tx),
            "step_seconds": self.steps, "export_seconds": self.export_seconds,
        }


def _write_manifest(p: _Pair, stage: Path, report: dict[str, Any], extra: dict[str, Any] | None) -> None:
    outputs = {f.name: sha256_file(f) for f in sorted(stage.iterdir()) if f.is_file()}
    config = {"target": p.target, "input_type": report["input_type"], "on_chip_budget_bytes": p.budget,
              **(extra or {})}
    inputs = {"robot_state_sha256": state_dict_sha256(p.robot), "server_state_sha256": state_dict_sha256(p.server),
              "calib_x_sha256": sha256_bytes(p.calib.tobytes()), "test_x_sha256": sha256_bytes(p.tx.tobytes())}
    write_json(stage / "manifest.json", {**manifest(config, inputs), "outputs": outputs})


def export_pair(robot: nn.Module, server: nn.Module, *, calib_x: np.ndarray, test_x: np.ndarray,
                test_y: np.ndarray, out_dir: str | os.PathLike, target: str = "edgetpu", input_type: str = "int8",
                extra_manifest: dict[str, Any] | None = None, on_chip_budget_bytes: int | None = None,
                pre_tanh_clamp: float | None = None, prior: np.ndarray | None = None,
                log: Callable[[str], None] | None = print,
                progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export (robot, server), verify the deployed pair on the test set, and write ``out_dir``; returns export.json.

    ``prior``: the prior table of entropy-coded payloads (``prior.json``), fitted on the training split;
    None: fitted on the PyTorch messages of ``calib_x`` (training inputs too, fewer of them).

    ``calib_x``: real training inputs (N, C, H, W) in [0, 1] for int8 calibration (a few hundred).
    ``input_type`` is the robot model's input tensor type for ``target="edgetpu"`` (int8 or uint8);
    ``target="cpu"`` always writes a float32 model.  ``log`` receives the Edge TPU check log;
    ``progress`` one line per slow step.
    """
    from .server_export import export_server_onnx

    t_start = time.perf_counter()
    p = _pair(robot, server, calib_x, test_x, test_y, target, input_type, on_chip_budget_bytes, pre_tanh_clamp)
    out_dir = Path(out_dir)
    _check_out_dir(out_dir)
    say = progress or (lambda s: None)
    steps: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        steps[name] = round(time.perf_counter() - t0, 3)
        return out

    export_robot, rewrite = robot_for_export(p.robot, p.calib, pre_tanh_clamp=p.pre_tanh_clamp)
    # The converters' scratch lives inside the staging directory: it goes with it, and a killed export's
    # staging directory is removed by the next export (atomic_dir), never left in the system temp dir.
    with atomic_dir(out_dir) as stage, tempfile.TemporaryDirectory(prefix=".work-", dir=stage) as work, \
            _temp_files_in(Path(work) / "tmp"):
        rob = timed("robot_tflite", lambda: _export_robot(p, export_robot, rewrite, stage, Path(work), say))
        say("server: PyTorch -> ONNX (int8 message [N, Z], dynamic batch), checked with onnxruntime")
        ref_msgs = _torch_messages(p.robot, p.tx)
        server_check = timed("server_onnx", lambda: export_server_onnx(p.server, p.z, stage / SERVER_FILE,
                                                                       messages=ref_msgs[:64]))
        check = (timed("edgetpu_check", lambda: _check_robot(p, rob, stage, log, say)) if target == "edgetpu"
                 else (None, False))
        par = timed("parity", lambda: _parity(p, rob, stage, ref_msgs, prior, say, steps))
        grid = tanh_grid_bound(rob.model, p.tx, rob.summary.get("tanh_input"))
        rep = ExportReport(p, rob, server_check, *check, par, grid, steps)
        rep.export_seconds = round(time.perf_counter() - t_start, 3)
        report = rep.to_dict()
        write_json(stage / "export.json", report)
        _write_manifest(p, stage, report, extra_manifest)
        _readable(stage)
    return report


@contextlib.contextmanager
def _temp_files_in(path: Path) -> Iterator[None]:
    """Point the temp dir of this process (Python's and TMPDIR) into the export's scratch for its duration:
    the converters leave files there (TensorFlow's autograph writes ``__autograph_generated_file*.py`` and
    never removes them), and those now go with the scratch."""
    path.mkdir(parents=True, exist_ok=True)
    old_py, old_env = tempfile.tempdir, os.environ.get("TMPDIR")
    tempfile.tempdir, os.environ["TMPDIR"] = str(path), str(path)
    try:
        yield
    finally:
        tempfile.tempdir = old_py
        if old_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = old_env


def _readable(stage: Path) -> None:
    """mkdtemp/mkstemp create 0700/0600; deployable artifacts get the usual modes (umask applied)."""
    mask = os.umask(0)
    os.umask(mask)
    stage.chmod(0o777 & ~mask)
    for p in stage.iterdir():
        if p.is_file():  # the scratch directory is still there, removed next
            p.chmod(0o666 & ~mask)
