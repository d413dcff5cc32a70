"""``tasknet check MODEL.tflite``: the emulated Edge TPU compiler check, as a command."""

from __future__ import annotations

from pathlib import Path

import click
from tasknet_edge.cli.budget import budget_option
from tasknet_edge.cli.main import top

from tasknet_edge.check.facts import DEFAULT_ON_CHIP_BUDGET_MIB, MIB


@top
@click.command("check")
@click.argument("model", type=click.Path(path_type=Path, dir_okay=True))
@budget_option(DEFAULT_ON_CHIP_BUDGET_MIB,
               "On-chip memory offered to parameters (MiB, more than 0, at most 8); what does not fit is reported "
               "as streamed. Real compilers offer 6.9-7.9 MiB on most models, far less on some.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Directory for <model>_edgetpu_check.log and .json [default: next to the model].")
@click.option("--json", "as_json", is_flag=True, help="Print the JSON report instead of the log.")
@click.option("--explain", "explain_index", type=click.IntRange(min=0), default=None, metavar="OP_INDEX",
              help="Print why operation OP_INDEX (as numbered in the JSON report) runs where it runs: its rule "
                   "or assumption, and for a data-dependency verdict the CPU operations it depends on.")
@click.pass_context
def check_cmd(ctx: click.Context, model: Path, budget_mib: float, out_dir: Path | None, as_json: bool,
              explain_index: int | None) -> None:
    """Judge MODEL.tflite the way edgetpu_compiler 16.0 would. This is an EMULATION (nothing is compiled; the
    log says so on its "compiled" lines); a real edgetpu_compiler on PATH runs too, and its verdict wins.

    \b
    Exit codes (this tool's own convention; the real compiler exits 0 even for a partial mapping):
      0: every operation maps to the Edge TPU and the parameters fit on-chip
      1: some operations run on the CPU, or parameters stream from host memory
      2: the compiler would reject the model, or it is not a valid TFLite file (one line on stderr)
    """
    import json  # here, not at the top: every start-up (tasknet --help too) would pay for it

    from tasknet_edge.check.emulator import check_model
    from tasknet_edge.check.explanation import explain, format_explanation
    from tasknet_edge.check.report import write_report

    report = check_model(model, on_chip_budget_bytes=round(budget_mib * MIB))
    why = explain(report, explain_index) if explain_index is not None else None  # a bad index: nothing written
    log_path, json_path = write_report(report, out_dir if out_dir is not None else model.parent)
    if why is not None:
        click.echo(json.dumps(why, indent=2) if as_json else format_explanation(why), nl=as_json)
    elif as_json:
        click.echo(json.dumps(report.to_dict(), indent=2))
    else:
        click.echo(report.to_log(), nl=False)
    click.echo(f"wrote {log_path} and {json_path}", err=True)
    ctx.exit(report.exit_code)
