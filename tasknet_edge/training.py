"""The co-design training core: Algorithm 1 of the paper, and sweeps over Z, lambda and schemes.

A :class:`TrainingContext` holds what is frozen for a whole sweep and is computed once: the data, the
task network f, the cut (prefix on the robot, suffix on the server), the prefix's features and the
targets ``y = f(x)`` on the training set.  Each point of a sweep then trains only an encoder/decoder
(and, for ``end-to-end``, a copy of f) and writes a run directory::

    <out>/<scheme>_z<Z>_lam<lambda>[_cut<b>]/
        manifest.json   config, package versions, data and task-model hashes
        codec.pt        trained weights (weights_only loadable)
        metrics.json    written last: its presence means the point is finished

A finished point with the same config is never retrained, so an interrupted sweep resumes where it
stopped (an unfinished point resumes from its last epoch checkpoint).
"""

from __future__ import annotations

import copy
import math
import resource
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .artifacts import (
    atomic_path,
    check_output_dir,
    ensure_writable_dir,
    load_checkpoint,
    manifest,
    read_json,
    save_checkpoint,
    write_json,
)
from .codec import MESSAGES, Codec
from .errors import UserError
from .recipes import get_recipe
from .schemes import Scheme, effective_lam, get_scheme, objective, task_loss
from .task_models import folded_copy, load_task_model, tasknet_home


