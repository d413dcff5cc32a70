"""How a codec is trained: one schema (:class:`TrainOptions`) from which the library defaults, a recipe's
defaults and the CLI's options all come.

A field's ``metadata["cli"]`` says how ``tasknet train`` offers it; the CLI builds its options from these
fields with no default of its own, so a value the user did not give falls through to the recipe's
``train_defaults`` and then to the default here.  Importable without torch or numpy (the CLI reads it at
start-up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from tasknet_edge.codec.message import AUTO_CATEGORICAL_MAX_Z, MESSAGES, kind, resolve_kind
from tasknet_edge.errors import UserError

# Bounds on the values a typo makes absurd: one seed per numpy/torch generator word, more epochs than any
# recipe needs by two orders of magnitude, restarts that each halve the learning rate.
MAX_SEED = 2**32 - 1
MAX_EPOCHS = 1000
MAX_RESTARTS = 10
MAX_BATCH = 1 << 16
PRECISIONS = ("fp32", "bf16")
TARGETS = ("task", "labels")
MESSAGE_CHOICES = ("auto", *MESSAGES)
AUGMENTS = ("none", "flips", "auto")


def _cli(help: str, type: Any = None, choices: tuple[str, ...] | None = None) -> dict[str, Any]:
    return {"cli": {"help": help, "type": type, "choices": choices}}


@dataclass
class TrainOptions:
    """How each point is trained.  Defaults fit a full MNIST sweep in minutes on two CPU cores."""

    epochs: int = field(default=3, metadata=_cli("Epochs per point (instead of the recipe's --steps).", int))
    # A budget in optimizer steps fits any split size (tasknet_edge.train.budget); None: ``epochs`` as given.
    steps: int | None = field(default=None, metadata=_cli(
        "Optimizer steps per point: each point trains the epochs of its training split that give this many "
        "(instead of --epochs).", int))
    # Reconstruction alone converges far more slowly than the task objectives, and a baseline must be a
    # converged fit; None: ``epochs``.
    baseline_epochs: int | None = field(default=None, metadata=_cli(
        "Epochs of the task-agnostic fit (else --epochs).", int))
    # Categorical bytes (Z x 256 code logits, straight-through) are still improving when scalar codecs have
    # converged; None: ``epochs``.
    categorical_epochs: int | None = field(default=None, metadata=_cli(
        "Epochs of a point whose message bytes are categorical (else --epochs).", int))
    batch_size: int = field(default=128, metadata=_cli("Mini-batch size.", int))
    lr: float = field(default=3e-3, metadata=_cli("Peak learning rate of the one-cycle schedule.", float))
    seed: int = field(default=0, metadata=_cli("Seed of the codec's weights and of the batch order.", int))
    limit: int | None = field(default=None, metadata=_cli("Use only the first N training samples.", int))
    test_limit: int | None = field(default=None, metadata=_cli("Evaluate on the first N test samples.", int))
    targets: str = field(default="task", metadata=_cli(
        "Task-loss targets: f(x) (Algorithm 1) or the data's labels.", str, TARGETS))
    warmup_steps: int = field(default=200, metadata=_cli(
        "Reconstruction-only steps before the task loss (x_hat starts on the data manifold).", int))
    temperature: float = field(default=1.0, metadata=_cli(
        "Distillation temperature T of the classification task loss (reported loss: T = 1).", float))
    # float32 unless asked: a figure must not depend on the CPU it was trained on
    precision: str = field(default="fp32", metadata=_cli(
        "Training arithmetic: fp32, or bf16 autocast (opt-in; the run's metrics say training_precision). "
        "Evaluation is always float32.", str, PRECISIONS))
    message: str = field(default="auto", metadata=_cli(
        "Message bytes: an int8 value each (scalar) or the index of one of 256 learned codes (categorical); "
        f"auto: categorical for Z <= {AUTO_CATEGORICAL_MAX_Z}, scalar above.", str, MESSAGE_CHOICES))
    # 0 keeps the objective of the paper; > 0 trades task accuracy for fewer entropy-coded bits per message.
    rate_weight: float = field(default=0.0, metadata=_cli(
        "Weight of the rate term (bits per message under a learned prior of the message bytes) in the "
        "objective; 0: none.", float))
    # Codecs train on cached frozen outputs (prefix features, f(x)), so augmentation is a fixed set of views
    # computed once: "flips" adds each training image flipped left-right, up-down and both (4x the split;
    # why terrain defaults to it: its recipe's train_defaults).
    augment: str = field(default="none", metadata=_cli(
        "Training-split views for codec training: none; flips (each image also flipped left-right, up-down "
        "and both: 4x the split; the task targets are f's outputs on each view); auto (flips for a training "
        "split of at most 20,000 images, else none).",
        str, AUGMENTS))
    # None: the rise is 15% of the point's steps.  A short schedule rises (and anneals) so fast that one
    # categorical byte settles on a poor code book; the demo keeps its full-budget run's rise.
    rise_steps: int | None = field(default=None, metadata=_cli(
        "Optimizer steps of the one-cycle schedule's rise to the peak learning rate (default: 15% of the "
        "point's steps; at most 90% of them).", int))
    # None or 0: the whole budget.  Counted in validation evaluations (one after each epoch): a small split
    # trained for a budget in steps has many (first hour: 96), a large one a few.
    patience: int | None = field(default=None, metadata=_cli(
        "Early stopping: stop a point once its validation score has not improved for this many evaluations "
        "(one per epoch) and keep its best evaluation's weights; 0: off, the whole budget.", int))
    max_restarts: int = field(default=2, metadata=_cli("Retries of a stuck or non-monotone point.", int))
    data_dir: str | None = field(default=None, metadata=_cli(
        "The recipe's data from here instead of its default (mnist: an IDX folder; terrain: HiRISE v3; a user "
        "recipe: its data.format). The task model must have been made for this data.", str))
    progress: bool = True

    def validate(self) -> None:
        """Raise a UserError naming the first value out of range (before anything is written)."""
        check_int("epochs", self.epochs, 1, MAX_EPOCHS)
        if self.steps is not None:
            from tasknet_edge.train.budget import MAX_STEPS

            check_int("steps", self.steps, 1, MAX_STEPS)
        check_int("batch size", self.batch_size, 1, MAX_BATCH)
        for name in ("baseline_epochs", "categorical_epochs"):
            if getattr(self, name) is not None:
                check_int(name.replace("_", " "), getattr(self, name), 1, MAX_EPOCHS)
        for name in ("limit", "test_limit"):  # 0 or -1 would silently mean "all" or "all but one"
            v = getattr(self, name)
            if v is not None:
                check_int(name.replace("_", " "), v, 1, None)
        check_seed(self.seed)
        for name in ("lr", "temperature"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise UserError(f"{name.replace('lr', 'learning rate')} must be > 0, got {v}")
        for name, valid in (("targets", TARGETS), ("precision", PRECISIONS), ("message", MESSAGE_CHOICES),
                            ("augment", AUGMENTS)):
            if getattr(self, name) not in valid:
                raise UserError(f"unknown {name} {getattr(self, name)!r}; valid: {', '.join(valid)}")
        if not (self.rate_weight >= 0 and math.isfinite(self.rate_weight)):
            raise UserError(f"rate weight must be >= 0, got {self.rate_weight}")
        if self.warmup_steps < 0:
            raise UserError(f"warm-up steps must be >= 0, got {self.warmup_steps}")
        check_int("max restarts", self.max_restarts, 0, MAX_RESTARTS)
        if self.patience is not None:
            check_int("patience", self.patience, 0, MAX_EPOCHS)
        if self.rise_steps is not None:
            from tasknet_edge.train.budget import MAX_STEPS

            check_int("rise steps", self.rise_steps, 1, MAX_STEPS)


def check_int(name: str, value: Any, low: int, high: int | None) -> int:
    """``value`` as an int in [low, high] (high None: no upper bound), else a UserError naming it."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        raise UserError(f"{name} must be {'>= ' + str(low) if high is None else f'in {low}..{high}'}, got {value}")
    return value


