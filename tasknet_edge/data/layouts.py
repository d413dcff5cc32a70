"""Which splits a data set's files give, and the ones made here from its training split.

Data comes as one flat collection (every split made here, seeded and stratified by class) or with any
subset of ``train/``, ``valid/`` (or ``val/``, ``validation/``) and ``test/`` (folders, or ``x_<split>``
arrays in an ``.npz``).  A missing validation split is carved from the training split, seeded and
stratified; a missing test split likewise, and said loudly, since its figures then come from images of the
user's own training folder.  What was made, and how, is recorded in ``Splits.info`` and so in every
manifest; :func:`split_notes` gives the lines a command logs about it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.errors import UserError

SPLITS = ("train", "valid", "test")
SPLIT_DIRS = {"train": ("train",), "valid": ("valid", "val", "validation"), "test": ("test",)}
DEFAULT_FRACTIONS = {"valid": 0.1, "test": 0.1}
VALID_SOURCES = ("train", "test")
# the share of a test split held out to validate when validation comes from it: enough images for a steady
# early-stopping score (first hour: 300 of 1,000), most of them left to report on
VALID_OF_TEST = 0.3


def find_split_dirs(root: Path) -> dict[str, Path] | None:
    """The split folders under ``root`` (any subset holding ``train/``), or None for a flat folder."""
    found: dict[str, Path] = {}
    for s, names in SPLIT_DIRS.items():
        hits = [root / n for n in names if (root / n).is_dir()]
        if len(hits) > 1:
            raise UserError(f"{str(root)!r} has both {hits[0].name}/ and {hits[1].name}/; keep one {s} folder")
        if hits:
            found[s] = hits[0]
    if not found:
        return None
    if "train" not in found:
        raise UserError(f"{str(root)!r} has {' and '.join(p.name + '/' for p in found.values())} but no train/ "
                        f"folder; give train/ (and optionally valid/ and test/), or no split folders at all")
    return found


def check_fractions(split: dict[str, Any], where: str) -> tuple[float, float, int]:
    """``[data] split``'s valid and test fractions and seed, checked."""
    valid, test, seed = split.get("valid", 0.1), split.get("test", 0.1), split.get("seed", 0)
    for name, v in (("valid", valid), ("test", test)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v < 1:
            raise UserError(f"{where}: split.{name} must be a fraction in (0, 1), got {v!r}")
    if valid + test >= 0.9:
        raise UserError(f"{where}: split.valid + split.test must leave at least 10% to train, got {valid + test:g}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise UserError(f"{where}: split.seed must be an integer in 0..{2**32 - 1}, got {seed!r}")
    if split.get("valid_from", "train") not in VALID_SOURCES:
        raise UserError(f"{where}: split.valid_from must be one of {', '.join(VALID_SOURCES)}, got "
                        f"{split['valid_from']!r}")
    return float(valid), float(test), int(seed)


def valid_source(split: dict[str, Any], given: dict[str, Any], default: str, where: str) -> str:
    """Where a missing validation split is carved from: ``split.valid_from`` when given, else ``default``
    ("test" only where the files give a test split to carve it from)."""
    source = split.get("valid_from")
    if source is None:
        return default if default != "test" or "test" in given else "train"
    if source == "test" and "test" not in given:
        raise UserError(f"{where}: split.valid_from = 'test' needs a test split in the files (a test/ folder or "
                        f"x_test); there is none, so validation can only come from train")
    return source


def complete_splits(y: np.ndarray, given: dict[str, np.ndarray], split: dict[str, Any], where: str,
                    valid_from: str = "train") -> tuple[dict[str, np.ndarray], str, dict[str, Any]]:
    """Index sets of all three splits from the ones the files give (``train`` at least): each missing one
    is carved from train, stratified by class with ``split``'s seed and fraction (of train); a missing
    validation split from the test split instead (:data:`VALID_OF_TEST` of it) where :func:`valid_source`
    says so.  Returns the index sets, how they were made (one line), and what was carved (for the manifest)."""
    missing = [s for s in SPLITS if s not in given]
    if not missing:
        return given, "given by the files", {}
    valid, test, seed = check_fractions(split, where)
    out, made, hows = dict(given), {}, []
    if "valid" in missing and valid_source(split, given, valid_from, where) == "test":
        held = np.asarray(given["test"])
        parts = stratified_split(y[held], VALID_OF_TEST, 0.0, seed)
        out["valid"], out["test"] = held[parts["valid"]], held[parts["train"]]
        made["valid"] = {"from": "test", "fraction_of_test": VALID_OF_TEST, "seed": seed, "stratified": True,
                         "samples": int(len(out["valid"]))}
        missing.remove("valid")
        hows.append(f"valid made from test: stratified by class, seed {seed}, {VALID_OF_TEST:g} of it")
    if missing:
        frac = {"valid": valid if "valid" in missing else 0.0, "test": test if "test" in missing else 0.0}
        train = np.asarray(given["train"])
        parts = stratified_split(y[train], frac["valid"], frac["test"], seed)
        out["train"] = train[parts["train"]]
        for s in missing:
            out[s] = train[parts[s]]
            made[s] = {"from": "train", "fraction_of_train": frac[s], "seed": seed, "stratified": True,
                       "samples": int(len(out[s]))}
        hows.append(f"{' and '.join(missing)} made from train: stratified by class, seed {seed}, "
                    + ", ".join(f"{s} {frac[s]:g} of it" for s in missing))
    have = ", ".join(s for s in SPLITS if s in given)
    return out, f"{have} given by the files; " + "; ".join(hows), made


def split_notes(info: dict[str, Any]) -> list[str]:
    """What a command says about splits made from the training split (the test split loudly)."""
    made = info.get("splits_made") or {}
    lines = []
    if made.get("valid", {}).get("from") == "test":
        v = made["valid"]
        lines.append(f"note: no validation split in the data: {v['samples']} samples ({100 * v['fraction_of_test']:g}% "
                     f"of test, stratified by class, seed {v['seed']}) are held out of the test split to validate, "
                     f"images a network trained on the train folder never saw; test figures come from the rest "
                     f"(split.valid_from = 'train' carves validation from train instead)")
    elif "valid" in made:
        v = made["valid"]
        lines.append(f"note: no validation split in the data: {v['samples']} samples ({100 * v['fraction_of_train']:g}% "
                     f"of train, stratified by class, seed {v['seed']}) are held out of training to validate")
    if "test" in made:
        t = made["test"]
        lines.append(f"WARNING: no test split in the data: {t['samples']} samples ({100 * t['fraction_of_train']:g}% "
                     f"of train, stratified by class, seed {t['seed']}) are held out as the test split; test figures "
                     f"come from your training set's distribution, not from a test set of your own (add a test/ "
                     f"folder for that)")
    return lines


def stratified_split(y: np.ndarray, valid: float, test: float, seed: int) -> dict[str, np.ndarray]:
    """Indices of train / valid / test: each class shuffled with ``seed`` and cut by the fractions, so a
    class of n samples gives round(n * valid) to valid and round(n * test) to test (at least one each
    when it has three or more)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[np.ndarray]] = {s: [] for s in SPLITS}
    for c in np.unique(y):
        idx = np.flatnonzero(y == c)
        rng.shuffle(idx)
        n = len(idx)
        n_va = max(1 if n >= 3 and valid > 0 else 0, round(n * valid))
        n_te = max(1 if n >= 3 and test > 0 else 0, round(n * test))
        out["valid"].append(idx[:n_va])
        out["test"].append(idx[n_va:n_va + n_te])
        out["train"].append(idx[n_va + n_te:])
    return {s: np.sort(np.concatenate(v)) if v else np.zeros(0, np.int64) for s, v in out.items()}
