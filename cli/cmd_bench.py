"""``tasknet bench``: what each design choice costs.  ``tasknet bench split``: one row per cut."""

from __future__ import annotations

import os

import click
from tasknet_edge.cli.budget import budget_option
from tasknet_edge.cli.main import top

from tasknet_edge.check.facts import DEFAULT_ON_CHIP_BUDGET_MIB

RAW_IMAGE_QUALITIES = ("jpeg=75", "webp=80")  # Pillow's defaults: what a user who does not tune sends
RAW_IMAGE_SAMPLES = 500  # validation inputs whose mean file size stands for the raw input
CHECK_SAMPLES = 200  # of those, the calibration set of --check's int8 robot models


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
@budget_option(DEFAULT_ON_CHIP_BUDGET_MIB, "Edge TPU on-chip parameter budget in MiB.")
@click.option("--repeats", type=int, default=5, show_default=True, help="Timed runs per cut (median).")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output directory (default runs/bench-split-<recipe>).")
@click.option("--image-quality", "image_quality", multiple=True, default=RAW_IMAGE_QUALITIES, show_default=True,
              help="Raw input as an image file beside the message: FORMAT=Q (repeatable; Pillow's defaults, "
                   "'tasknet bench codecs' finds the quality within 1 pp); 'none' to leave it out.")
@click.option("--check/--no-check", "check", default=False, show_default=True,
              help="Export each cut's robot side to full-int8 TFLite and count the ops the EMULATED Edge TPU "
                   "compiler maps (20-60 s per cut).")
def split_cmd(recipe: str, cuts: str | None, z: int, input_size: int | None, link: str, codecs: str | None,
              robot_model: tuple[str, ...], budget_mib: float, repeats: int, out: str | None,
              image_quality: tuple[str, ...] = RAW_IMAGE_QUALITIES, check: bool = False) -> None:
    """Per cut of RECIPE's task network: robot MACs and share, on-chip fit, bytes on the wire, link rate,
    robot CPU latency, Edge TPU latency (ESTIMATE) and accuracy (from --codecs).  Writes split.json,
    split.csv, split.png and manifest.json to --out.

    RECIPE may list several recipes (terrain,terrain-b0: EfficientNet-Lite0 beside B0): each gets its
    own split.* in --out/<recipe>/, and compare.txt/compare.json put their rows side by side."""
    from pathlib import Path

    from tasknet_edge.bench.split import format_comparison, parse_link
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import (
        check_output_dir,
        ensure_writable_dir,
        manifest,
        write_json,
        write_text,
    )

    names = [r.strip() for r in recipe.split(",") if r.strip()]
    if not names or len(set(names)) != len(names):
        raise UserError(f"RECIPE {recipe!r}: give one recipe or distinct comma-separated ones (terrain,terrain-b0)")
    recs = [get_recipe(n) for n in names]
    link_bps = parse_link(link)
    if not 1 <= z <= 1 << 20:
        raise UserError(f"--z {z} must be a number of values in 1..{1 << 20}")
    if not 1 <= repeats <= 1000:
        raise UserError(f"--repeats {repeats} must be in 1..1000")
    if input_size is not None and not 8 <= input_size <= 4096:
        raise UserError(f"--input-size {input_size} is out of range; give a side in 8..4096 pixels")
    shapes = [_bench_shape(r, input_size) for r in recs]
    cut_list = _parse_cuts(cuts)
    robot = _parse_robot_models(robot_model)
    if robot is not None and len(recs) > 1:
        raise UserError("--robot-model times one recipe's exported model; benchmark that recipe alone")
    raw_codecs = _raw_codecs(image_quality)
    out_dir = check_output_dir(out or f"runs/bench-split-{'-vs-'.join(r.name for r in recs)}")  # created once there is a result
    config = {"command": "bench split", "recipe": recipe, "cuts": cut_list, "z": z, "link_bits_per_second": link_bps,
              "codecs": codecs, "robot_model": robot, "budget_bytes": int(budget_mib * 2**20), "repeats": repeats,
              "image_quality": list(image_quality), "check": check}
    results = []
    for rec, shape in zip(recs, shapes, strict=True):
        sub = out_dir if len(recs) == 1 else Path(out_dir) / rec.name
        results.append(_bench_one(rec, shape, input_size, cut_list, z, link_bps, codecs, robot, budget_mib, repeats,
                                  raw_codecs, check, sub, {**config, "recipe": rec.name, "input_shape": list(shape)}))
    if len(recs) > 1:
        click.echo(format_comparison(results))
        ensure_writable_dir(out_dir)
        write_text(Path(out_dir) / "compare.txt", format_comparison(results) + "\n")
        write_json(Path(out_dir) / "compare.json", {"recipes": names, "results": results,
                                                    "manifest": manifest(config)})
        click.echo(f"wrote {Path(out_dir) / 'compare.txt'}, compare.json", err=True)


