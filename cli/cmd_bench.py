"""``tasknet bench``: what each design choice costs.  ``tasknet bench split``: one row per cut."""

from __future__ import annotations

import click
from tasknet_edge.cli.main import top
from tasknet_edge.export.edgetpu_facts import DEFAULT_ON_CHIP_BUDGET_MIB


@top
@click.group("bench")
def bench() -> None:
    """Benchmarks: costs of splits, codecs and exported models."""


def _parse_cuts(text: str | None) -> list[str] | None:
    if text is None:
        return None
    cuts = [c.strip() for c in text.split(",") if c.strip()]
    if not cuts:
        from tasknet_edge.errors import UserError

        raise UserError(f"--cuts {text!r} names no cut; give a comma-separated list such as 2b,5c")
    return cuts


def _parse_robot_models(values: tuple[str, ...]) -> str | dict[str, str] | None:
    """``--robot-model PATH`` (one cut) or ``--robot-model CUT=PATH`` (repeatable)."""
    from tasknet_edge.errors import UserError

    if not values:
        return None
    if len(values) == 1 and "=" not in values[0]:
        return values[0]
    out: dict[str, str] = {}
    for v in values:
        cut, sep, path = v.partition("=")
        if not sep or not cut or not path:
            raise UserError(f"--robot-model {v!r}: with several models give CUT=MODEL.tflite for each")
        out[cut.strip()] = path.strip()
    return out


@bench.command("split")
@click.argument("recipe")
@click.option("--cuts", default=None, help="Comma-separated cuts (default: all of the recipe's), e.g. 2b,5c.")
@click.option("--z", "z", type=int, default=16, show_default=True, help="Bottleneck size Z (int8 values sent).")
@click.option("--input-size", type=int, default=None, help="Image side in pixels (default: the recipe's).")
@click.option("--link", default="2Mbit/s", show_default=True, help="Link rate: bit/s, kbit/s, Mbit/s, Gbit/s, kbps, ...")
@click.option("--codecs", "codecs", default=None, type=click.Path(file_okay=False),
              help="A codec sweep directory (metrics.json files) to fill the accuracy column.")
@click.option("--robot-model", "robot_model", multiple=True,
              help="Exported int8 robot .tflite to time instead of PyTorch: PATH (one cut) or CUT=PATH.")
@click.option("--budget-mib", type=float, default=DEFAULT_ON_CHIP_BUDGET_MIB, show_default=True,
              help="Edge TPU on-chip parameter budget in MiB.")
@click.option("--repeats", type=int, default=5, show_default=True, help="Timed runs per cut (median).")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output directory (default runs/bench-split-<recipe>).")
def split_cmd(recipe: str, cuts: str | None, z: int, input_size: int | None, link: str, codecs: str | None,
              robot_model: tuple[str, ...], budget_mib: float, repeats: int, out: str | None) -> None:
    """Per cut of RECIPE's task network: robot MACs and share, on-chip fit, bytes on the wire, link rate,
    robot CPU latency, Edge TPU latency (ESTIMATE) and accuracy (from --codecs).  Writes split.json,
    split.csv, split.png and manifest.json to --out."""
    import math
    from pathlib import Path

    from tasknet_edge.artifacts import check_output_dir, ensure_writable_dir, manifest, write_json, write_text
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.split import list_cuts
    from tasknet_edge.split_bench import bench_split, format_table, parse_link, plot, to_csv

    rec = get_recipe(recipe)
    link_bps = parse_link(link)
    if not 1 <= z <= 1 << 20:
        raise UserError(f"--z {z} must be a number of values in 1..{1 << 20}")
    if not (math.isfinite(budget_mib) and 0 < budget_mib <= 8):
        raise UserError(f"--budget-mib {budget_mib} must be in (0, 8] (the Edge TPU has 8 MiB of SRAM)")
    if not 1 <= repeats <= 1000:
        raise UserError(f"--repeats {repeats} must be in 1..1000")
    shape = tuple(rec.input_shape)
    if input_size is not None:
        if input_size < 8 or input_size > 4096:
            raise UserError(f"--input-size {input_size} is out of range; give a side in 8..4096 pixels")
        if len(shape) != 3:
            raise UserError(f"recipe {recipe!r} does not take images (input {shape}); leave out --input-size")
        shape = (shape[0], input_size, input_size)
    cut_list = _parse_cuts(cuts)
    robot = _parse_robot_models(robot_model)
    out_dir = check_output_dir(out or f"runs/bench-split-{recipe}")  # created only once there is a result

    model = rec.build_task_model(image_size=input_size) if input_size is not None else rec.build_task_model()
    if cut_list is None:
        cut_list = list(rec.cuts(model) or []) or list_cuts(model)
    click.echo(f"bench split {recipe}: {len(cut_list)} cut(s), input {'x'.join(map(str, shape))}, Z={z}, "
               f"link {link_bps:g} bit/s", err=True)
    result = bench_split(model, shape, cuts=cut_list, z=z, link_bps=link_bps, codec_sweep_dir=codecs,
                         robot_tflite=robot, repeats=repeats, budget_bytes=int(budget_mib * 2**20),
                         recipe=recipe, model_name=f"{recipe}: {type(model).__name__}")
    click.echo(format_table(result))
    for n in result["notes"]:
        click.echo(f"note: {n}", err=True)
    click.echo(f"Edge TPU ms is an ESTIMATE ({result['edgetpu_model']['formula']}); see split.json", err=True)
    ensure_writable_dir(out_dir)
    write_json(out_dir / "split.json", result)
    write_text(out_dir / "split.csv", to_csv(result))
    plot(result, out_dir / "split.png")
    config = {"command": "bench split", "recipe": recipe, "cuts": cut_list, "z": z, "input_shape": list(shape),
              "link_bits_per_second": link_bps, "codecs": codecs, "robot_model": robot,
              "budget_bytes": int(budget_mib * 2**20), "repeats": repeats}
    inputs = {}
    if isinstance(robot, str):
        inputs[robot] = _sha(robot)
    elif isinstance(robot, dict):
        inputs.update({p: _sha(p) for p in robot.values()})
    write_json(out_dir / "manifest.json", {**manifest(config, inputs),
                                           "outputs": ["split.json", "split.csv", "split.png"]})
    click.echo(f"wrote {Path(out_dir) / 'split.json'}, split.csv, split.png, manifest.json", err=True)


def _sha(path: str) -> str:
    from tasknet_edge.artifacts import sha256_file

    return sha256_file(path)
