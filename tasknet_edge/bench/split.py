"""What each cut costs: robot compute, on-chip fit, bytes on the wire, latency, accuracy -- one row per cut.

For every cut of a task network the robot runs the prefix plus a codec encoder sized for that feature
map (:func:`tasknet_edge.split.cut.feature_codec_kwargs`) and sends Z int8 values; the server decodes and
runs the suffix.  MAC and parameter counts are exact (:mod:`tasknet_edge.split.macs`); the robot's CPU
latency is measured; the Edge TPU latency is an ESTIMATE from the model in
:func:`tasknet_edge.check.facts.edgetpu_estimate_ms`.

Message framing is the link's own (:mod:`tasknet_edge.link.frame`, ``HEADER_BYTES`` = 4 for one message
per frame: version, flags, codec id, sequence number); the rates are computed from it.  ``tasknet bench
link`` measures them through an emulated link.  Lower-layer overhead (Zenoh, TCP/IP, radio) is not included.

Beside the message, each row can carry what sending the raw input as an image file would cost instead
(``raw_inputs``, ``raw_codecs``: mean JPEG/WebP file bytes over sample inputs, and messages per second
with the same framing), so the link-rate columns compare like with like.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tasknet_edge.bench.classical import mean_sizes
from tasknet_edge.bench.sweeps import best_accuracy, load_sweep
from tasknet_edge.check import check_model
from tasknet_edge.check.facts import (
    DEFAULT_ON_CHIP_BUDGET_BYTES,
    EDGETPU_MODEL,
    USB_BYTES_PER_S,
    edgetpu_estimate_ms,
)
from tasknet_edge.codec.codec import CODES, Codec, RobotSide
from tasknet_edge.codec.message import CATEGORICAL, resolve_kind
from tasknet_edge.errors import UserError
from tasknet_edge.export.pipeline import robot_for_export
from tasknet_edge.export.tflite_export import torch_to_int8_tflite
from tasknet_edge.link import frame
from tasknet_edge.link.emulator import parse_link
from tasknet_edge.split.cut import canonical_cut, feature_codec_kwargs, list_cuts, split_model
from tasknet_edge.split.macs import count
from tasknet_edge.store.artifacts import atomic_path

HEADER_BYTES = frame.HEADER_BYTES  # the link's real header (tasknet_edge.link.frame), one message per frame
HEADER_LAYOUT = frame.HEADER_LAYOUT
NOTE = ("edgetpu_ms_estimate is an ESTIMATE from MACs, parameter bytes beyond the on-chip budget and USB "
        "transfer (see edgetpu_model), not a measurement; robot_cpu_ms is measured on this machine.")

def _raw_image_bytes(raw_inputs: np.ndarray | None, raw_codecs: Sequence[Any],
                     input_shape: tuple[int, ...]) -> dict[str, float]:
    """Mean file bytes of the raw inputs per image-codec setting (empty when none is given)."""
    if raw_inputs is None or not raw_codecs:
        return {}
    if tuple(raw_inputs.shape[1:]) != input_shape:
        raise UserError(f"raw inputs are {tuple(raw_inputs.shape[1:])}, the benchmarked input {input_shape}")
    return mean_sizes(raw_inputs, raw_codecs)


def _median_ms(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _robot_models(robot_tflite: str | Path | dict[str, str | Path] | None, cuts: list[str]) -> dict[str, Path]:
    if robot_tflite is None:
        return {}
    if isinstance(robot_tflite, dict):
        models = {canonical_cut(str(k)): Path(v) for k, v in robot_tflite.items()}
        unknown = sorted(set(models) - set(cuts))
        if unknown:
            raise UserError(f"robot model given for cut(s) {', '.join(unknown)} that are not benchmarked; "
                            f"cuts: {', '.join(cuts)}")
    else:
        if len(cuts) != 1:
            raise UserError(f"one robot model was given for {len(cuts)} cuts; benchmark its own cut only "
                            f"(--cuts CUT) or give CUT=MODEL.tflite")
        models = {cuts[0]: Path(robot_tflite)}
    for p in models.values():
        if not p.is_file():
            raise UserError(f"robot model {str(p)!r} does not exist")
    return models


def bench_split(model: nn.Module, input_shape: Sequence[int], *, cuts: Sequence[str] | None = None, z: int = 16,
                link_bps: float = 2e6, header_bytes: int = HEADER_BYTES, codec_sweep_dir: str | Path | None = None,
                robot_tflite: str | Path | dict[str, str | Path] | None = None, repeats: int = 5, warmup: int = 2,
                budget_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES, recipe: str | None = None, model_name: str | None = None,
                measure_latency: bool = True, usb_bytes_per_s: float = USB_BYTES_PER_S,
                threads: int | None = 1, progress: bool = False, raw_inputs: np.ndarray | None = None,
                raw_codecs: Sequence[Any] = (), check_inputs: np.ndarray | None = None) -> dict[str, Any]:
    """One row per cut of ``model`` (see the module docstring); no training.  ``input_shape`` is (C, H, W).

    ``cuts`` defaults to every named cut (:func:`tasknet_edge.split.cut.list_cuts`).  ``robot_tflite`` is an
    exported int8 robot model (for a single benchmarked cut) or a ``{cut: path}`` mapping; its latency is
    measured with the TFLite interpreter instead of PyTorch.  ``codec_sweep_dir`` fills ``accuracy``.
    ``threads`` (default 1: a robot-class single core, and immune to the many-fold slow-down of
    oversubscribed intra-op threads on a shared machine) is set for the run and restored after.
    ``raw_inputs`` (float, ``input_shape`` each) with ``raw_codecs`` (:class:`tasknet_edge.bench.classical.Setting`)
    give each row the mean file size of the raw input in those formats, and its messages per second on the
    same link with the same framing: what sending the image instead would cost.
    ``check_inputs`` (real inputs, ``input_shape`` each) turns on the robot-side check: each cut's robot side
    is converted to full-int8 TFLite calibrated on them and judged by the EMULATED Edge TPU compiler
    (:func:`robot_check`): ops mapped, parameter bytes on chip, conversion seconds.
    """
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
    try:
        return _bench_split(model, input_shape, cuts=cuts, z=z, link_bps=link_bps, header_bytes=header_bytes,
                            codec_sweep_dir=codec_sweep_dir, robot_tflite=robot_tflite, repeats=repeats,
                            warmup=warmup, budget_bytes=budget_bytes, recipe=recipe, model_name=model_name,
                            measure_latency=measure_latency, usb_bytes_per_s=usb_bytes_per_s, progress=progress,
                            raw_inputs=raw_inputs, raw_codecs=raw_codecs, check_inputs=check_inputs)
    finally:
        torch.set_num_threads(old_threads)


@dataclass
class _Bench:
    """A split bench's settings, checked and loaded once."""

    input_shape: tuple[int, ...]
    z: int
    link_bps: float
    header_bytes: int
    budget_bytes: int
    usb_bytes_per_s: float
    repeats: int
    warmup: int
    measure_latency: bool
    sweep: list[dict[str, Any]] | None  # the codec sweep's points, for accuracy
    tflite: dict[str, Path]  # exported robot models by cut
    raw: dict[str, float]  # mean file bytes of the raw input per image-codec setting
    check_inputs: np.ndarray | None
    example: torch.Tensor = field(default_factory=lambda: torch.empty(0))

    @property
    def input_bytes(self) -> int:
        return math.prod(self.input_shape)  # a raw uint8 frame

    @property
    def message_bytes(self) -> int:
        return self.z + self.header_bytes