def _bench_shape(rec, input_size: int | None) -> tuple[int, ...]:
    from tasknet_edge.errors import UserError

    shape = tuple(rec.input_shape)
    if input_size is not None:
        if len(shape) != 3:
            raise UserError(f"recipe {rec.name!r} does not take images (input {shape}); leave out --input-size")
        shape = (shape[0], input_size, input_size)
    return shape


def _bench_one(rec, shape, input_size, cut_list, z, link_bps, codecs, robot, budget_mib, repeats, raw_codecs, check,
               out_dir, config) -> dict:
    """One recipe's ``bench split``: rows, table, split.json/csv/png and manifest.json in ``out_dir``."""
    from pathlib import Path

    from tasknet_edge.bench.split import bench_split, format_table, plot, to_csv
    from tasknet_edge.bench.sweeps import load_sweep
    from tasknet_edge.errors import UserError
    from tasknet_edge.split.cut import list_cuts
    from tasknet_edge.store.artifacts import ensure_writable_dir, manifest, write_json, write_text

    raw_inputs, raw_note = _raw_inputs(rec, shape) if raw_codecs or check else (None, None)
    if check and raw_inputs is None:
        raise UserError(f"--check calibrates on the recipe's validation inputs; {rec.name!r} has none ({raw_note})")
    model = rec.build_task_model(image_size=input_size) if input_size is not None else rec.build_task_model()
    cuts = cut_list if cut_list is not None else (list(rec.cuts(model) or []) or list_cuts(model))
    if codecs is not None:  # a damaged sweep is refused before the first line of progress
        load_sweep(codecs, rec.name)
    click.echo(f"bench split {rec.display_name}: {len(cuts)} cut(s), input {'x'.join(map(str, shape))}, Z={z}, "
               f"link {link_bps:g} bit/s{', robot side checked (emulated Edge TPU)' if check else ''}", err=True)
    result = bench_split(model, shape, cuts=cuts, z=z, link_bps=link_bps, codec_sweep_dir=codecs,
                         robot_tflite=robot, repeats=repeats, budget_bytes=int(budget_mib * 2**20),
                         recipe=rec.name, model_name=f"{rec.display_name}: {type(model).__name__}",
                         raw_inputs=raw_inputs if raw_codecs else None, raw_codecs=raw_codecs,
                         check_inputs=raw_inputs[:CHECK_SAMPLES] if check else None, progress=check)
    if raw_note and raw_codecs:
        result["raw_image_codecs"]["source"] = raw_note
        result["notes"].append(f"raw-input image sizes: {raw_note}")
    click.echo(format_table(result))
    for n in result["notes"]:
        click.echo(f"note: {n}", err=True)
    click.echo(f"Edge TPU ms is an ESTIMATE ({result['edgetpu_model']['formula']}); see split.json", err=True)
    ensure_writable_dir(out_dir)
    write_json(Path(out_dir) / "split.json", result)
    write_text(Path(out_dir) / "split.csv", to_csv(result))
    plot(result, Path(out_dir) / "split.png")
    config = {**config, "cuts": cuts}
    inputs = {}
    if isinstance(robot, str):
        inputs[robot] = _sha(robot)
    elif isinstance(robot, dict):
        inputs.update({p: _sha(p) for p in robot.values()})
    write_json(Path(out_dir) / "manifest.json", {**manifest(config, inputs),
                                                "outputs": ["split.json", "split.csv", "split.png"]})
    click.echo(f"wrote {Path(out_dir) / 'split.json'}, split.csv, split.png, manifest.json", err=True)
    return result


def _raw_codecs(values: tuple[str, ...]) -> list:
    """``--image-quality`` -> image-codec settings ([] for 'none')."""
    from tasknet_edge.bench.classical import settings

    if [v.strip().lower() for v in values] in ([], ["none"]):
        return []
    q = _parse_qualities(values)
    return settings(list(q), q)


