"""``tasknet check MODEL.tflite``: the emulated Edge TPU compiler check, as a command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click
from tasknet_edge.cli.main import top
from tasknet_edge.export.edgetpu_facts import DEFAULT_ON_CHIP_BUDGET_MIB

from tasknet_edge.errors import UserError


@top
@click.command("check")
@click.argument("model", type=click.Path(path_type=Path, dir_okay=True))
@click.option("--budget-mib", type=float, default=DEFAULT_ON_CHIP_BUDGET_MIB, show_default=True,
              help="On-chip memory offered to parameters (MiB, 0 to 8); what does not fit is reported as "
                   "streamed. Real compilers offer 6.9-7.9 MiB on most models, far less on some.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Directory for <model>_edgetpu_check.log and .json [default: next to the model].")
@click.option("--json", "as_json", is_flag=True, help="Print the JSON report instead of the log.")
@click.pass_context
def check_cmd(ctx: click.Context, model: Path, budget_mib: float, out_dir: Path | None, as_json: bool) -> None:
    """Judge MODEL.tflite the way edgetpu_compiler 16.0 would. This is an EMULATION (nothing is compiled; the
    log says so on its "compiled" lines); a real edgetpu_compiler on PATH runs too, and its verdict wins.

    \b
    Exit codes (this tool's own convention; the real compiler exits 0 even for a partial mapping):
      0: every operation maps to the Edge TPU and the parameters fit on-chip
      1: some operations run on the CPU, or parameters stream from host memory
      2: the compiler would reject the model, or it is not a valid TFLite file (one line on stderr)
    """
    from tasknet_edge.export.edgetpu_check import MIB, ON_CHIP_SRAM_BYTES, check_model, write_report

    if not math.isfinite(budget_mib) or not 0 <= budget_mib * MIB <= ON_CHIP_SRAM_BYTES:
        raise UserError(f"--budget-mib {budget_mib} is out of range; valid: 0 to 8 (the Edge TPU has 8 MiB "
                        "of on-chip memory)")
    report = check_model(model, on_chip_budget_bytes=round(budget_mib * MIB))
    log_path, json_path = write_report(report, out_dir if out_dir is not None else model.parent)
    if as_json:
        click.echo(json.dumps(report.to_dict(), indent=2))
    else:
        click.echo(report.to_log(), nl=False)
    click.echo(f"wrote {log_path} and {json_path}", err=True)
    ctx.exit(report.exit_code)