def _settings(model: nn.Module, input_shape: Sequence[int], *, cuts, z, link_bps, header_bytes, codec_sweep_dir,
              robot_tflite, repeats, warmup, budget_bytes, recipe, measure_latency, usb_bytes_per_s,
              raw_inputs, raw_codecs, check_inputs) -> tuple[_Bench, list[str]]:
    input_shape = tuple(int(d) for d in input_shape)
    z = int(z)
    if z < 1:
        raise UserError(f"Z={z} must be a positive number of bytes")
    if header_bytes < 0:
        raise UserError(f"header bytes {header_bytes} must be >= 0")
    if budget_bytes <= 0:
        raise UserError(f"on-chip budget {budget_bytes} bytes must be positive")
    cut_list = [canonical_cut(c) for c in (cuts if cuts else list_cuts(model))]
    if len(set(cut_list)) != len(cut_list):
        raise UserError(f"cuts repeat: {', '.join(cut_list)}")
    if check_inputs is not None and tuple(check_inputs.shape[1:]) != input_shape:
        raise UserError(f"check inputs are {tuple(check_inputs.shape[1:])}, the benchmarked input {input_shape}")
    b = _Bench(input_shape, z, parse_link(link_bps), header_bytes, budget_bytes, usb_bytes_per_s, repeats, warmup,
               measure_latency, load_sweep(codec_sweep_dir, recipe) if codec_sweep_dir is not None else None,
               _robot_models(robot_tflite, cut_list), _raw_image_bytes(raw_inputs, raw_codecs, input_shape),
               check_inputs, torch.rand(1, *input_shape, generator=torch.Generator().manual_seed(0)))
    return b, cut_list