def _raw_inputs(rec, shape: tuple[int, ...]):
    """The first validation inputs of the recipe at the benchmarked size, and a note saying what they are;
    (None, note) for a recipe without image data."""
    from tasknet_edge.bench.classical import resize_inputs
    from tasknet_edge.errors import UserError

    load = getattr(rec, "load_data", None)
    try:
        x = load().valid.x[:RAW_IMAGE_SAMPLES] if load else None
    except (NotImplementedError, UserError) as e:
        return None, f"not measured ({str(e) or 'the recipe has no data'})"
    if x is None or x.ndim != 4 or x.shape[1] not in (1, 3) or min(x.shape[2:]) < 8:
        return None, "not measured (the recipe has no image data)"
    note = f"mean over the first {len(x)} validation inputs of {rec.name!r}"
    if tuple(x.shape[1:]) != tuple(shape):
        note += (f", resized from {x.shape[-1]} to {shape[-1]} px (smoother than a camera frame of that size: "
                 f"a lower bound on its file size)")
        x = resize_inputs(x, shape[-2:])
    return x, note


def _sha(path: str) -> str:
    from tasknet_edge.store.artifacts import sha256_file

    return sha256_file(path)


@bench.command("link")
@click.argument("run_dir", type=click.Path())
@click.option("--robots", type=int, default=64, show_default=True, help="Simulated robots (one Zenoh session each).")
@click.option("--procs", type=int, default=2, show_default=True, help="Processes the simulated robots run in.")
@click.option("--duration", type=float, default=5.0, show_default=True, help="Seconds per phase.")
@click.option("--window", type=int, default=8, show_default=True, help="Messages in flight per robot.")
@click.option("--batch", type=int, default=8, show_default=True, help="Messages per frame in the batched phases.")
@click.option("--loss", type=float, default=0.05, show_default=True, help="EMULATED loss each way in the fault phase.")
@click.option("--link", default="0.5Mbit/s", show_default=True, help="EMULATED link rate of the link phase.")
@click.option("--delay-ms", type=float, default=10.0, show_default=True, help="EMULATED one-way delay of the link phase.")
@click.option("--phases", default="saturate,half,batched,faults,link,wire,tagged", show_default=True,
              help="Comma-separated phases to run.")
@click.option("--data", default=None, type=click.Path(dir_okay=False),
              help="Inputs (.npz with x, y) instead of the run's test split.")
@click.option("--limit", type=int, default=1000, show_default=True, help="Distinct inputs the robots replay.")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output directory (default runs/bench-link).")
def link_cmd(run_dir: str, robots: int, procs: int, duration: float, window: int, batch: int, loss: float, link: str,
             delay_ms: float, phases: str, data: str | None, limit: int, out: str | None) -> None:
    """64 simulated robots against one 'tasknet serve' on loopback (127.0.0.1 only, bounded in time):
    sustained messages/s, p50/p99 latency, framing bytes, and lost/duplicated/mismatched results across a
    server restart, robot restarts and EMULATED loss.  Writes link.json to --out and prints a table."""
    from pathlib import Path

    from tasknet_edge.errors import UserError
    from tasknet_edge.link.bench import bench_link, check_phases, format_table, prepare
    from tasknet_edge.link.emulator import parse_link
    from tasknet_edge.store.artifacts import ensure_writable_dir, manifest, write_json

    link_bps = parse_link(link)
    phase_list = check_phases(tuple(p.strip() for p in phases.split(",") if p.strip()))
    if limit < 1:
        raise UserError(f"--limit {limit} must be >= 1")
    if delay_ms < 0:
        raise UserError(f"--delay-ms {delay_ms} must be >= 0")
    out_dir = ensure_writable_dir(out or "runs/bench-link")
    prep = prepare(run_dir, data, limit)
    dep = prep["deployment"]
    click.echo(f"bench link: {robots} robots, {len(prep['payloads'])} real messages of {dep.message_bytes} B "
               f"(offline accuracy {prep['offline_accuracy']}), codec {dep.codec_id:03x}; the server model alone "
               f"answers {prep['server_model_messages_per_s']:.0f} msg/s here (batches of 256, one thread; "
               f"{prep['server_model_messages_per_s_all_cores']:.0f} on all {os.cpu_count()} cores, the most any "
               f"link could get answered)", err=True)
    result = bench_link(dep.export_dir, prep["payloads"], prep["expected"], dep.codec_id, robots=robots,
                        procs=procs, duration_s=duration, window=window, batch=batch, loss=loss, link_bps=link_bps,
                        delay_ms=delay_ms, phases=phase_list,
                        say=lambda s: click.echo(s, err=True))
    result["offline_accuracy"] = prep["offline_accuracy"]
    result["server_model_messages_per_s"] = prep["server_model_messages_per_s"]
    result["server_model_messages_per_s_all_cores"] = prep["server_model_messages_per_s_all_cores"]
    click.echo(format_table(result))
    for w in result["wire"]:
        click.echo(f"{w['phase']}: {w['frame_bytes_per_message_up']:.2f} B/msg in our frames, "
                   f"{w['tcp_stream_bytes_per_message_up']:.2f} B/msg on the TCP stream with Zenoh's framing "
                   f"(results {w['frame_bytes_per_message_down']:.2f} -> {w['tcp_stream_bytes_per_message_down']:.2f})")
    t = result["tag"]
    click.echo(f"framing: {result['header_bytes']} B per single-message frame, {result['batch_header_bytes']} B per "
               f"batch; shared-key tag +{t['tag_bytes_per_frame']} B/frame, encode+check "
               f"{t['encode_decode_us_plain']:.1f} -> {t['encode_decode_us_tagged']:.1f} us", err=True)
    config = {"command": "bench link", "run_dir": run_dir, "robots": robots, "procs": procs, "duration": duration, "window": window,
              "batch": batch, "loss": loss, "link_bits_per_second": link_bps, "delay_ms": delay_ms,
              "phases": phases, "data": data, "limit": limit}
    write_json(Path(out_dir) / "link.json", {**result, "manifest": manifest(config)})
    click.echo(f"wrote {Path(out_dir) / 'link.json'}", err=True)