@dataclass
class TrainOptions:
    """How each point is trained.  Defaults fit a full MNIST sweep in minutes on two CPU cores."""

    epochs: int = 3
    # Epochs of the task-agnostic fit (None: ``epochs``).  It learns reconstruction alone, which converges
    # far more slowly than the task objectives (terrain 5c, 10 epochs: the same feature MSE at every Z from
    # 8 to 128) and costs no suffix passes, so a recipe gives it more: the benchmark must be a converged fit.
    baseline_epochs: int | None = None
    batch_size: int = 128
    lr: float = 3e-3
    seed: int = 0
    limit: int | None = None  # use only the first N training samples (tests, quick looks)
    test_limit: int | None = None  # evaluate on the first N test samples
    targets: str = "task"  # "task": y = f(x) (Algorithm 1); "labels": the data's own labels
    warmup_steps: int = 200  # reconstruction-only steps first, so x_hat starts on the data manifold
    temperature: float = 1.0  # distillation temperature of the classification task loss (reported loss: T = 1)
    precision: str = "auto"  # training arithmetic: "bf16" autocast, "fp32", or "auto" (bf16 where the CPU has it)
    message: str = "auto"  # message bytes: "scalar", "categorical", or "auto" (see message_kind)
    max_restarts: int = 2  # retries of a stuck or non-monotone point
    data_dir: str | None = None
    progress: bool = True

    def validate(self) -> None:
        if self.epochs < 1:
            raise UserError(f"epochs must be >= 1, got {self.epochs}")
        if self.baseline_epochs is not None and self.baseline_epochs < 1:
            raise UserError(f"baseline epochs must be >= 1, got {self.baseline_epochs}")
        if self.batch_size < 1:
            raise UserError(f"batch size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UserError(f"learning rate must be > 0, got {self.lr}")
        if self.targets not in ("task", "labels"):
            raise UserError(f"unknown targets {self.targets!r}; valid: labels, task")
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise UserError(f"temperature must be > 0, got {self.temperature}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise UserError(f"unknown precision {self.precision!r}; valid: auto, bf16, fp32")
        if self.message not in ("auto", *MESSAGES):
            raise UserError(f"unknown message kind {self.message!r}; valid: auto, {', '.join(MESSAGES)}")
        if self.warmup_steps < 0:
            raise UserError(f"warm-up steps must be >= 0, got {self.warmup_steps}")
        if self.limit is not None and self.limit < 1:
            raise UserError(f"limit must be >= 1, got {self.limit}")


def train_options(recipe_name: str, **overrides: Any) -> TrainOptions:
    """TrainOptions for a recipe: its ``train_defaults``, then every override that is not None.

    Overriding ``epochs`` alone sets them for every scheme (the recipe's ``baseline_epochs`` is dropped).
    """
    recipe = get_recipe(recipe_name)
    given = {k: v for k, v in overrides.items() if v is not None}
    defaults = dict(getattr(recipe, "train_defaults", {}))
    if "epochs" in given and "baseline_epochs" not in given:
        defaults.pop("baseline_epochs", None)
    opts = TrainOptions(**{**defaults, **given})
    opts.validate()
    return opts


def scheme_options(opts: TrainOptions, scheme: str) -> TrainOptions:
    """The options one scheme's points train with: a reconstruction-only codec (task-agnostic) takes
    ``baseline_epochs`` when set."""
    s = get_scheme(scheme)
    baseline = s.trains_codec and not s.uses_task
    epochs = opts.baseline_epochs if baseline and opts.baseline_epochs else opts.epochs
    return replace(opts, epochs=epochs, baseline_epochs=None)


STUCK_AFTER = 0.3  # share of the epochs after which a near-chance point counts as stuck
EPOCH_VALID_SAMPLES = 2000  # valid samples scored after each epoch (~1/5 of MNIST's: ~8% of a point's time)
# A VAE's KL term is annealed in over its first epoch (weight 0 -> 1), the standard remedy for posterior
# collapse: without it the MNIST VAE sat at 10-25% accuracy for 3 epochs and reached 74.46% at Z = 32 in 5
# epochs (88.07% in 20); with it, 90.27% in 5.
KL_WARMUP_EPOCHS = 1.0
AUTO_CATEGORICAL_MAX_Z = 2  # "auto" sends categorical bytes up to this Z, scalar bytes above it


def message_kind(message: str, z: int, scheme: Scheme) -> str:
    """The message kind a point is trained with.  "auto": categorical for Z <= 2, where a scalar byte or two
    must lay every class out along a line or a plane and errs between neighbours (MNIST tasknet, 5 epochs:
    Z = 1 89.3% scalar / 96.8% categorical, Z = 2 96.6% / 97.7%), scalar above (Z = 3 98.4% scalar /
    97.9% categorical, and Z outputs instead of Z x 256).  A variational codec (the task-agnostic VAE)
    always sends scalars: its KL term is defined on a continuous code."""
    if scheme.variational:
        return "scalar"
    if message == "auto":
        return "categorical" if z <= AUTO_CATEGORICAL_MAX_Z else "scalar"
    return message


def use_bf16(precision: str) -> bool:
    """Whether training steps run under bfloat16 autocast.  "auto" picks it where the CPU has native bf16
    (AVX512-BF16 or AMX): there a codec + f step is ~1.5x faster.  Evaluation is always float32, so every
    accuracy reported is that of the float32/int8 pipeline that is deployed."""
    if precision != "auto":
        return precision == "bf16"
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:
        return False


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """A batch of images or feature maps in NHWC memory order (the layout the fast CPU kernels use)."""
    return x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def point_name(scheme: str, z: int | None, lam: float, cut: str | None) -> str:
    name = f"{scheme}_z{z}_lam{lam:g}" if z is not None else scheme
    return f"{name}_cut{cut}" if cut else name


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

    @property
    def task_sha256(self) -> str:
        return self.task_info["state_sha256"]


def build_context(recipe_name: str, *, cut: str | None = None, opts: TrainOptions | None = None,
                  home: Path | None = None, log: Callable[[str], None] = print) -> TrainingContext:
    """Load data and the frozen task model, split it at ``cut``, and cache f(x) and the prefix's features."""
    opts = opts or TrainOptions()
    recipe = get_recipe(recipe_name)
    if cut is not None:
        valid = recipe.cuts()
        if cut not in valid:
            raise UserError(f"unknown cut {cut!r} for recipe {recipe.name!r}; valid: {', '.join(valid) or 'none'}")
    data = recipe.load_data(opts.data_dir)
    if opts.limit:
        data = replace(data, train=data.train.head(opts.limit), valid=data.valid.head(max(opts.limit // 5, 200)))
    if opts.test_limit:
        data = replace(data, test=data.test.head(opts.test_limit))
    task_model, info = load_task_model(recipe, home)
    t0 = time.time()
    cache_dir = (home or tasknet_home()) / "cache" / recipe.name
    if cut is None:
        prefix, suffix = None, task_model
        inputs = {s: getattr(data, s).x for s in ("train", "valid", "test")}
        codec_in_shape = tuple(recipe.input_shape)
    else:
        from .feature_cache import cached_features
        from .split import split_model

        sp = split_model(task_model, cut, tuple(recipe.input_shape))
        prefix, suffix = sp.prefix, sp.suffix
        codec_in_shape = tuple(sp.feature_shape)
        inputs = {}
        for s in ("train", "valid", "test"):
            split = getattr(data, s)
            key = f"{info['state_sha256'][:16]}-{data.sha256[:16]}-cut{cut}-{s}-n{len(split)}"
            inputs[s] = cached_features(prefix, split.x, cache_dir, key, progress=opts.progress)
    targets = {}
    for s in ("train", "valid", "test"):
        targets[s] = _cached_targets(task_model, getattr(data, s).x, cache_dir,
                                     f"{info['state_sha256'][:16]}-{data.sha256[:16]}-{s}-n{len(getattr(data, s))}")
    # Channels-last convolutions: CPU conv (and above all depthwise-conv) backward is much faster in NHWC
    # (EfficientNet-B0 suffix at 5c, fwd + bwd: 246 -> 89 ms; MNIST f: 31 -> 17 ms).  Values are unchanged.
    suffix.to(memory_format=torch.channels_last)
    # Training steps of the frozen schemes run a copy with folded batch norms (the same function, fewer
    # passes); evaluation and end-to-end use f itself.
    example = channels_last(torch.as_tensor(np.array(inputs["valid"][:16])))
    train_suffix, n_folded = folded_copy(suffix, example)
    train_suffix.to(memory_format=torch.channels_last)
    ctx = TrainingContext(recipe, data, task_model, info, cut, prefix, suffix, codec_in_shape, inputs, targets,
                          train_suffix=train_suffix)
    ctx.timings["context_seconds"] = time.time() - t0
    log(f"context: {recipe.name} {len(data.train)} train / {len(data.valid)} valid / {len(data.test)} test, "
        f"cut {cut or 'none'}, codec input {codec_in_shape}, task model test accuracy "
        f"{info['test_accuracy']:.4f}, {n_folded} batch norms folded for training "
        f"({ctx.timings['context_seconds']:.1f} s)")
    return ctx


@torch.no_grad()
def _batched(fn: Callable[[torch.Tensor], torch.Tensor], x: np.ndarray, batch_size: int = 1000) -> torch.Tensor:
    outs = [fn(torch.as_tensor(np.asarray(x[i : i + batch_size]))) for i in range(0, len(x), batch_size)]
    return torch.cat(outs) if outs else torch.empty(0)


def _cached_targets(model: nn.Module, x: np.ndarray, cache_dir: Path, key: str) -> torch.Tensor:
    """f(x) for a whole split, computed once and kept on disk (f is frozen, so it never changes)."""
    path = cache_dir / f"targets-{key}.npy"
    if path.is_file():
        try:
            return torch.from_numpy(np.load(path, allow_pickle=False))
        except (ValueError, OSError):
            path.unlink(missing_ok=True)  # a damaged cache is recomputed, never trusted
    out = _batched(model, x)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, out.numpy(), allow_pickle=False)
    return out


def build_codec(recipe, in_shape: tuple[int, ...], z: int, *, variational: bool, cut: str | None,
                message: str = "scalar") -> Codec:
    """The codec for a recipe's input, or for the feature map at a cut."""
    n_in = int(np.prod(in_shape))
    if z > n_in:
        raise UserError(f"Z = {z} is larger than the codec's input ({n_in} values, shape {tuple(in_shape)})")
    if cut is None:
        kwargs = dict(recipe.codec_kwargs)
    else:
        from .split import feature_codec_kwargs

        kwargs = dict(feature_codec_kwargs(tuple(in_shape), z))
        kwargs.setdefault("out_activation", "none")
    return Codec(tuple(in_shape), z, variational=variational, message=message, **kwargs)


def make_codec(ctx: TrainingContext, scheme: Scheme, z: int, message: str = "scalar") -> Codec:
    return build_codec(ctx.recipe, ctx.codec_in_shape, z, variational=scheme.variational, cut=ctx.cut,
                       message=message_kind(message, z, scheme))


@torch.no_grad()
def evaluate(ctx: TrainingContext, codec: Codec | None, task_net: nn.Module, split: str = "test",
             batch_size: int = 1000, limit: int | None = None) -> dict[str, float]:
    """Task metric of the int8-message pipeline on a split (its first ``limit`` samples), task loss against
    f(x), reconstruction MSE."""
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


def _stuck(ctx: TrainingContext, scheme: Scheme, valid_acc: float | None) -> bool:
    """A classifier's codec is stuck when its accuracy is near chance: the failure mode of small Z."""
    if not scheme.uses_task or valid_acc is None or ctx.recipe.task != "classification":
        return False
    return valid_acc < min(0.5, 3.0 / max(ctx.recipe.num_classes, 2))


def _train_once(ctx: TrainingContext, scheme: Scheme, z: int, lam: float, opts: TrainOptions, seed: int,
                lr: float, run_dir: Path, log: Callable[[str], None]) -> tuple[Codec, nn.Module, dict[str, Any]]:
    """One training attempt of Algorithm 1.  Resumes from ``last.pt`` when it belongs to this attempt."""
    from tqdm import tqdm

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    codec = make_codec(ctx, scheme, z, opts.message).to(memory_format=torch.channels_last)
    task_net = ctx.train_suffix if ctx.train_suffix is not None else ctx.suffix
    if scheme.trains_task:  # end-to-end: f is trainable, initialised from the pre-trained weights
        task_net = copy.deepcopy(ctx.suffix)
        for p in task_net.parameters():
            p.requires_grad_(True)
    eval_net = task_net if scheme.trains_task else ctx.suffix  # accuracy is always that of f itself
    params = list(codec.parameters()) + (list(task_net.parameters()) if scheme.trains_task else [])
    opt = torch.optim.Adam(params, lr=lr)
    x_all = ctx.inputs["train"]
    y_all = ctx.targets["train"]
    labels_all = torch.as_tensor(ctx.data.train.y)
    n = len(x_all)
    steps_per_epoch = (n + opts.batch_size - 1) // opts.batch_size
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=opts.epochs * steps_per_epoch,
                                                pct_start=0.15)
    warmup = min(opts.warmup_steps, opts.epochs * steps_per_epoch // 4)  # never more than a quarter of training
    start_epoch, history = 0, []
    last = run_dir / "last.pt"
    # An epoch checkpoint is resumed only by the very same attempt: same scheme, Z, lambda, options, seed, lr.
    attempt_key = repr(sorted({**_point_config(ctx.recipe.name, scheme.name, z, lam, ctx.cut, opts),
                               "attempt_seed": seed, "attempt_lr": lr}.items()))
    if last.is_file():
        state = load_checkpoint(last, "epoch checkpoint")
        if state.get("attempt") == attempt_key:
            codec.load_state_dict(state["codec"])
            opt.load_state_dict(state["opt"])
            sched.load_state_dict(state["sched"])
            if scheme.trains_task:
                task_net.load_state_dict(state["task"])
            gen.set_state(state["gen"])
            start_epoch, history = int(state["epoch"]), list(state["history"])
            log(f"  resuming from epoch {start_epoch}")
    stuck = False
    bf16 = use_bf16(opts.precision)
    for epoch in range(start_epoch, opts.epochs):
        codec.train()
        task_net.train() if scheme.trains_task else task_net.eval()
        perm = torch.randperm(n, generator=gen)
        bar = tqdm(range(0, n, opts.batch_size), desc=f"  epoch {epoch + 1}/{opts.epochs}", leave=False,
                   disable=not opts.progress, unit="batch")
        total = 0.0
        for i in bar:
            bidx = perm[i : i + opts.batch_size].numpy()
            if isinstance(x_all, np.memmap):  # sorted reads are sequential on disk
                bidx = np.sort(bidx)
            x, idx = channels_last(torch.as_tensor(np.asarray(x_all[bidx]))), torch.as_tensor(bidx)
            # A schedule against the collapse of small bottlenecks: the first steps fit reconstruction only
            # (cheap: f is not run), so the task loss starts from images f can read.
            step = epoch * steps_per_epoch + i // opts.batch_size
            warm = scheme.uses_task and not scheme.trains_task and step < warmup
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                x_hat, _, kl = codec(x)
                y_hat = task_net(x_hat) if scheme.uses_task and not warm else None
            x_hat, y_hat = x_hat.float(), (y_hat.float() if y_hat is not None else None)
            loss = objective(scheme, ctx.recipe.task, lam, x=x, x_hat=x_hat, y=y_all[idx], y_hat=y_hat,
                             kl=kl * min(1.0, (step + 1) / (KL_WARMUP_EPOCHS * steps_per_epoch)),
                             labels=labels_all[idx] if opts.targets == "labels" else None,
                             temperature=opts.temperature)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        # Per-epoch figures only watch the run (history, stuck detection): a slice of the valid split
        # does; train_point judges the finished attempt on all of it.
        val = evaluate(ctx, codec, eval_net, "valid", limit=EPOCH_VALID_SAMPLES)
        history.append({"epoch": epoch + 1, "train_objective": total / n, **{f"valid_{k}": v for k, v in val.items()}})
        log(f"  epoch {epoch + 1}/{opts.epochs}: objective {total / n:.4f}, valid "
            + ", ".join(f"{k} {v:.4f}" for k, v in val.items()))
        save_checkpoint(last, {"codec": codec.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                               "task": task_net.state_dict() if scheme.trains_task else {},
                               "gen": gen.get_state(), "epoch": epoch + 1, "history": history,
                               "attempt": attempt_key})
        # Judged only after the first 30% of the epochs: a hard point (terrain cut 2b, Z = 8: 17-24% after
        # epoch 1 of 10, chance 12.5%) is still in its learning-rate warm-up there, not stuck.
        if epoch + 1 >= math.ceil(STUCK_AFTER * opts.epochs) and _stuck(ctx, scheme, val.get("accuracy")):
            stuck = True
            break
    return codec, eval_net, {"history": history, "stuck": stuck}


def train_point(ctx: TrainingContext, scheme_name: str, z: int | None, lam: float, run_dir: Path,
                opts: TrainOptions, *, floor_accuracy: float | None = None,
                log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train one (scheme, Z, lambda) point and return its metrics.

    Recovery: a run stuck near chance accuracy, or one that falls more than 0.5 points below a smaller
    Z of the same sweep (``floor_accuracy``), is restarted with a new seed and a lower learning rate, up to
    ``opts.max_restarts`` times; the best attempt by validation accuracy is kept and the metrics say so.
    """
    scheme = get_scheme(scheme_name)
    lam = effective_lam(scheme, lam)
    opts = scheme_options(opts, scheme.name)
    recipe = ctx.recipe
    in_bytes = int(np.prod(recipe.input_shape))
    base = {"recipe": recipe.name, "scheme": scheme.name, "z": z, "lam": lam, "cut": ctx.cut,
            "task_metric": "accuracy" if recipe.task == "classification" else "task_loss",
            "uncompressed_test_accuracy": ctx.task_info.get("test_accuracy")}
    t0 = time.time()
    if not scheme.trains_codec:
        res = evaluate(ctx, None, ctx.suffix, "test")  # the inputs are the prefix's features at a cut
        return {**base, "z": None, "test_accuracy": res.get("accuracy"), "task_loss": res["task_loss"],
                "recon_loss": 0.0, "payload_bytes": in_bytes, "payload_bytes_float32": 4 * in_bytes,
                "train_seconds": 0.0, "restarts": 0, "recovered": False, "peak_rss_mib": peak_rss_mib()}
    if z is None or z < 1:
        raise UserError(f"Z must be >= 1, got {z}")
    attempts: list[dict[str, Any]] = []
    best = None
    for attempt in range(opts.max_restarts + 1):
        seed = opts.seed + 1000 * attempt
        lr = opts.lr / (2 ** attempt)
        if attempt:
            log(f"  restart {attempt}/{opts.max_restarts} (seed {seed}, lr {lr:g}): {attempts[-1]['reason']}")
            (run_dir / "last.pt").unlink(missing_ok=True)
        codec, task_net, info = _train_once(ctx, scheme, z, lam, opts, seed, lr, run_dir, log)
        val = evaluate(ctx, codec, task_net, "valid")
        acc = val.get("accuracy")
        reason = None
        if info["stuck"]:
            reason = f"stuck near chance (valid accuracy {acc:.3f})"
        elif floor_accuracy is not None and acc is not None and acc < floor_accuracy - 0.005:
            reason = f"valid accuracy {acc:.4f} below a smaller Z's {floor_accuracy:.4f} by more than 0.5 points"
        attempts.append({"seed": seed, "lr": lr, "valid": val, "reason": reason, "epochs": len(info["history"])})
        # Prefer a healthy attempt over a stuck or non-monotone one, then the better validation score.
        score = (reason is None, acc if acc is not None else -val["task_loss"])
        if best is None or score > best[0]:
            best = (score, codec, task_net, info, attempt)
        if reason is None:
            break
    assert best is not None
    _, codec, task_net, info, chosen = best
    test = evaluate(ctx, codec, task_net, "test")
    ckpt = {"codec": codec.state_dict(), "z": z, "in_shape": list(ctx.codec_in_shape),
            "variational": scheme.variational, "message": codec.message}
    if scheme.trains_task:
        ckpt["task"] = task_net.state_dict()
    save_checkpoint(run_dir / "codec.pt", ckpt)
    (run_dir / "last.pt").unlink(missing_ok=True)
    return {
        **base,
        "test_accuracy": test.get("accuracy"),
        "task_loss": test["task_loss"],
        "recon_loss": test["recon_loss"],
        "agreement_with_f": test.get("agreement_with_f"),
        "message": codec.message,
        "payload_bytes": z,  # one byte per value: exactly the message the robot sends
        "payload_bytes_float32": 4 * z,  # the paper's figure (Z float32 values)
        "train_seconds": time.time() - t0,
        "epochs": opts.epochs,
        "training_precision": "bf16" if use_bf16(opts.precision) else "fp32",
        "restarts": len(attempts) - 1,
        "recovered": len(attempts) > 1 and attempts[chosen]["reason"] is None,
        "restart_reasons": [a["reason"] for a in attempts if a["reason"]],
        "attempts": attempts,
        "chosen_attempt": chosen,
        "history": info["history"],
        "codec_params": sum(p.numel() for p in codec.parameters()),
        "encoder_params": sum(p.numel() for p in codec.encoder.parameters()),
        "peak_rss_mib": peak_rss_mib(),
    }


def parse_int_list(text: str, what: str = "Z") -> list[int]:
    try:
        vals = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{what} must be a comma-separated list of integers, got {text!r}") from None
    if not vals:
        raise UserError(f"{what} list is empty")
    bad = [v for v in vals if v < 1]
    if bad:
        raise UserError(f"{what} must be >= 1, got {bad[0]}")
    return vals


def parse_float_list(text: str, what: str = "lambda") -> list[float]:
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{what} must be a comma-separated list of numbers, got {text!r}") from None
    if not vals:
        raise UserError(f"{what} list is empty")
    for v in vals:
        if not math.isfinite(v) or v < 0:
            raise UserError(f"{what} must be >= 0, got {v}")
    return vals


def _point_config(recipe_name: str, scheme: str, z: int | None, lam: float, cut: str | None,
                  opts: TrainOptions) -> dict[str, Any]:
    o = asdict(scheme_options(opts, scheme))
    o.pop("progress")
    o.pop("baseline_epochs")  # folded into epochs: configs of the other schemes stay as they were
    if get_scheme(scheme).variational:
        o["kl_warmup_epochs"] = KL_WARMUP_EPOCHS
    return {"recipe": recipe_name, "scheme": scheme, "z": z, "lam": lam, "cut": cut, **o}


def sweep(recipe_name: str, schemes: Sequence[str], zs: Sequence[int], lams: Sequence[float], out: str | Path,
          *, cut: str | Sequence[str] | None = None, opts: TrainOptions | None = None, home: Path | None = None,
          force: bool = False, jobs: int = 1, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Train every (cut, scheme, lambda, Z) point, skipping finished ones; write results.csv/.json/.png.

    ``cut`` is one cut, several (a sweep over cut blocks), or None (no split).  ``jobs`` > 1 trains
    points in that many worker processes (see :func:`_run_parallel`)."""
    from .report import write_results

    opts = opts or TrainOptions()
    opts.validate()
    recipe = get_recipe(recipe_name)
    cuts: list[str | None] = [cut] if cut is None or isinstance(cut, str) else list(dict.fromkeys(cut))
    if not cuts:
        raise UserError("the list of cuts is empty")
    scheme_objs = [get_scheme(s) for s in schemes]
    zs = sorted(set(int(z) for z in zs))
    if any(z < 1 for z in zs):
        raise UserError(f"Z must be >= 1, got {min(zs)}")
    for lam in lams:
        if lam < 0:
            raise UserError(f"lambda must be >= 0, got {lam}")
    for s in scheme_objs:  # validate every lambda/scheme pair before anything is written
        for lam in lams:
            effective_lam(s, lam)
    out = Path(out)
    check_output_dir(out)
    plan: list[Point] = []
    for c in cuts:
        for s in scheme_objs:
            lam_set = sorted({effective_lam(s, lam) for lam in lams}) if s.uses_task else [lams[0]]
            for lam in lam_set:
                for z in ([None] if not s.trains_codec else zs):
                    plan.append(Point(s, lam, z, c))
    finished: dict[int, dict[str, Any]] = {}
    for i, p in enumerate(plan):
        run_dir = out / p.name
        if (run_dir / "metrics.json").exists() and not force:
            old = read_json(run_dir / "manifest.json", "run manifest") if (run_dir / "manifest.json").exists() \
                else {}
            if old.get("config") != _point_config(recipe.name, p.scheme.name, p.z, p.lam, p.cut, opts):
                raise UserError(f"{run_dir} holds a finished run with another config; use --force to retrain or "
                                f"another --out")
            finished[i] = read_json(run_dir / "metrics.json", "run metrics")
    native = getattr(recipe, "train_point", None)
    # Everything that can fail on bad input (data, task model, cut) fails here, before anything is written;
    # it also fills the on-disk caches (f(x), prefix features) that worker processes then only read.
    ctxs: dict[str | None, TrainingContext] = {}
    if native is None:
        for c in dict.fromkeys(p.cut for i, p in enumerate(plan) if i not in finished):
            ctxs[c] = build_context(recipe.name, cut=c, opts=opts, home=home, log=log)
    ensure_writable_dir(out)
    t_sweep = time.time()
    done: dict[int, dict[str, Any]] = dict(finished)
    for i in finished:
        log(f"[{i + 1}/{len(plan)}] {plan[i].name}: done already, skipped")

    def floor_for(i: int) -> float | None:
        """Best validation accuracy of a smaller Z in the same chain (for the restart rule)."""
        p = plan[i]
        if not (p.scheme.uses_task and p.z is not None and recipe.task == "classification"):
            return None
        prev = [done[j]["attempts"][done[j].get("chosen_attempt", 0)]["valid"].get("accuracy")
                for j, q in enumerate(plan)
                if j in done and q.chain == p.chain and q.z is not None and q.z < p.z and done[j].get("attempts")]
        return max(prev) if prev else None

    def report(i: int, m: dict[str, Any]) -> None:
        done[i] = m
        acc = m.get("test_accuracy")
        metric = f"accuracy {acc:.4f}" if acc is not None else f"task loss {m['task_loss']:.3g}"
        restarts = f", {m['restarts']} restart(s)" if m.get("restarts") else ""
        log(f"  -> [{i + 1}/{len(plan)}] {plan[i].name}: {metric}, recon {m['recon_loss']:.4g}, "
            f"{m['train_seconds']:.0f} s{restarts}")

    pending = [i for i in range(len(plan)) if i not in finished]
    jobs = max(1, min(int(jobs), len(pending))) if pending else 1
    if native is not None or jobs == 1:
        for i in pending:
            p = plan[i]
            log(f"[{i + 1}/{len(plan)}] {p.name}")
            report(i, _run_point(ctxs.get(p.cut), recipe, p, opts, out / p.name, floor_for(i), log))
    else:
        _run_parallel(plan, pending, jobs, recipe.name, opts, out, home, floor_for, report, log)
    results = [done[i] for i in range(len(plan))]
    summary = {"sweep_seconds": time.time() - t_sweep, "jobs": jobs, "peak_rss_mib": peak_rss_mib(),
               "peak_rss_mib_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0}
    write_results(out, results, recipe, summary=summary)
    return results


@dataclass(frozen=True)
class Point:
    """One planned point of a sweep."""

    scheme: Scheme
    lam: float
    z: int | None
    cut: str | None

    @property
    def name(self) -> str:
        return point_name(self.scheme.name, self.z, self.lam, self.cut)

    @property
    def chain(self) -> tuple[str, float, str | None]:
        """Points of one chain differ only in Z; they train in increasing Z (the restart rule compares them)."""
        return self.scheme.name, self.lam, self.cut

    def cost(self, opts: TrainOptions) -> float:
        """Relative training cost, for scheduling: epochs x step cost (a codec step that runs f costs about 3
        of one that does not)."""
        step = 0.1 if not self.scheme.trains_codec else 3.0 if self.scheme.uses_task else 1.0
        return step * scheme_options(opts, self.scheme.name).epochs


def _run_point(ctx: TrainingContext | None, recipe, p: Point, opts: TrainOptions, run_dir: Path,
               floor: float | None, log: Callable[[str], None]) -> dict[str, Any]:
    """Train one planned point into ``run_dir``: manifest first, metrics.json last (its presence = finished)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = _point_config(recipe.name, p.scheme.name, p.z, p.lam, p.cut, opts)
    native = getattr(recipe, "train_point", None)
    if native is not None:  # recipes solved without a task network (the linear case)
        t0 = time.time()
        m = native(p.scheme.name, p.z, p.lam, p.cut, run_dir, seed=opts.seed)
        m.setdefault("train_seconds", time.time() - t0)
        write_json(run_dir / "manifest.json", manifest(cfg))
    else:
        assert ctx is not None
        write_json(run_dir / "manifest.json", manifest(cfg, {"data": ctx.data.sha256, "data_source":
                                                              ctx.data.source, "task_model": ctx.task_sha256}))
        m = train_point(ctx, p.scheme.name, p.z, p.lam, run_dir, opts, floor_accuracy=floor, log=log)
    write_json(run_dir / "metrics.json", m)
    return m


_WORKER: dict[str, Any] = {"ctx": {}}  # per worker process: options, and a training context per cut


def _worker_init(recipe_name: str, opts: TrainOptions, home: Path | None, threads: int) -> None:
    torch.set_num_threads(threads)
    _WORKER.update(recipe=recipe_name, opts=opts, home=home)


def _worker_point(p: Point, run_dir: Path, floor: float | None) -> dict[str, Any]:
    if p.cut not in _WORKER["ctx"]:  # the caches exist already: this only reads them
        _WORKER["ctx"][p.cut] = build_context(_WORKER["recipe"], cut=p.cut, opts=_WORKER["opts"],
                                              home=_WORKER["home"], log=lambda _m: None)
    ctx = _WORKER["ctx"][p.cut]

    def log(msg: str) -> None:
        print(f"[{p.name}] {msg.strip()}", flush=True)

    return _run_point(ctx, ctx.recipe, p, _WORKER["opts"], run_dir, floor, log)


def _run_parallel(plan: list[Point], pending: list[int], jobs: int, recipe_name: str, opts: TrainOptions,
                  out: Path, home: Path | None, floor_for, report, log) -> None:
    """Train points in ``jobs`` worker processes, one torch thread each (measured on the 2-vCPU machine:
    two workers give ~1.3x the throughput of one process; more threads in one process spin instead).  A point
    starts only when every smaller Z of its chain is finished, so the restart rule still sees them; among
    the ready points, the one whose chain has the most work left goes first."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    wopts = replace(opts, progress=False)
    todo, running = list(pending), {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(recipe_name, wopts, home, 1)) as pool:
        while todo or running:
            busy = {plan[j].chain for j in running.values()}
            heads = {}
            for i in todo:  # the smallest unfinished Z of each idle chain
                c = plan[i].chain
                if c not in busy and (c not in heads or (plan[i].z or 0) < (plan[heads[c]].z or 0)):
                    heads[c] = i
            left = {c: sum(plan[j].cost(opts) for j in todo if plan[j].chain == c) for c in heads}
            for c in sorted(heads, key=lambda c: -left[c])[: jobs - len(running)]:
                i = heads[c]
                log(f"[{i + 1}/{len(plan)}] {plan[i].name} started")
                running[pool.submit(_worker_point, plan[i], out / plan[i].name, floor_for(i))] = i
                todo.remove(i)
            if not running:
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                i = running.pop(fut)
                report(i, fut.result())