def _tflite_encoder(b: _Bench, cut: str, notes: list[str]):
    """The exported robot model of ``cut`` in the TFLite interpreter; None (and a note) without one."""
    try:
        from tasknet_edge.export.runtime import RobotEncoder
    except ImportError:
        RobotEncoder = None  # noqa: N806 -- the class or nothing
    enc = None
    if RobotEncoder is not None:
        try:
            enc = RobotEncoder(b.tflite[cut])
            if enc.message_size == b.z * CODES:  # a categorical robot model ends in Z x 256 code logits
                enc = RobotEncoder(b.tflite[cut], message=CATEGORICAL.name)
        except ImportError:  # no tflite_runtime / ai_edge_litert interpreter here
            enc = None
        except Exception as e:  # an unreadable file from the user
            raise UserError(f"cannot load robot model {str(b.tflite[cut])!r}: {type(e).__name__}: "
                            f"{str(e)[:160]}") from None
    if enc is None:
        notes.append(f"cut {cut}: no TFLite interpreter (tasknet_edge.export.runtime, tflite-runtime or "
                     f"ai-edge-litert missing); measured the PyTorch float robot side instead")
    elif enc.message_size != b.z:
        raise UserError(f"robot model {str(b.tflite[cut])!r} sends {enc.message_size} values, "
                        f"but Z={b.z}; give --z {enc.message_size}")
    return enc


def _robot_latency(b: _Bench, cut: str, robot: nn.Module, notes: list[str]) -> tuple[float | None, str | None]:
    """(median ms, runtime) of one frame through the robot side: the exported TFLite model when there is one,
    else PyTorch float (None when latency is not measured)."""
    enc = _tflite_encoder(b, cut, notes) if cut in b.tflite else None
    if enc is not None:
        frame = b.example[0].numpy()
        return _median_ms(lambda: enc.encode(frame), b.repeats, b.warmup), f"tflite-int8 ({b.tflite[cut].name})"
    if not b.measure_latency:
        return None, None
    with torch.inference_mode():
        return _median_ms(lambda: robot(b.example), b.repeats, b.warmup), "torch-float32"


def _cut_row(b: _Bench, model: nn.Module, cut: str, notes: list[str]) -> dict[str, Any]:
    """One cut: the robot prefix + the codec 'tasknet train' would build at this Z, counted and timed."""
    sp = split_model(model, cut, b.input_shape)
    ck = feature_codec_kwargs(sp.feature_shape, b.z)
    torch.manual_seed(0)
    codec = Codec(sp.feature_shape, b.z, message=resolve_kind("auto", b.z), **ck).eval()
    robot = RobotSide(codec.encoder, sp.prefix).eval()
    pc, sc = count(sp.prefix, b.input_shape), count(sp.suffix, sp.feature_shape)
    ec, dc = count(codec.encoder, sp.feature_shape), count(codec.decoder, (codec.decoder.in_features,))
    robot_macs, server_macs = pc.macs + ec.macs, dc.macs + sc.macs
    robot_bytes = pc.int8_bytes + ec.int8_bytes
    cpu_ms, runtime = _robot_latency(b, cut, robot, notes)
    acc = best_accuracy(b.sweep, cut, b.z) if b.sweep is not None else None
    total, mb = robot_macs + server_macs, b.message_bytes
    return {
        "cut": cut, "feature_shape": list(sp.feature_shape), "feature_bytes_int8": math.prod(sp.feature_shape),
        "codec": {"channels": list(ck["channels"]), "hidden": ck["hidden"], "message": codec.message},
        "prefix_macs": pc.macs, "suffix_macs": sc.macs, "encoder_macs": ec.macs, "decoder_macs": dc.macs,
        "robot_macs": robot_macs, "server_macs": server_macs, "robot_share": robot_macs / total if total else 0.0,
        "prefix_params": pc.params, "encoder_params": ec.params, "robot_params": pc.params + ec.params,
        "robot_param_bytes_int8": robot_bytes, "fits_on_chip": robot_bytes <= b.budget_bytes,
        "payload_bytes": b.z, "message_bytes": mb, "payload_pct_of_input": 100.0 * b.z / b.input_bytes,
        "message_pct_of_input": 100.0 * mb / b.input_bytes, "messages_per_second": b.link_bps / (8 * mb),
        "transfer_ms": 1e3 * 8 * mb / b.link_bps, "robot_cpu_ms": cpu_ms, "robot_cpu_runtime": runtime,
        "edgetpu_ms_estimate": edgetpu_estimate_ms(robot_macs, robot_bytes, b.input_bytes, b.z,
                                                   budget_bytes=b.budget_bytes, usb_bytes_per_s=b.usb_bytes_per_s),
        "accuracy": float(acc["test_accuracy"]) if acc else None,
        "accuracy_source": ({k: acc[k] for k in ("scheme", "lam", "path")} if acc else None),
        "raw_image_bytes": dict(b.raw),
        "raw_image_messages_per_second": {k: b.link_bps / (8 * (v + b.header_bytes)) for k, v in b.raw.items()},
        "robot_check": robot_check(robot, b.check_inputs, b.budget_bytes) if b.check_inputs is not None else None,
    }


