"""What stays frozen across a sweep, computed once: data, the task network f, the cut, the codec inputs
(x itself, or the prefix's features) and the targets y = f(x); the codec each point builds on it, and
the evaluation of a codec through f.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tasknet_edge.codec.codec import Codec
from tasknet_edge.codec.message import resolve_kind
from tasknet_edge.codec.schemes import Scheme, task_loss, trains_on_expected_code
from tasknet_edge.data.layouts import split_notes
from tasknet_edge.errors import UserError
from tasknet_edge.models.regression import describe_metric
from tasknet_edge.models.store import folded_copy, load_task_model, tasknet_home
from tasknet_edge.recipes import get_recipe
from tasknet_edge.recipes.base import Recipe

from .hardware import channels_last
from .options import TrainOptions

SPLITS = ("train", "valid", "test")


@dataclass
class TrainingContext:
    """What stays frozen across a sweep: data, f, the cut, codec inputs and targets (computed once)."""

    recipe: Any
    data: Any
    task_model: nn.Module
    task_info: dict[str, Any]
    cut: str | None
    prefix: nn.Module | None
    suffix: nn.Module
    codec_in_shape: tuple[int, ...]
    inputs: dict[str, np.ndarray]  # codec inputs per split: x itself, or the prefix's features
    targets: dict[str, torch.Tensor]  # f(x) per split (logits or regression outputs)
    timings: dict[str, float] = field(default_factory=dict)
    train_suffix: nn.Module | None = None  # the frozen suffix with its batch norms folded (training steps only)
    cache_files: tuple[Path, ...] = ()  # the frozen outputs on disk it was built from (what a cluster worker needs)

    @property
    def task_sha256(self) -> str:
        return self.task_info["state_sha256"]


def build_context(recipe: Recipe | str, *, cut: str | None = None, opts: TrainOptions | None = None,
                  home: Path | None = None, log: Callable[[str], None] = print,
                  max_z: int | None = None) -> TrainingContext:
    """Load data and the frozen task model, split it at ``cut``, and cache f(x) and the prefix's features.

    ``max_z``: the largest Z that will be trained; more than the codec's input values is refused before
    any cache is written."""
    from .cache import cache_file, cache_key, cached_features, cached_targets

    opts = opts or TrainOptions()
    recipe = get_recipe(recipe) if isinstance(recipe, str) else recipe
    if cut is not None:
        valid = recipe.cuts()
        if cut not in valid and not recipe.any_module_path:
            raise UserError(f"unknown cut {cut!r} for recipe {recipe.name!r}; valid: {', '.join(valid) or 'none'}")
    data = recipe.load_data(opts.data_dir)
    for line in split_notes(data.info):
        log(line)
    if opts.limit:
        data = replace(data, train=data.train.head(opts.limit), valid=data.valid.head(max(opts.limit // 5, 200)))
    if opts.test_limit:
        data = replace(data, test=data.test.head(opts.test_limit))
    task_model, info = load_task_model(recipe, data, home, log=log)  # made for the data as it is, not its views
    augment = data.train.resolve_augment(opts.augment)
    if opts.augment == "auto":
        log(f"augment auto: {augment}" + (" (each training image also flipped: 4x a small split)"
                                           if augment == "flips" else ""))
    if augment != "none":
        data = replace(data, train=data.train.augmented(augment))
    t0 = time.time()
    cache_dir = (home or tasknet_home()) / "cache" / recipe.name
    in_shape = tuple(recipe.input_shape)

    def key(c: str | None, s: str) -> str:
        views = f"-{augment}" if s == "train" and augment != "none" else ""
        return cache_key(info["state_sha256"], c, data.sha256, in_shape, f"{s}-n{len(getattr(data, s))}{views}")

    if cut is None:
        prefix, suffix = None, task_model
        inputs = {s: getattr(data, s).x for s in SPLITS}
        codec_in_shape = in_shape
    else:
        from tasknet_edge.split.cut import split_model

        sp = split_model(task_model, cut, in_shape)
        prefix, suffix = sp.prefix, sp.suffix
        codec_in_shape = tuple(sp.feature_shape)
    n_in = int(np.prod(codec_in_shape))
    if max_z is not None and max_z > n_in:
        raise UserError(f"Z = {max_z} is larger than the codec's input at cut {cut or 'none'} ({n_in} values, "
                        f"shape {codec_in_shape}); valid: 1 to {n_in}")
    if cut is not None:
        inputs = {s: cached_features(prefix, getattr(data, s).x, cache_dir, key(cut, s), progress=opts.progress,
                                     log=lambda m, s=s: log(f"{s}: {m} (prefix up to cut {cut})")) for s in SPLITS}
    targets = {s: cached_targets(task_model, getattr(data, s).x, cache_dir, key(None, s), progress=False,
                                 log=lambda m, s=s: log(f"{s}: {m}")) for s in SPLITS}
    # Channels-last convolutions: CPU conv (and above all depthwise-conv) backward is much faster in NHWC.
    # Values are unchanged.
    suffix.to(memory_format=torch.channels_last)
    # Training steps of the frozen schemes run a copy with folded batch norms (the same function, fewer
    # passes); evaluation and end-to-end use f itself.
    example = channels_last(torch.as_tensor(np.array(inputs["valid"][:16])))
    train_suffix, n_folded = folded_copy(suffix, example)
    train_suffix.to(memory_format=torch.channels_last)
    files = [cache_file(cache_dir, "targets", key(None, s)) for s in SPLITS]
    files += [cache_file(cache_dir, "features", key(cut, s)) for s in SPLITS] if cut is not None else []
    ctx = TrainingContext(recipe, data, task_model, info, cut, prefix, suffix, codec_in_shape, inputs, targets,
                          train_suffix=train_suffix, cache_files=tuple(files))
    ctx.timings["context_seconds"] = time.time() - t0
    log(f"context: {recipe.display_name} on {data.name}: {len(data.train)} train / {len(data.valid)} valid / {len(data.test)} test, "
        f"cut {cut or 'none'}, codec input {codec_in_shape}, task model {describe_metric(info, 'test')}, "
        f"{n_folded} batch norms folded for training "
        f"({ctx.timings['context_seconds']:.1f} s)")
    return ctx


def build_codec(recipe, in_shape: tuple[int, ...], z: int, *, variational: bool, cut: str | None,
                message: str = "scalar", softmax_gain: bool = False) -> Codec:
    """The codec for a recipe's input, or for the feature map at a cut."""
    n_in = int(np.prod(in_shape))
    if z > n_in:
        raise UserError(f"Z = {z} is larger than the codec's input ({n_in} values, shape {tuple(in_shape)})")
    if cut is None:
        kwargs = dict(recipe.codec_kwargs)
    else:
        from tasknet_edge.split.cut import feature_codec_kwargs

        kwargs = dict(feature_codec_kwargs(tuple(in_shape), z))
        kwargs.setdefault("out_activation", "none")
    return Codec(tuple(in_shape), z, variational=variational, message=message, softmax_gain=softmax_gain, **kwargs)


