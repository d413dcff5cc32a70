"""Algorithm 1 for one point: train a codec around the frozen task network at one (scheme, Z, lambda),
with the restart policy of :mod:`tasknet_edge.train.restarts`, and return its metrics.

What is frozen for a whole sweep comes from :mod:`tasknet_edge.train.context`; the epoch loop is
:func:`tasknet_edge.train.loop.run_epochs`; planning, resuming and scheduling many points is
:mod:`tasknet_edge.train.sweep`.  An attempt checkpoints after every epoch (``last.pt``) and resumes from it
when it is the very same attempt.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tasknet_edge.codec.codec import Codec, MessagePrior, message_counts
from tasknet_edge.codec.message import PRIOR_TOTAL, prior_table
from tasknet_edge.codec.schemes import Scheme, effective_lam, get_scheme, refines_one_byte
from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import load_checkpoint, save_checkpoint

from .budget import batches_per_epoch, epochs_for_steps, recon_warmup, rise_fraction
from .context import TrainingContext, evaluate, make_codec
from .early_stop import EarlyStopping, reconstruction_score, validation_score
from .hardware import peak_rss_mib, use_bf16
from .loop import NonFiniteLoss
from .options import TrainOptions, scheme_options
from .points import point_config
from .restarts import attempt_settings, chance_threshold, is_collapsed, is_stuck, restart_reason, rules_for

PARTIAL_FILE = "partial.json"  # a point trained part of its budget (last.pt beside it resumes it)
EPOCH_VALID_SAMPLES = 2000  # valid samples scored after each epoch (~1/5 of MNIST's: ~8% of a point's time)


def attempt_key(ctx: TrainingContext, scheme: Scheme, z: int, lam: float, opts: TrainOptions, seed: int,
                lr: float, base: dict[str, Any] | None = None) -> str:
    """What identifies one attempt: an epoch checkpoint is resumed only by the very same attempt (and, for
    a refining point, the very same one-byte codec)."""
    return repr(sorted({**point_config(ctx.recipe.ref, scheme.name, z, lam, ctx.cut, opts, base is not None),
                        "attempt_seed": seed, "attempt_lr": lr,
                        **({"refines": base["codec_sha256"]} if base else {})}.items()))


def load_one_byte_codec(run_dir: Path) -> tuple[Codec, dict[str, Any]]:
    """The finished one-byte codec a refining point starts from, and {"run", "codec_sha256"} to record."""
    from tasknet_edge.store.artifacts import sha256_file

    path = Path(run_dir) / "codec.pt"
    ckpt = load_checkpoint(path, "one-byte codec")
    try:
        base = Codec.from_config(ckpt["codec_config"])
        base.load_state_dict(ckpt["codec"])
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise UserError(f"{path} is not a usable codec checkpoint ({str(e).splitlines()[0][:120]})") from None
    return base, {"run": Path(run_dir).name, "codec_sha256": sha256_file(path)}


@dataclass
class Attempt:
    """The modules and optimiser state of one training attempt (what an epoch checkpoint holds)."""

    codec: Codec
    task_net: nn.Module  # what the codec trains against: f frozen (batch norms folded), or f trainable
    eval_net: nn.Module  # what accuracy is measured through: always f itself (its trained copy end-to-end)
    prior: MessagePrior | None  # the rate term's running estimate (no parameters); None without a rate term
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    gen: torch.Generator
    trains_task: bool

    def state_dict(self) -> dict[str, Any]:
        return {"codec": self.codec.state_dict(), "opt": self.opt.state_dict(), "sched": self.sched.state_dict(),
                "task": self.task_net.state_dict() if self.trains_task else {},
                "prior": self.prior.state_dict() if self.prior is not None else {}, "gen": self.gen.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.codec.load_state_dict(state["codec"])
        self.opt.load_state_dict(state["opt"])
        self.sched.load_state_dict(state["sched"])
        if self.trains_task:
            self.task_net.load_state_dict(state["task"])
        if self.prior is not None:
            self.prior.load_state_dict(state["prior"])
        self.gen.set_state(state["gen"])

    def kept(self) -> dict[str, nn.Module]:
        """The modules whose state is the result (what early stopping keeps at its best evaluation)."""
        return {"codec": self.codec, **({"task": self.task_net} if self.trains_task else {}),
                **({"prior": self.prior} if self.prior is not None else {})}


def new_attempt(ctx: TrainingContext, scheme: Scheme, z: int, opts: TrainOptions, seed: int, lr: float,
                base: tuple[Codec, dict[str, Any]] | None, total_steps: int) -> Attempt:
    """A fresh codec (refining ``base``'s one byte when given), its optimiser and one-cycle schedule."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    codec = make_codec(ctx, scheme, z, opts.message)
    if base is not None:
        codec.refine(base[0])
    codec = codec.to(memory_format=torch.channels_last)
    task_net = ctx.train_suffix if ctx.train_suffix is not None else ctx.suffix
    if scheme.trains_task:  # end-to-end: f is trainable, initialised from the pre-trained weights
        task_net = copy.deepcopy(ctx.suffix)
        for p in task_net.parameters():
            p.requires_grad_(True)
    prior = MessagePrior(z) if opts.rate_weight > 0 else None
    params = list(codec.parameters()) + (list(task_net.parameters()) if scheme.trains_task else [])
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=total_steps,
                                                pct_start=rise_fraction(opts.rise_steps, total_steps))
    return Attempt(codec, task_net, task_net if scheme.trains_task else ctx.suffix, prior, opt, sched, gen,
                   scheme.trains_task)