def _bench_split(model: nn.Module, input_shape: Sequence[int], *, model_name, progress, raw_inputs,
                 **settings) -> dict[str, Any]:
    t0 = time.perf_counter()
    b, cut_list = _settings(model, input_shape, raw_inputs=raw_inputs, **settings)
    was_training = model.training
    model.eval()
    full = count(model, b.input_shape)
    notes: list[str] = []
    rows: list[dict[str, Any]] = []
    for cut in cut_list:
        rows.append(_cut_row(b, model, cut, notes))
        if progress:
            check = rows[-1]["robot_check"]
            mapped = "" if check is None else f", {check['ops_on_edgetpu']}/{check['ops_total']} ops mapped (emulated)"
            print(f"  cut {cut}: {rows[-1]['robot_macs'] / 1e6:.1f} M robot MACs{mapped}", flush=True)
    model.train(was_training)
    return {
        "model": model_name or type(model).__name__, "recipe": settings["recipe"],
        "input_shape": list(b.input_shape), "input_bytes": b.input_bytes, "z": b.z, "link_bits_per_second": b.link_bps,
        "header_bytes": b.header_bytes,
        "header_layout": HEADER_LAYOUT if b.header_bytes == HEADER_BYTES else f"{b.header_bytes} B (caller-defined)",
        "budget_bytes": b.budget_bytes, "full_model_macs": full.macs, "full_model_params": full.params,
        "edgetpu_model": {**EDGETPU_MODEL, "usb_bytes_per_s": b.usb_bytes_per_s, "budget_bytes": b.budget_bytes},
        "note": NOTE,
        "latency": {"repeats": b.repeats, "warmup": b.warmup, "batch": 1, "torch_threads": torch.get_num_threads(),
                    "statistic": "median"},
        "notes": notes,
        "raw_image_codecs": {"settings": list(b.raw), "inputs": 0 if raw_inputs is None else len(raw_inputs),
                             "bytes": "mean encoded file size per raw input, headers included (Pillow)"},
        "robot_check": (None if b.check_inputs is None else
                        {"calibration_inputs": len(b.check_inputs), "note": CHECK_NOTE}),
        "rows": rows,
        "elapsed_s": time.perf_counter() - t0,
    }


CHECK_NOTE = ("robot side = prefix + an untrained codec encoder of that Z, exported as 'tasknet export' does "
              "(full-int8 TFLite) and judged by the EMULATED Edge TPU compiler; ops and sizes do not depend on "
              "the weights")