def make_codec(ctx: TrainingContext, scheme: Scheme, z: int, message: str = "scalar") -> Codec:
    kind = resolve_kind(message, z, scheme.variational)
    return build_codec(ctx.recipe, ctx.codec_in_shape, z, variational=scheme.variational, cut=ctx.cut,
                       message=kind, softmax_gain=trains_on_expected_code(scheme, z, kind))


@torch.no_grad()
def evaluate(ctx: TrainingContext, codec: Codec | None, task_net: nn.Module, split: str = "test",
             batch_size: int = 1000, limit: int | None = None) -> dict[str, float]:
    """Task metric of the int8-message pipeline in PyTorch (float32) on a split (its first ``limit``
    samples), task loss against f(x), reconstruction MSE per element."""
    x_all = ctx.inputs[split][:limit]
    y_all = ctx.targets[split][:limit]
    labels = torch.as_tensor(getattr(ctx.data, split).y[:limit])
    task_net.eval()
    if codec is not None:
        codec.eval()
    outs, se, n_el = [], 0.0, 0
    for i in range(0, len(x_all), batch_size):
        x = channels_last(torch.from_numpy(np.array(x_all[i : i + batch_size])))  # a copy: memmaps are read-only
        if codec is None:
            x_hat = x
        else:
            x_hat, _, _ = codec(x)
            se += float((x_hat - x).pow(2).sum())
            n_el += x.numel()
        outs.append(task_net(x_hat))
    y_hat = torch.cat(outs)
    res = {"task_loss": float(task_loss(ctx.recipe.task, y_all, y_hat)),
           "recon_loss": se / n_el if n_el else 0.0}
    if ctx.recipe.task == "classification":
        res["accuracy"] = float((y_hat.argmax(1) == labels).float().mean())
        res["agreement_with_f"] = float((y_hat.argmax(1) == y_all.argmax(1)).float().mean())
    return res