def _resume(a: Attempt, stopper: EarlyStopping, last: Path, key: str, opts: TrainOptions,
            log: Callable[[str], None]) -> tuple[int, list[dict[str, Any]], dict[str, bool] | None]:
    """The epoch and history to go on from: ``last.pt`` when it is this very attempt's, else (0, []); and
    the attempt's verdict flags when it had ended already (stuck, collapsed or a plateau, in a run stopped at
    a partial budget), else None."""
    if not last.is_file():
        return 0, [], None
    state = load_checkpoint(last, "epoch checkpoint")
    if state.get("attempt") != key:
        return 0, [], None
    a.load_state_dict(state)
    stopper.load_state_dict(state["early_stopping"])
    start_epoch = int(state["epoch"])
    if not 0 <= start_epoch <= opts.epochs:
        raise ValueError(f"epoch {start_epoch} of {opts.epochs}")
    log(f"  resuming from epoch {start_epoch}")
    return start_epoch, list(state["history"]), state.get("ended")


def _train_once(ctx: TrainingContext, scheme: Scheme, z: int, lam: float, opts: TrainOptions, seed: int,
                lr: float, run_dir: Path, log: Callable[[str], None], fresh: bool = False,
                base: tuple[Codec, dict[str, Any]] | None = None,
                until: int | None = None) -> tuple[Codec, nn.Module, dict[str, Any]]:
    """One training attempt of Algorithm 1.  Resumes from ``last.pt`` when it belongs to this attempt;
    with ``opts.patience``, stops on a validation plateau and returns its best evaluation's state.
    ``until``: stop after this epoch of the full budget's schedule (``last.pt`` is kept, so a later call
    goes on from there to exactly the weights one uninterrupted run gives)."""
    from .loop import run_epochs
    from .steps import codec_step

    last = run_dir / "last.pt"
    if fresh:
        last.unlink(missing_ok=True)
    n = len(ctx.inputs["train"])
    if n == 0:
        raise UserError("the training split is empty")
    steps_per_epoch = batches_per_epoch(n, opts.batch_size)
    a = new_attempt(ctx, scheme, z, opts, seed, lr, base, opts.epochs * steps_per_epoch)
    stopper = EarlyStopping(opts.patience, a.kept(), validation_score if scheme.uses_task else reconstruction_score)
    key = attempt_key(ctx, scheme, z, lam, opts, seed, lr, base[1] if base else None)
    try:  # scratch of an interrupted attempt: a damaged one costs its epochs, never the sweep
        start_epoch, history, ended = _resume(a, stopper, last, key, opts, log)
    except (UserError, KeyError, RuntimeError, TypeError, ValueError) as e:
        log(f"  epoch checkpoint {last} is unusable ({str(e).splitlines()[0][:120]}); starting afresh")
        return _train_once(ctx, scheme, z, lam, opts, seed, lr, run_dir, log, fresh=True, base=base, until=until)
    watch_stuck = scheme.uses_task and ctx.recipe.task == "classification"
    mean_mse = mean_predictor_mse(ctx) if not scheme.uses_task else 0.0
    flags = {"stuck": False, "collapsed": False, **(ended or {})}

    def begin_epoch(_epoch: int) -> None:
        a.codec.train()
        a.task_net.train() if scheme.trains_task else a.task_net.eval()
        if a.prior is not None:
            a.prior.train()

    def end_epoch(epoch: int, mean_objective: float) -> bool:
        # Per-epoch figures watch the run (history, stuck detection, early stopping): a slice of the valid
        # split does; train_point judges the finished attempt on all of it.
        val = evaluate(ctx, a.codec, a.eval_net, "valid", limit=EPOCH_VALID_SAMPLES)
        history.append({"epoch": epoch + 1, "train_objective": mean_objective,
                        **{f"valid_{k}": v for k, v in val.items()}})
        log(f"  epoch {epoch + 1}/{opts.epochs}: objective {mean_objective:.4f}, valid "
            + ", ".join(f"{k} {v:.4f}" for k, v in val.items()))
        plateau = stopper.update(epoch + 1, val)
        # judged on the best epoch so far: a point that has learned is not stuck when one noisy epoch near the
        # peak learning rate dips below the threshold; a plateau ends the run, so it is judged now, however early
        seen = [h["valid_accuracy"] for h in history if h.get("valid_accuracy") is not None]
        judged = opts.epochs if plateau else epoch + 1
        flags["stuck"] = watch_stuck and is_stuck(max(seen) if seen else None, ctx.recipe.num_classes, judged,
                                                  opts.epochs)
        # a plateau keeps its best state, so the collapse verdict reads the best reconstruction seen
        recon = min(h["valid_recon_loss"] for h in history) if plateau else val["recon_loss"]
        flags["collapsed"] = not scheme.uses_task and is_collapsed(recon, mean_mse, judged, opts.epochs)
        if plateau:
            log(f"  stopped early: no better validation score in {opts.patience} evaluations; keeping epoch "
                f"{stopper.best_epoch}")
        stop = flags["stuck"] or flags["collapsed"] or plateau
        save_checkpoint(last, {**a.state_dict(), "epoch": epoch + 1, "history": history, "attempt": key,
                               "early_stopping": stopper.state_dict(), "ended": {**flags, "plateau": plateau}
                               if stop else None})
        return stop

    warmup = recon_warmup(opts.warmup_steps, opts.epochs * steps_per_epoch)
    step = codec_step(ctx, scheme, z, lam, opts, a.codec, a.task_net, a.prior, warmup=warmup,
                      steps_per_epoch=steps_per_epoch)
    if ended is None:  # an attempt that had ended (stuck, collapsed, a plateau) is not trained on
        run_epochs(step, n=n, batch_size=opts.batch_size, epochs=min(opts.epochs, until or opts.epochs), opt=a.opt,
                   sched=a.sched, gen=a.gen, start_epoch=start_epoch, begin_epoch=begin_epoch,
                   end_epoch=end_epoch, desc="  epoch", progress=opts.progress)
    stopper.restore()
    flags.pop("plateau", None)
    return a.codec, a.eval_net, {"history": history, **flags, **stopper.summary(len(history))}


