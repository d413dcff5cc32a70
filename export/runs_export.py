"""From a trained run directory to a deployable pair: the glue behind ``tasknet export``.

Calibration uses a fixed random subset of the run's own training split (the inputs the robot
will see, never synthetic ones); evaluation uses its test split, optionally truncated for speed.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.codec import message as msg
from tasknet_edge.errors import UserError

DEFAULT_CALIB_SAMPLES = 256  # the converter's calibration settles within a few hundred samples


def calibration_subset(x: np.ndarray, n: int = DEFAULT_CALIB_SAMPLES, seed: int = 0) -> np.ndarray:
    """A fixed random subset of training inputs (the first N could all be one class)."""
    if len(x) <= n:
        return np.asarray(x)
    idx = np.sort(np.random.default_rng(seed).choice(len(x), size=n, replace=False))
    return np.asarray(x[idx])


def export_run(run_dir: str | os.PathLike, *, target: str = "edgetpu", out_dir: str | os.PathLike | None = None,
               input_type: str = "int8", limit: int | None = None, calib_samples: int = DEFAULT_CALIB_SAMPLES,
               budget_mib: float | None = None, home: Path | None = None,
               log: Callable[[str], None] | None = print,
               progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export the run in ``run_dir`` into ``out_dir`` (default ``RUN_DIR/export_<target>``); returns export.json.

    ``limit`` evaluates on the first N test samples only; ``budget_mib`` is the on-chip parameter
    budget the Edge TPU check uses.  A directory without a trained codec is a UserError.
    """
    from tasknet_edge.check.facts import BUDGET_RULE, DEFAULT_ON_CHIP_BUDGET_MIB, MIB, valid_budget_bytes
    from tasknet_edge.store.artifacts import check_output_dir, sha256_file
    from tasknet_edge.store.runs import load_run

    from .pipeline import export_pair

    if limit is not None and limit < 1:
        raise UserError(f"--limit must be >= 1, got {limit}")
    if calib_samples < 1:
        raise UserError(f"calibration samples must be >= 1, got {calib_samples}")
    if budget_mib is not None and not valid_budget_bytes(budget_mib * MIB):
        raise UserError(f"--budget-mib {budget_mib!r} is out of range; valid: {BUDGET_RULE}")
    say = progress or (lambda s: None)
    run = load_run(run_dir, home=home)
    data = run.data
    out = Path(out_dir) if out_dir is not None else Path(run.run_dir) / f"export_{target}"
    if Path(out).resolve() in {Path(run.run_dir).resolve(), *Path(run.run_dir).resolve().parents}:
        raise UserError(f"--out {os.fspath(out)!r} would replace the run directory itself; choose a new directory")
    check_output_dir(out.parent)  # refused before the first line of progress
    say(f"loaded run {os.fspath(run_dir)}: recipe {run.recipe.name}, z={run.config.get('z')}, "
        f"cut {run.config.get('cut') or 'none'}, {len(data.train)} train / {len(data.test)} test samples")
    test = data.test.head(limit)
    calib = calibration_subset(data.train.x, calib_samples)
    codec_file = Path(run.run_dir) / "codec.pt"
    extra = {"run_dir": os.fspath(run.run_dir), "run_config": run.config, "recipe": run.recipe.ref,
             "recipe_name": run.recipe.name,
             "codec_sha256": sha256_file(codec_file) if codec_file.is_file() else None,
             "codec_sha256_verified": run.codec_verified,
             "data_source": getattr(data, "source", None), "data_sha256": getattr(data, "sha256", None),
             "calib_samples": int(len(calib)), "calib_seed": 0, "test_limit": limit,
             # label order, so 'tasknet robot --data FOLDER' scores class folders named by class
             "classes": list(data.info.get("classes") or getattr(run.recipe, "classes", None) or []) or None}
    budget = int((budget_mib if budget_mib is not None else DEFAULT_ON_CHIP_BUDGET_MIB) * MIB)
    # The entropy coder's table: the one training fitted on the whole training split, or (runs trained before
    # tables were stored) the same fit now.
    from tasknet_edge.codec.codec import message_counts

    prior = run.prior_table if run.prior_table is not None else msg.prior_table(message_counts(run.robot, data.train.x))
    report = export_pair(run.robot, run.server, calib_x=calib, test_x=test.x, test_y=test.y, out_dir=out,
                         target=target, input_type=input_type, extra_manifest=extra, on_chip_budget_bytes=budget,
                         prior=prior, log=log, progress=progress)
    report["out_dir"] = os.fspath(out)
    report["run_test_accuracy"] = run.metrics.get("test_accuracy")
    return report