def _parse_qualities(values: tuple[str, ...]) -> dict[str, list[int]]:
    """``--quality jpeg=1,5,10`` (repeatable) -> {format: qualities}."""
    from tasknet_edge.errors import UserError

    out: dict[str, list[int]] = {}
    for v in values:
        fmt, sep, qs = v.partition("=")
        try:
            if not sep:
                raise ValueError
            out[fmt.strip().lower()] = [int(q) for q in qs.split(",") if q.strip()]
        except ValueError:
            raise UserError(f"--quality {v!r}: give FORMAT=Q[,Q...] with integer qualities, e.g. jpeg=1,5,10") \
                from None
    return out


def _parse_scales(text: str) -> list[float]:
    from tasknet_edge.errors import UserError

    try:
        return [float(s) for s in text.split(",") if s.strip()] or [float("nan")]
    except ValueError:
        raise UserError(f"--scales {text!r}: give comma-separated side scales in (0, 1], e.g. 1,0.5") from None


@bench.command("codecs")
@click.argument("recipe")
@click.option("--codecs", "--sweep", "sweep", default=None, type=click.Path(file_okay=False),
              help="A 'tasknet train' sweep directory: its tasknet and task-agnostic points join the plot and the "
                   "headline ratio.")
@click.option("--formats", default="jpeg,webp,png", show_default=True, help="Image formats (Pillow): jpeg, webp, png.")
@click.option("--quality", "qualities", multiple=True,
              help="Qualities of one format, FORMAT=Q[,Q...] (repeatable; JPEG 1..100, WebP 0..100; default "
                   "jpeg=1,5,10,20,30,35,40,50,75,90 webp=0,1,2,3,4,5,10,20,30,50,75,90).")
@click.option("--scales", default="1", show_default=True,
              help="Side scales before coding, e.g. 1,0.5 (the server scales the decoded image back up).")
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Code only the first N inputs of each split (default: all); the entropy-coded learned points "
                   "are measured on the same inputs.")
@click.option("--tolerance-pp", type=click.FloatRange(min=0, max=100), default=1.0, show_default=True,
              help="'Within this many points of uncompressed accuracy' for the headline.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True, help="torch threads for f.")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output directory (default runs/bench-codecs-<recipe>).")
@click.option("--force", is_flag=True, help="Code every input again even if --out holds the same measurement.")
@click.option("--headline-scheme", default="tasknet", show_default=True,
              help="Which learned scheme of --codecs the headline ratio is for (e.g. task-aware).")
