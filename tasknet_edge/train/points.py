"""What names and identifies a point of a sweep: the options a recipe trains with, a point's directory name,
and its config (the resume key), versioned with an explicit migration of configs recorded by earlier versions.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from tasknet_edge.codec.message import resolve_kind
from tasknet_edge.codec.schemes import SCHEMES, get_scheme, trains_on_expected_code
from tasknet_edge.errors import UserError
from tasknet_edge.recipes import get_recipe
from tasknet_edge.train.options import TrainOptions, scheme_options

# A VAE's KL term is annealed in over its first epoch (weight 0 -> 1), the standard remedy for posterior
# collapse (without it the VAE sits near chance for its first epochs).
KL_WARMUP_EPOCHS = 1.0
# Version 4: early stopping (patience; None before).  Version 3: the budget may be optimizer steps (epochs None then).  Version 2: every option recorded, the
# budget in epochs.  Version 1 (no "config_version") left out options at the value every earlier point was
# trained with, and could say "auto" for the message kind and the precision.
CONFIG_VERSION = 4
V1_LEFT_OUT = {"rate_weight": 0.0, "augment": "none"}


def train_options(recipe, **overrides: Any) -> TrainOptions:
    """TrainOptions for a recipe (object or name): its ``train_defaults``, then every override that is not None.

    Overriding ``epochs`` alone sets them for every point (the recipe's ``baseline_epochs`` and
    ``categorical_epochs`` are dropped unless given too).
    """
    if isinstance(recipe, str):
        recipe = get_recipe(recipe)
    given = {k: v for k, v in overrides.items() if v is not None}
    defaults = dict(getattr(recipe, "train_defaults", {}))
    if "epochs" in given and "steps" in given:
        raise UserError("give --epochs or --steps, not both (a budget is either passes or optimizer steps)")
    if "epochs" in given or "steps" in given:
        for name in ("baseline_epochs", "categorical_epochs"):
            if name not in given:
                defaults.pop(name, None)
        defaults.pop("steps" if "epochs" in given else "epochs", None)
    opts = TrainOptions(**{**defaults, **given})
    opts.validate()
    return opts


def point_name(scheme: str, z: int | None, lam: float, cut: str | None) -> str:
    name = f"{scheme}_z{z}_lam{lam:g}" if z is not None else scheme
    return f"{name}_cut{cut}" if cut else name


def point_config(recipe_name: str, scheme: str, z: int | None, lam: float, cut: str | None,
                 opts: TrainOptions, refines: bool = False) -> dict[str, Any]:
    """What a finished point was trained with: a rerun resumes it only if this is unchanged."""
    o = asdict(scheme_options(opts, scheme, z, refines))
    o.pop("progress")
    for folded in ("baseline_epochs", "categorical_epochs"):  # folded into epochs
        o.pop(folded)
    if o["rise_steps"] is None:  # the default schedule: configs recorded before the option still match
        o.pop("rise_steps")
    if o["steps"] is not None:  # a budget in steps derives its epochs from the data
        o["epochs"] = None
    sch = get_scheme(scheme)
    if sch.variational:
        o["kl_warmup_epochs"] = KL_WARMUP_EPOCHS
    if sch.trains_codec:  # the kind actually built, so a changed "auto" rule cannot reuse a point of the old kind
        o["message"] = resolve_kind(o["message"], z, sch.variational)
        if trains_on_expected_code(sch, z, o["message"]):  # not the straight-through points of before
            o["code_training"] = "expected"
        elif refines:
            o["code_training"] = "refines z1"
    return {"config_version": CONFIG_VERSION, "recipe": recipe_name, "scheme": scheme, "z": z, "lam": lam,
            "cut": cut, **o}


def migrate_config(old: dict[str, Any], metrics: dict[str, Any]) -> dict[str, Any]:
    """A recorded point config in the current version's terms (``metrics``: the point's metrics.json)."""
    cfg = dict(old)
    if cfg.get("config_version", 1) == 1:
        cfg = {"config_version": 2, **V1_LEFT_OUT, **cfg}
        sch = SCHEMES.get(cfg.get("scheme"))
        if cfg.get("message") == "auto" and sch is not None and sch.trains_codec:  # the kind its metrics name
            cfg["message"] = metrics.get("message", "scalar")
        if cfg.get("precision") == "auto":  # what "auto" picked on the machine that trained it
            cfg["precision"] = metrics.get("training_precision", "fp32")
    if cfg["config_version"] == 2:
        cfg = {**cfg, "config_version": 3, "steps": None}
    if cfg["config_version"] == 3:
        cfg = {**cfg, "config_version": 4, "patience": None}
    return cfg


def same_config(old: dict[str, Any] | None, cfg: dict[str, Any], metrics: dict[str, Any]) -> bool:
    """Whether a finished point's recorded config, migrated, is ``cfg``."""
    return old is not None and migrate_config(old, metrics) == cfg