def finite_metrics(metrics: dict[str, Any], what: str) -> dict[str, Any]:
    """``metrics`` when every number in it is finite; a NaN loss means the pipeline diverged."""
    bad = [k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise NonFiniteLoss(f"{what} hold {bad[0]} = {metrics[bad[0]]} (the codec or the task network gives "
                            f"NaN or infinite values)")
    return metrics


def mean_predictor_mse(ctx: TrainingContext, n: int = 5000) -> float:
    """Per-element MSE on the validation inputs of sending nothing: predicting the training mean."""
    mean = np.asarray(ctx.inputs["train"][:n], dtype=np.float64).mean(axis=0)
    val = np.asarray(ctx.inputs["valid"][:EPOCH_VALID_SAMPLES], dtype=np.float64)
    return float(((val - mean) ** 2).mean()) if len(val) else 0.0


def point_options(ctx: TrainingContext, scheme: Scheme, z: int | None, opts: TrainOptions, refines: bool,
                  log: Callable[[str], None]) -> TrainOptions:
    """The options this point trains with: its scheme's, and a budget in steps turned into epochs of the
    training split."""
    opts = scheme_options(opts, scheme.name, z, refines=refines)
    if opts.steps is not None and scheme.trains_codec:
        n_train = len(ctx.inputs["train"])
        epochs = epochs_for_steps(opts.steps, n_train, opts.batch_size)
        log(f"  budget {opts.steps} steps: {epochs} epochs of {batches_per_epoch(n_train, opts.batch_size)} batches "
            f"({n_train} training samples)")
        opts = replace(opts, epochs=epochs)
    return opts


def uncompressed_metrics(ctx: TrainingContext, base: dict[str, Any]) -> dict[str, Any]:
    """The uncompressed point: f on the codec's inputs (x, or the prefix's features at a cut), nothing trained."""
    in_bytes = int(np.prod(ctx.recipe.input_shape))
    res = finite_metrics(evaluate(ctx, None, ctx.suffix, "test"), "the uncompressed test metrics")
    return {**base, "z": None, "test_accuracy": res.get("accuracy"), "task_loss": res["task_loss"],
            "recon_loss": 0.0, "payload_bytes": in_bytes, "payload_bytes_float32": 4 * in_bytes,
            "train_seconds": 0.0, "restarts": 0, "recovered": False, "peak_rss_mib": peak_rss_mib()}


def _attempts(ctx: TrainingContext, scheme: Scheme, z: int, lam: float, opts: TrainOptions, run_dir: Path,
              floor_accuracy: float | None, attempts: list[dict[str, Any]], one_byte: tuple[Codec, dict] | None,
              log: Callable[[str], None]) -> tuple[Codec, nn.Module, dict[str, Any], int]:
    """Train attempts until one is accepted or the restarts run out (appending each to ``attempts``); the
    best one's codec, network, info and index."""
    best = None
    for attempt in range(len(attempts), max(opts.max_restarts, len(attempts)) + 1):
        seed, lr = attempt_settings(opts.seed, opts.lr, attempt)
        if attempt:
            log(f"  restart {attempt}/{opts.max_restarts} (seed {seed}, lr {lr:g}): {attempts[-1]['reason']}")
            (run_dir / "last.pt").unlink(missing_ok=True)
        try:
            codec, task_net, info = _train_once(ctx, scheme, z, lam, opts, seed, lr, run_dir, log, base=one_byte)
            val = finite_metrics(evaluate(ctx, codec, task_net, "valid"), "the validation metrics")
        except NonFiniteLoss as e:  # a diverged attempt is a failed one: restarted, never kept
            attempts.append({"seed": seed, "lr": lr, "valid": {}, "reason": f"diverged: {e}", "epochs": None})
            continue
        acc = val.get("accuracy")
        reason = restart_reason(acc, stuck=info["stuck"], floor=floor_accuracy, collapsed=info["collapsed"])
        attempts.append({"seed": seed, "lr": lr, "valid": val, "reason": reason, "epochs": len(info["history"])})
        # Prefer a healthy attempt over a stuck or non-monotone one, then the better validation score.
        score = (reason is None, acc if acc is not None else -val["task_loss"])
        if best is None or score > best[0]:
            best = (score, codec, task_net, info, attempt)
        if reason is None:
            break
    if best is None:
        (run_dir / "last.pt").unlink(missing_ok=True)
        raise UserError(f"{run_dir.name}: failed: every attempt diverged ({len(attempts)}, the last: "
                        f"{attempts[-1]['reason']}); no metrics written")
    return best[1], best[2], best[3], best[4]


def _codec_metrics(ctx: TrainingContext, scheme: Scheme, z: int, codec: Codec, task_net: nn.Module,
                   run_dir: Path) -> dict[str, Any]:
    """Test metrics, the entropy-coded sizes, and ``codec.pt`` written (its hash recorded)."""
    test = finite_metrics(evaluate(ctx, codec, task_net, "test"), "the test metrics")
    # The prior table an entropy-coded export ships: the final encoder's training-split byte histogram.
    table = prior_table(message_counts(codec.encoder, ctx.inputs["train"]))
    nll = -np.log2(table / PRIOR_TOTAL)
    entropy = {f"entropy_bits_{s}": float((message_counts(codec.encoder, ctx.inputs[s]) * nll).sum()
                                          / len(ctx.inputs[s])) for s in ("valid", "test")}
    ckpt = {"codec": codec.state_dict(), "codec_config": codec.config, "z": z, "in_shape": list(ctx.codec_in_shape),
            "variational": scheme.variational, "message": codec.message, "prior_table": table.tolist()}
    if scheme.trains_task:
        ckpt["task"] = task_net.state_dict()
    return {
        "codec_sha256": save_checkpoint(run_dir / "codec.pt", ckpt),  # load_run trusts codec.pt only with it
        "test_accuracy": test.get("accuracy"),
        "task_loss": test["task_loss"],
        "recon_loss": test["recon_loss"],
        "agreement_with_f": test.get("agreement_with_f"),
        "message": codec.message,
        "payload_bytes": z,  # one byte per value: exactly the message the robot sends
        "payload_bytes_float32": 4 * z,  # the paper's figure (Z float32 values)
        # ideal entropy-coded size (bits per message under the shipped prior table; frames add their overhead)
        **entropy,
        "codec_params": sum(p.numel() for p in codec.parameters()),
        "encoder_params": sum(p.numel() for p in codec.encoder.parameters()),
    }


def spent_before(run_dir: Path) -> dict[str, float]:
    """Training and CPU seconds of a point's earlier partial runs (``partial.json``), which it resumes."""
    try:
        m = json.loads((run_dir / PARTIAL_FILE).read_text())
    except (OSError, ValueError):
        return {"train_seconds": 0.0, "train_cpu_seconds": 0.0}
    return {k: float(m.get(k) or 0.0) for k in ("train_seconds", "train_cpu_seconds")}


def partial_metrics(base: dict[str, Any], info: dict[str, Any], opts: TrainOptions, steps_per_epoch: int,
                    until: int, seconds: float, cpu_seconds: float) -> dict[str, Any]:
    """What a run stopped at epoch ``until`` of its budget records (``partial.json``, never metrics.json): the
    per-epoch validation history (a slice of the split), whether it is stuck so far, and what it cost."""
    return {**base, "partial": True, "until_epoch": until, "epochs": opts.epochs, "steps": opts.epochs * steps_per_epoch,
            "steps_run": len(info["history"]) * steps_per_epoch, "stuck": bool(info["stuck"] or info["collapsed"]),
            "history": info["history"], "train_seconds": seconds, "train_cpu_seconds": cpu_seconds,
            "peak_rss_mib": peak_rss_mib()}


def train_point(ctx: TrainingContext, scheme_name: str, z: int | None, lam: float, run_dir: Path,
                opts: TrainOptions, *, floor_accuracy: float | None = None,
                prior_attempts: list[dict[str, Any]] | None = None, refine_from: Path | None = None,
                until_steps: int | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train one (scheme, Z, lambda) point and return its metrics.

    Recovery: a run stuck near chance accuracy, or one that falls more than 0.5 points below a smaller
    Z of the same sweep (``floor_accuracy``), is restarted with a new seed and a lower learning rate, up to
    ``opts.max_restarts`` times; the best attempt by validation accuracy is kept and the metrics say so.
    ``prior_attempts``: attempts made already (a speculative start the floor refused): counted, not rerun.
    ``refine_from``: the run directory of a finished one-byte point of the same chain; a categorical point
    at Z >= 2 then starts from its codec (:meth:`Codec.refine`) instead of from scratch.
    ``until_steps``: train only the first attempt, only up to the epoch that reaches this many steps of the
    full budget's schedule, and return its *partial* figures (:func:`partial_metrics`); ``last.pt`` stays, so
    a later call with a larger budget (or none) goes on from there instead of from scratch.
    """
    scheme = get_scheme(scheme_name)
    lam = effective_lam(scheme, lam)
    one_byte = None
    if refine_from is not None:
        if not refines_one_byte(scheme, z, opts.message):
            raise UserError(f"only a categorical point at Z >= 2 of a task-trained scheme refines a one-byte "
                            f"codec, not {scheme.name} at Z = {z}")
        one_byte = load_one_byte_codec(refine_from)
    opts = point_options(ctx, scheme, z, opts, one_byte is not None, log)
    recipe = ctx.recipe
    base = {"recipe": recipe.name, "data": ctx.data.name, "scheme": scheme.name, "z": z, "lam": lam, "cut": ctx.cut,
            "task_metric": "accuracy" if recipe.task == "classification" else "task_loss",
            "uncompressed_test_accuracy": ctx.task_info.get("test_accuracy"),
            "data_splits": ctx.data.info.get("splits")}  # how valid was made: what early stopping read
    t0, cpu0 = time.time(), time.process_time()
    if not scheme.trains_codec:
        return uncompressed_metrics(ctx, base)
    if z is None or z < 1:
        raise UserError(f"Z must be >= 1, got {z}")
    spe = batches_per_epoch(len(ctx.inputs["train"]), opts.batch_size)
    until = math.ceil(until_steps / spe) if until_steps is not None else None
    if until is not None and until < opts.epochs and not prior_attempts:
        seed, lr = attempt_settings(opts.seed, opts.lr, 0)
        _, _, info = _train_once(ctx, scheme, z, lam, opts, seed, lr, run_dir, log, base=one_byte, until=until)
        return partial_metrics(base, info, opts, spe, until, time.time() - t0, time.process_time() - cpu0)
    attempts: list[dict[str, Any]] = list(prior_attempts or [])
    codec, task_net, info, chosen = _attempts(ctx, scheme, z, lam, opts, run_dir, floor_accuracy, attempts,
                                              one_byte, log)
    # still at chance (or sending nothing) after every restart: a failure, never a result -- unless f itself
    # is at chance, when no codec can do better and the task network is what to fix
    f_valid = ctx.task_info.get("valid_accuracy")
    f_reads = not isinstance(f_valid, (int, float)) or f_valid >= chance_threshold(recipe.num_classes)
    stuck = bool(info["collapsed"] or (info["stuck"] and f_reads))
    if stuck:
        log(f"  STUCK: {attempts[chosen]['reason']} after {len(attempts) - 1} restart(s)")
    metrics = _codec_metrics(ctx, scheme, z, codec, task_net, run_dir)
    (run_dir / "last.pt").unlink(missing_ok=True)
    return {
        **base, **metrics,
        **({"refines": one_byte[1]} if one_byte else {}),  # the one-byte point it started from (its codec's hash)
        "rate_weight": opts.rate_weight,
        "train_seconds": time.time() - t0,
        "train_cpu_seconds": time.process_time() - cpu0,  # this process's: a worker trains one point at a time
        "epochs": opts.epochs,
        "steps": opts.epochs * spe,  # the budget
        "steps_run": info["epochs_run"] * spe,
        "patience": info["patience"], "best_epoch": info["best_epoch"],  # early stopping (None: off)
        "stuck": stuck,
        "training_precision": "bf16" if use_bf16(opts.precision) else "fp32",
        "restarts": len(attempts) - 1,
        "recovered": len(attempts) > 1 and attempts[chosen]["reason"] is None,
        "restart_reasons": [a["reason"] for a in attempts if a["reason"]],
        "restart_rules": rules_for(scheme.uses_task, recipe.task == "classification"),
        "attempts": attempts,
        "chosen_attempt": chosen,
        "history": info["history"],
        "peak_rss_mib": peak_rss_mib(),
    }