def robot_check(robot: nn.Module, calib_x: np.ndarray, budget_bytes: int) -> dict[str, Any]:
    """The robot side as it would be deployed: full-int8 TFLite (the export's rewrites, calibrated on
    ``calib_x``) judged by the EMULATED Edge TPU compiler.  Ops on the Edge TPU, parameter bytes on and
    off chip, the model's size and how long the conversion took."""
    import tempfile

    calib = np.asarray(calib_x, dtype=np.float32)
    t = time.perf_counter()
    export_robot, _ = robot_for_export(robot, calib)
    with tempfile.TemporaryDirectory(prefix="tasknet-bench-") as d:
        path = torch_to_int8_tflite(export_robot, calib, Path(d) / "robot.tflite", work_dir=Path(d) / "work")
        seconds = time.perf_counter() - t
        rep = check_model(path, on_chip_budget_bytes=budget_bytes).to_dict()
        size = path.stat().st_size
    unmapped = sorted(rep.get("cpu_ops") or {})
    return {"emulated": True, "ops_total": rep["ops_total"], "ops_on_edgetpu": rep["ops_on_edgetpu"],
            "ops_on_cpu": rep["ops_on_cpu"], "ops_not_mapped": unmapped, "param_bytes": rep["param_bytes"],
            "on_chip_param_bytes": rep["on_chip_param_bytes"], "off_chip_param_bytes": rep["off_chip_param_bytes"],
            "verdict": rep["verdict"], "tflite_bytes": size, "convert_seconds": round(seconds, 1)}


CSV_COLUMNS = ("cut", "feature_shape", "feature_bytes_int8", "prefix_macs", "suffix_macs", "encoder_macs",
               "decoder_macs", "robot_macs", "server_macs", "robot_share", "robot_params", "robot_param_bytes_int8",
               "fits_on_chip", "payload_bytes", "message_bytes", "payload_pct_of_input", "message_pct_of_input",
               "messages_per_second", "transfer_ms", "robot_cpu_ms", "robot_cpu_runtime", "edgetpu_ms_estimate",
               "accuracy", "robot_ops_on_edgetpu", "robot_ops_total")


def to_csv(result: dict[str, Any]) -> str:
    """The rows as CSV (feature shape as ``CxHxW``; empty cells for missing values)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    raw = (result.get("raw_image_codecs") or {}).get("settings", [])
    w.writerow([*CSV_COLUMNS, *(f"raw {k} bytes" for k in raw), *(f"raw {k} messages_per_second" for k in raw)])
    for r in result["rows"]:
        vals = []
        check = r.get("robot_check") or {}
        for c in CSV_COLUMNS:
            v = check.get(c.removeprefix("robot_")) if c.startswith("robot_ops_") else r.get(c)
            vals.append("x".join(map(str, v)) if c == "feature_shape" else ("" if v is None else v))
        vals += [r["raw_image_bytes"][k] for k in raw] + [r["raw_image_messages_per_second"][k] for k in raw]
        w.writerow(vals)
    return buf.getvalue()


def _mapped(check: dict[str, Any] | None) -> str:
    return "-" if check is None else f"{check['ops_on_edgetpu']}/{check['ops_total']}"


def _si(n: float) -> str:
    for div, suf in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(n) >= div:
            return f"{n / div:.1f}{suf}"
    return f"{n:.0f}"


def format_table(result: dict[str, Any]) -> str:
    """A readable fixed-width table of the rows."""
    raw = (result.get("raw_image_codecs") or {}).get("settings", [])
    # the raw input as an image file (and its rate on the same link) right after the message it competes with
    checked = any(r.get("robot_check") for r in result["rows"])
    head = ("cut", "robot MACs", "share", "robot params", "int8 bytes", "fits", "feature", "payload",
            "message", *(f"{k} msg" for k in raw), "% input", "msgs/s", *(f"{k} msgs/s" for k in raw),
            "xfer ms", "CPU ms", "TPU ms(est)", "accuracy", *(("mapped (emul.)",) if checked else ()))
    lines = []
    for r in result["rows"]:
        acc = r["accuracy"]
        lines.append((
            r["cut"], _si(r["robot_macs"]), f"{100 * r['robot_share']:.1f}%", _si(r["robot_params"]),
            f"{r['robot_param_bytes_int8'] / 2**20:.2f}MiB", "yes" if r["fits_on_chip"] else "NO",
            "x".join(map(str, r["feature_shape"])), f"{r['payload_bytes']}B", f"{r['message_bytes']}B",
            *(f"{r['raw_image_bytes'][k] + result['header_bytes']:.0f}B" for k in raw),
            f"{r['message_pct_of_input']:.3f}%", f"{r['messages_per_second']:.0f}",
            *(f"{r['raw_image_messages_per_second'][k]:.0f}" for k in raw), f"{r['transfer_ms']:.3f}",
            "-" if r["robot_cpu_ms"] is None else f"{r['robot_cpu_ms']:.1f}", f"~{r['edgetpu_ms_estimate']:.2f}",
            "-" if acc is None else (f"{100 * acc:.2f}%" if acc <= 1 else f"{acc:.2f}"),
            *((_mapped(r.get("robot_check")),) if checked else ())))
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" if i in (0, 6) else f"{{:>{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))] + [fmt.format(*line) for line in lines]
    return "\n".join(out)


def format_comparison(results: list[dict[str, Any]]) -> str:
    """Several task nets' rows side by side, cut by cut: robot MACs and parameters, on-chip fit, the robot
    side's ops mapped by the EMULATED Edge TPU compiler (with ``check_inputs``), message bytes."""
    head = ("cut", "net", "robot MACs", "robot params", "int8 bytes", "fits", "ops mapped (emulated)",
            "tflite", "message", "whole net MACs")
    by_cut: dict[str, list[tuple[dict[str, Any], dict[str, Any]]]] = {}
    for res in results:
        for r in res["rows"]:
            by_cut.setdefault(r["cut"], []).append((res, r))
    lines = []
    for cut, pairs in by_cut.items():
        for res, r in pairs:
            c = r.get("robot_check")
            mapped = "-" if c is None else f"{c['ops_on_edgetpu']}/{c['ops_total']}" + (
                f" (CPU: {', '.join(c['ops_not_mapped'])})" if c["ops_not_mapped"] else "")
            lines.append((cut, str(res.get("recipe") or res["model"]), _si(r["robot_macs"]), _si(r["robot_params"]),
                          f"{r['robot_param_bytes_int8'] / 2**20:.2f}MiB", "yes" if r["fits_on_chip"] else "NO",
                          mapped, "-" if c is None else f"{c['tflite_bytes'] / 1024:.0f}KiB",
                          f"{r['message_bytes']}B", _si(res["full_model_macs"])))
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" if i in (0, 1, 6) else f"{{:>{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))] + [fmt.format(*line) for line in lines]
    shapes = ", ".join(f"{res.get('recipe') or res['model']} {'x'.join(map(str, res['input_shape']))}"
                       for res in results)
    return "\n".join([*out, f"inputs: {shapes}; Z = {results[0]['z']} + {results[0]['header_bytes']} B header"])