def check_seed(seed: Any) -> int:
    """A seed numpy and torch both take (a huge one overflows deep inside them)."""
    return check_int("seed", seed, 0, MAX_SEED)


def cli_fields() -> list[tuple[str, dict[str, Any], Any]]:
    """(name, cli metadata, library default) of every option ``tasknet train`` offers."""
    return [(f.name, f.metadata["cli"], f.default) for f in fields(TrainOptions) if "cli" in f.metadata]


def scheme_options(opts: TrainOptions, scheme, z: int | None = None, refines: bool = False) -> TrainOptions:
    """The options one point trains with: a reconstruction-only codec (task-agnostic) takes
    ``baseline_epochs`` when set, a codec with categorical bytes (at this Z) trained from scratch
    ``categorical_epochs`` (straight-through is slow to converge); one that ``refines`` a one-byte codec
    starts converged and takes ``epochs``."""
    if isinstance(scheme, str):
        from tasknet_edge.codec.schemes import get_scheme

        scheme = get_scheme(scheme)
    epochs = opts.epochs
    if opts.steps is not None:  # one budget in steps for every point; train_point derives its epochs
        return replace(opts, baseline_epochs=None, categorical_epochs=None)
    if scheme.trains_codec and not scheme.uses_task and opts.baseline_epochs:
        epochs = opts.baseline_epochs
    elif (scheme.trains_codec and opts.categorical_epochs and z is not None and not refines
          and kind(resolve_kind(opts.message, z, scheme.variational)).learned_codes):
        epochs = opts.categorical_epochs
    return replace(opts, epochs=epochs, baseline_epochs=None, categorical_epochs=None)
