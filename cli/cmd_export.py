"""``tasknet export``: a trained run -> robot.tflite + server.onnx, with the Edge TPU report and a parity table."""

from __future__ import annotations

import time
from typing import Any

import click
from tasknet_edge.cli.budget import budget_option
from tasknet_edge.cli.main import top

from tasknet_edge.check.facts import DEFAULT_ON_CHIP_BUDGET_MIB
from tasknet_edge.codec.message import SCALAR, kind


def _fmt(v: Any, pct: bool = False) -> str:
    if v is None:
        return "-"
    if pct:
        return f"{100 * v:.2f}%"
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _quant(t: dict[str, Any]) -> str:
    """'int8, scale 1/255, zero point -128' (the reciprocal form when the scale is 1/n)."""
    if t.get("scale") is None:
        return f"{t['type'].lower()}, not quantized"
    inv = 1.0 / t["scale"]
    scale = f"1/{round(inv)}" if abs(inv - round(inv)) < 1e-3 * inv else f"{t['scale']:.6g}"
    return f"{t['type'].lower()}, scale {scale}, zero point {t['zero_point']}"


def _output_means(rep: dict[str, Any]) -> str:
    n = rep["message_bytes"]
    if kind(rep.get("message", SCALAR.name)).learned_codes:
        return f" = {n} x 256 code logits; the message is their argmax ({n} byte(s), on the robot CPU)"
    if rep["robot_output"].get("scale"):
        return f" = the message ({n} bytes)"
    return f" -> rounded to the int8 message ({n} bytes)"


def parity_table(rep: dict[str, Any]) -> list[str]:
    """The figures that say whether the deployed pair behaves like the trained one."""
    ag = rep["message_agreement"]
    rows = [
        ("robot model", f"{rep['robot_tflite']} ({rep['robot_tflite_bytes']:,} B)"),
        ("robot input", _quant(rep["robot_input"]) + f", shape {rep['robot_input']['shape']}"),
        ("robot output", _quant(rep["robot_output"]) + _output_means(rep)),
        ("server model", f"{rep['server_onnx']} ({rep['server_onnx_bytes']:,} B, int8 [N, {rep['message_bytes']}] "
                         f"input; onnxruntime vs PyTorch max |diff| {rep['server_ort_vs_torch_max_abs_diff']:.2e})"),
        ("bytes equal to PyTorch", f"{_fmt(ag['exact_fraction'], True)} of {ag['values']:,} values "
                                   f"({_fmt(ag['samples_all_exact_fraction'], True)} of samples entirely)"),
    ]
    if not kind(rep.get("message", SCALAR.name)).learned_codes:  # code indices have no distance worth showing
        rows += [("within 1 step", _fmt(ag["within_1_step_fraction"], True)),
                 ("max difference", f"{ag['max_abs_steps']} step(s) of 1/128 (mean {ag['mean_abs_steps']:.3f})")]
    bound = (rep.get("tanh_input") or {}).get("grid_only_agreement")
    if bound and rep.get("target") == "edgetpu":
        rows.append(("TANH input grid alone", f"{_fmt(bound['exact_fraction'], True)} exact, max "
                     f"{bound['max_abs_steps']} step(s) (int8 input range [{bound['range'][0]:.2f}, "
                     f"{bound['range'][1]:.2f}]; the rest is int8 rounding upstream)"))
    if rep.get("task") == "classification":
        rows += [
            ("accuracy, deployed", f"{_fmt(rep['int8_test_accuracy'])}  (robot.tflite -> bytes -> server.onnx, "
                                        f"{rep['test_samples']} test samples)"),
            ("accuracy, PyTorch", f"{_fmt(rep['float_test_accuracy'])}  (float robot, int8 message as in training)"),
            ("same prediction", _fmt(rep["prediction_agreement"], True)),
        ]
    else:
        rows += [("MSE, deployed", _fmt(rep.get("int8_test_mse"))), ("MSE, PyTorch", _fmt(rep.get("float_test_mse")))]
    if rep.get("ops_on_edgetpu") is not None:
        rows.append(("Edge TPU (emulated)", f"{rep['ops_on_edgetpu']}/{rep['ops_total']} ops mapped, "
                                            f"verdict {rep['edgetpu_verdict']}; parameters {rep['param_bytes']:,} B "
                                            f"({rep['on_chip_param_bytes']:,} on-chip, "
                                            f"{rep['off_chip_param_bytes']:,} off-chip)"))
    else:
        rows.append(("operators", f"{rep['ops_total']} (parameters {rep['param_bytes']:,} B)"))
    rows.append(("export time", f"{rep['export_seconds']:.1f} s"))
    width = max(len(k) for k, _ in rows)
    return [f"  {k:<{width}}  {v}" for k, v in rows]


@top
@click.command("export")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--target", type=click.Choice(["edgetpu", "cpu"]), default="edgetpu", show_default=True,
              help="edgetpu: full-integer int8 robot model checked against the Edge TPU rules; "
                   "cpu: float32 robot model for a robot CPU.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Output directory (default RUN_DIR/export_<target>); replaced atomically.")
@click.option("--input-type", type=click.Choice(["int8", "uint8"]), default=None,
              help="Robot input tensor type for --target edgetpu (default int8; uint8 takes raw camera bytes).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Evaluate on the first N test samples only.")
@budget_option(None, f"On-chip parameter budget for the Edge TPU check (default {DEFAULT_ON_CHIP_BUDGET_MIB:g} MiB).")
def export_cmd(run_dir: str, target: str, out_dir: str | None, input_type: str | None, limit: int | None,
               budget_mib: float | None) -> None:
    """Export the trained run RUN_DIR: robot.tflite, server.onnx, export.json, manifest.json.

    Verifies the deployed pair on the test split (message bytes vs PyTorch, task accuracy through
    int8 TFLite -> bytes -> ONNX) and, for --target edgetpu, prints the emulated Edge TPU compiler
    report.  An op the Edge TPU cannot map is reported, not an error."""
    from tasknet_edge.errors import UserError

    if target == "cpu" and input_type is not None:
        raise UserError("--input-type applies to --target edgetpu; --target cpu writes a float32 model")
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        click.echo(f"[{time.perf_counter() - t0:6.1f} s] {msg}", err=True)

    def log(text: str) -> None:
        click.echo("--- Edge TPU compiler report (EMULATION, not edgetpu_compiler) ---")
        click.echo(text.rstrip("\n"))
        click.echo("--- end of emulated report ---")

    from pathlib import Path

    from tasknet_edge.planning.export import is_planning_run

    if is_planning_run(Path(run_dir)):  # a planner point: its server takes side inputs, its metric is planning
        from tasknet_edge.planning.export import export_point

        if target != "edgetpu" or input_type is not None or limit is not None or budget_mib is not None:
            raise UserError("a planning run exports for --target edgetpu only, with no other options")
        export_point(run_dir, out_dir or Path(run_dir) / "export_edgetpu", log=progress)
        return
    from tasknet_edge.export.runs_export import export_run

    rep = export_run(run_dir, target=target, out_dir=out_dir, input_type=input_type or "int8", limit=limit,
                     budget_mib=budget_mib, log=log, progress=progress)
    click.echo("Parity of the exported pair:")
    for line in parity_table(rep):
        click.echo(line)
    click.echo(f"wrote {rep['out_dir']}")
