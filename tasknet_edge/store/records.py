"""The JSON records this package writes (a point's metrics.json and manifest.json, a task model's
task_model.json), read back with every field that code later uses checked for its type.

A record that parses but was edited or damaged (a list where an object was, a missing key) is a
UserError naming the file and the field here, not an AttributeError three modules later, possibly after
results.csv was rewritten.  Torch-free.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError

from .artifacts import json_field, read_json

NUM = (int, float)
OPT_NUM = (int, float, type(None))
OPT_INT = (int, type(None))
OPT_STR = (str, type(None))
SHA256_LEN = 64

Fields = dict[str, type | tuple[type, ...]]

METRICS_REQUIRED: Fields = {"recipe": str, "scheme": str, "z": OPT_INT, "cut": OPT_STR, "test_accuracy": OPT_NUM,
                            "task_loss": NUM, "recon_loss": NUM, "train_seconds": NUM}
METRICS_OPTIONAL: Fields = {"lam": OPT_NUM, "restarts": int, "attempts": list, "chosen_attempt": int,
                            "codec_sha256": str, "uncompressed_test_accuracy": OPT_NUM, "history": list}
MANIFEST_REQUIRED: Fields = {"config": dict}
MANIFEST_OPTIONAL: Fields = {"inputs": dict}
RUN_CONFIG_REQUIRED: Fields = {"recipe": str, "scheme": str, "z": OPT_INT, "cut": OPT_STR}
RUN_CONFIG_OPTIONAL: Fields = {"lam": OPT_NUM, "data_dir": OPT_STR, "config_version": int}
TASK_MODEL_REQUIRED: Fields = {"test_accuracy": OPT_NUM,  # None: a regression (its metric is a task loss)
                                "file_sha256": str, "state_sha256": str}
TASK_MODEL_OPTIONAL: Fields = {"weights": str}


def check_fields(obj: Any, where: str | os.PathLike, required: Fields, optional: Fields | None = None) -> dict:
    """``obj`` if it is an object with every required field (and each optional one present) of its type."""
    for key, types in required.items():
        json_field(obj, key, types, where)
    for key, types in (optional or {}).items():
        json_field(obj, key, types, where, default=None)
    return obj


def read_record(path: str | os.PathLike, what: str, required: Fields, optional: Fields | None = None) -> dict:
    return check_fields(read_json(path, what), path, required, optional)


def read_metrics(path: str | os.PathLike, strict: bool = True) -> dict[str, Any]:
    """A point's metrics.json, with the attempts the restart rule reads checked too.  ``strict=False`` (loading
    one run, reading accuracies) needs no field, but every field present must have its type."""
    m = read_record(path, "run metrics", METRICS_REQUIRED if strict else {},
                    {**METRICS_OPTIONAL, **({} if strict else METRICS_REQUIRED)})
    attempts = m.get("attempts")
    if attempts:
        chosen = m.get("chosen_attempt", 0)
        if not 0 <= chosen < len(attempts):
            raise UserError(f"{os.fspath(path)!r}: chosen_attempt {chosen} is not one of its {len(attempts)} attempts")
        for a in attempts:
            valid = json_field(a, "valid", dict, f"{os.fspath(path)} (attempts)")
            json_field(valid, "accuracy", OPT_NUM, f"{os.fspath(path)} (attempts.valid)", default=None)
    sha = m.get("codec_sha256")
    if sha is not None and len(sha) != SHA256_LEN:
        raise UserError(f"{os.fspath(path)!r}: codec_sha256 is not a sha256 hex digest")
    return m


def chosen_valid_accuracy(m: dict[str, Any]) -> float | None:
    """The full validation-split accuracy a trained point was kept by (its chosen attempt), if recorded."""
    attempts = m.get("attempts") or []
    if not attempts:
        return None
    return (attempts[int(m.get("chosen_attempt") or 0)].get("valid") or {}).get("accuracy")


def read_run_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """A point's manifest.json: its config (what it was trained with) and the hashes of its inputs."""
    man = read_record(path, "run manifest", MANIFEST_REQUIRED, MANIFEST_OPTIONAL)
    inputs = man.get("inputs") or {}
    json_field(inputs, "task_model", OPT_STR, f"{os.fspath(path)} (inputs)", default=None)
    json_field(inputs, "data", OPT_STR, f"{os.fspath(path)} (inputs)", default=None)
    return man


def run_config(man: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """The config of a run manifest with the keys loading a run needs, each of its type."""
    return check_fields(man["config"], f"{os.fspath(path)} (config)", RUN_CONFIG_REQUIRED, RUN_CONFIG_OPTIONAL)


def read_task_model_record(path: str | os.PathLike) -> dict[str, Any]:
    return read_record(path, "task model record", TASK_MODEL_REQUIRED, TASK_MODEL_OPTIONAL)


def codec_matches(run_dir: Path, metrics: dict[str, Any]) -> str | None:
    """Why a finished point's codec.pt cannot be trusted (missing, no recorded hash, changed), or None."""
    from .artifacts import sha256_file

    codec = run_dir / "codec.pt"
    if not codec.is_file():
        return "its codec.pt is missing"
    want = metrics.get("codec_sha256")
    if not want:
        return "its metrics.json records no codec.pt hash"
    try:
        got = sha256_file(codec)
    except OSError as e:
        return f"its codec.pt cannot be read ({e.strerror or e})"
    return None if got == want else "its codec.pt does not match the recorded sha256 (damaged or replaced)"