def plot(result: dict[str, Any], path: str | Path) -> Path:
    """``split.png``: robot MAC share, robot parameter bytes vs budget, bytes sent, accuracy -- against the cut."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    cuts = [r["cut"] for r in rows]
    x = np.arange(len(cuts))
    fig, axes = plt.subplots(4, 1, figsize=(max(6.0, 0.55 * len(cuts) + 3), 11), sharex=True)
    ax = axes[0]
    ax.plot(x, [100 * r["robot_share"] for r in rows], "o-")
    ax.set_ylabel("robot share of MACs (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{result['model']}, input {'x'.join(map(str, result['input_shape']))}, Z={result['z']}")
    ax = axes[1]
    ax.bar(x, [r["robot_param_bytes_int8"] / 2**20 for r in rows], color="tab:gray")
    ax.axhline(result["budget_bytes"] / 2**20, color="tab:red", ls="--", label="on-chip budget")
    ax.set_ylabel("robot int8 params (MiB)")
    ax.legend(loc="upper left")
    ax = axes[2]
    ax.semilogy(x, [r["feature_bytes_int8"] for r in rows], "s-", label="raw feature map (int8)")
    ax.semilogy(x, [r["message_bytes"] for r in rows], "o-", label=f"message (Z + {result['header_bytes']} B header)")
    ax.axhline(result["input_bytes"], color="k", ls=":", label="raw uint8 input")
    for k, b in (rows[0]["raw_image_bytes"] if rows else {}).items():
        ax.axhline(b + result["header_bytes"], ls="-.", lw=1, color="tab:purple" if "webp" in k else "tab:blue",
                   label=f"raw input as {k} (+ header)")
    ax.set_ylabel("bytes per frame")
    ax.legend(loc="center right", fontsize="small")
    ax = axes[3]
    accs = [r["accuracy"] for r in rows]
    if any(a is not None for a in accs):
        ax.plot(x, [np.nan if a is None else a for a in accs], "o-", color="tab:green")
        ax.set_ylabel("test accuracy")
    else:
        ax.text(0.5, 0.5, "no codec sweep given (--codecs)", ha="center", va="center", transform=ax.transAxes)
        ax.set_ylabel("test accuracy")
    ax.set_xticks(x, cuts)
    ax.set_xlabel("cut (robot runs up to and including this block)")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)
