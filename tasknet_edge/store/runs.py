"""A trained run directory, loaded back as the two deployable halves: the robot side (prefix + encoder)
and the server side (decoder + the rest of the task network)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from tasknet_edge.codec.codec import Codec, RobotSide, ServerSide
from tasknet_edge.errors import UserError
from tasknet_edge.models.store import freeze, load_task_model
from tasknet_edge.recipes import get_recipe
from tasknet_edge.train.context import build_codec

from .artifacts import load_checkpoint
from .records import codec_matches, read_metrics, read_run_manifest, run_config


@dataclass
class LoadedRun:
    run_dir: Path
    config: dict[str, Any]
    metrics: dict[str, Any]
    manifest: dict[str, Any]
    recipe: Any
    data: Any
    codec: Codec
    robot: RobotSide
    server: ServerSide
    task_model: nn.Module
    codec_verified: bool = False  # codec.pt matched the sha256 its metrics.json recorded
    prior_table: Any = None  # the entropy coder's table fitted in training (int64 [Z, 256]); None for older runs


def load_run(run_dir: str | Path, *, load_data: bool = True, home: Path | None = None) -> LoadedRun:
    """Load a finished point of ``tasknet train``; a directory without a trained codec is a UserError."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"run directory {str(d)!r} does not exist")
    if not (d / "metrics.json").is_file() or not (d / "codec.pt").is_file():
        raise UserError(f"{str(d)!r} is not a trained run (no metrics.json and codec.pt); train one with "
                        f"'tasknet train'")
    metrics = read_metrics(d / "metrics.json", strict=False)
    if (d / "manifest.json").is_file():
        man = read_run_manifest(d / "manifest.json")
        cfg = run_config(man, d / "manifest.json")
    else:  # runs written before manifests
        man = {}
        cfg = run_config({"config": {k: metrics.get(k) for k in ("recipe", "scheme", "z", "lam", "cut")}},
                         d / "metrics.json")
    recipe = get_recipe(cfg["recipe"])
    # Runs written before codec hashes were recorded load unverified (export.json says so); any other
    # mismatch is refused before torch reads the file.
    verified = metrics.get("codec_sha256") is not None
    why = codec_matches(d, metrics) if verified else None
    if why is not None:
        raise UserError(f"run {str(d)!r} cannot be used: {why}; retrain it with 'tasknet train'")
    inputs = man.get("inputs") or {}
    made_on = inputs.get("data")
    # the data is read to check it, or (runs whose manifest names no data hash) to find their task model
    data = recipe.load_data(cfg.get("data_dir")) if load_data or not made_on else None
    if data is not None and made_on and made_on != data.sha256:
        raise UserError(f"run {str(d)!r} was trained on data {made_on[:12]} ({inputs.get('data_source')}), not this "
                        f"data {data.sha256[:12]} ({data.source}); retrain it with 'tasknet train'")
    task_model, info = load_task_model(recipe, data if data is not None else made_on, home)
    if not load_data:
        data = None
    want = inputs.get("task_model")
    if want and want != info["state_sha256"]:
        raise UserError(f"run {str(d)!r} was trained around another task model (hash {want[:12]}), not the stored "
                        f"one ({info['state_sha256'][:12]})")
    ckpt = load_checkpoint(d / "codec.pt", "codec checkpoint", sha256=metrics.get("codec_sha256"))
    try:
        if "codec_config" in ckpt:  # the architecture the codec was built with, stored with its weights
            codec = Codec.from_config(ckpt["codec_config"])
        else:  # runs written before checkpoints described themselves: today's factory
            codec = build_codec(recipe, tuple(ckpt["in_shape"]), int(ckpt["z"]),
                                variational=bool(ckpt["variational"]), cut=cfg.get("cut"),
                                message=str(ckpt.get("message", "scalar")))
        codec.load_state_dict(ckpt["codec"])
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
        raise UserError(f"codec checkpoint in {str(d)!r} is corrupt or does not match its config: "
                        f"{str(e).splitlines()[0][:200] if str(e) else type(e).__name__}") from None
    codec.eval()
    prefix, suffix = None, task_model
    if cfg.get("cut"):
        from tasknet_edge.split.cut import split_model

        sp = split_model(task_model, cfg["cut"], tuple(recipe.input_shape))
        prefix, suffix = sp.prefix, sp.suffix
    if "task" in ckpt and ckpt["task"]:  # end-to-end also trained the task network
        suffix.load_state_dict(ckpt["task"])
        freeze(suffix)
    robot = RobotSide(codec.encoder, prefix).eval()
    server = ServerSide(codec.decoder, suffix).eval()
    prior = None
    if ckpt.get("prior_table") is not None:
        from tasknet_edge.codec.message import check_prior

        try:
            prior = check_prior(ckpt["prior_table"], codec.z)
        except ValueError as e:
            raise UserError(f"codec checkpoint in {str(d)!r} has a bad prior table: {e}") from None
    return LoadedRun(d, cfg, metrics, man, recipe, data, codec, robot, server, task_model, verified, prior)