def codecs_cmd(recipe: str, sweep: str | None, formats: str, qualities: tuple[str, ...], scales: str,
               limit: int | None, tolerance_pp: float, threads: int, out: str | None, force: bool = False,
               headline_scheme: str = "tasknet") -> None:
    """What a user would send instead: every validation and test input of RECIPE coded as one JPEG, WebP and
    PNG file (bytes incl. headers) and f's accuracy on the decoded input, beside tasknet's points from
    --codecs.  Choices (the headline's settings) are made on the validation split; test figures are reported.
    Writes codecs.json, codecs.csv, codecs.png, codecs.txt and manifest.json to --out."""
    import time
    from pathlib import Path

    import torch

    from tasknet_edge.bench.classical import (
        csv_rows,
        format_table,
        headline,
        learned_points,
        measure,
        measure_key,
        plot,
        settings,
        stored_rows,
        to_csv,
    )
    from tasknet_edge.bench.split import HEADER_BYTES
    from tasknet_edge.codec.schemes import get_scheme
    from tasknet_edge.errors import UserError
    from tasknet_edge.models.store import load_task_model
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import (
        check_output_dir,
        ensure_writable_dir,
        manifest,
        write_json,
        write_text,
    )

    rec = get_recipe(recipe)
    setts = settings([f.strip().lower() for f in formats.split(",") if f.strip()], _parse_qualities(qualities),
                     _parse_scales(scales))
    if rec.task != "classification" or len(rec.input_shape) != 3:
        raise UserError(f"recipe {recipe!r} is not an image classifier; image codecs need one (mnist, terrain)")
    out_dir = check_output_dir(out or f"runs/bench-codecs-{rec.name}")
    learned = learned_points(sweep, rec.name, limit=limit) if sweep else []  # a bad sweep fails before any work
    get_scheme(headline_scheme)
    torch.set_num_threads(threads)
    data = rec.load_data()
    model, info = load_task_model(rec, data)
    splits = {"valid": data.valid.head(limit), "test": data.test.head(limit)}
    click.echo(f"bench codecs {rec.display_name}: {len(setts)} settings x {len(splits['valid'])} valid + "
               f"{len(splits['test'])} test inputs", err=True)
    key = measure_key(data.sha256, info["state_sha256"], limit)
    known = {} if force else stored_rows(out_dir / "codecs.json", key)
    reused = sorted(set(known) & {s.label for s in setts})
    if reused:
        click.echo(f"{len(reused)} of {len(setts)} settings were measured on the same inputs and task net in "
                   f"{out_dir / 'codecs.json'}: reused (--force to code them again)", err=True)
    t0 = time.time()
    result = measure(model, splits, setts, known=known, log=lambda m: click.echo(m, err=True))
    result["measure_seconds"] = time.time() - t0
    head = headline(result, learned, tolerance=tolerance_pp / 100, scheme=headline_scheme, header_bytes=HEADER_BYTES)
    rows = csv_rows(result, learned)
    text = format_table(rows, head, recipe)
    click.echo(text)
    ensure_writable_dir(out_dir)
    write_json(out_dir / "codecs.json", {"recipe": recipe, "measure_key": key, **result, "learned": learned,
                                         "headline": head})
    write_text(out_dir / "codecs.csv", to_csv(rows))
    write_text(out_dir / "codecs.txt", text + "\n")
    plot(out_dir / "codecs.png", result, learned, head,
         f"{rec.display_name}: f's test accuracy vs bytes per message ({len(splits['test'])} test inputs)")
    config = {"command": "bench codecs", "recipe": recipe, "sweep": sweep,
              "settings": [s.label for s in setts], "limit": limit, "tolerance_pp": tolerance_pp,
              "headline_scheme": headline_scheme,
              "threads": threads, "reused_settings": reused}
    inputs = {"data": data.sha256, "task_model": info["state_sha256"]}
    inputs.update({f"sweep/{p['source']}": _sha(str(Path(sweep) / p["source"])) for p in learned if "source" in p})
    write_json(out_dir / "manifest.json", {**manifest(config, inputs),
                                           "outputs": ["codecs.json", "codecs.csv", "codecs.png", "codecs.txt"]})
    click.echo(f"wrote {out_dir / 'codecs.json'}, codecs.csv, codecs.png, codecs.txt, manifest.json", err=True)
