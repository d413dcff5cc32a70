"""What both ends of the link read from an export (the model file, its verified hash, the codec id) and the
shared tag key.  Standard library only, as is :mod:`tasknet_edge.artifacts` (a robot imports both).

``RUN_DIR`` may be a trained run (its
``export_edgetpu/`` or ``export_cpu/`` is used) or an export directory itself.  The export's
``manifest.json`` holds the SHA-256 of ``robot.tflite`` and ``server.onnx``; the end that loads a model
checks that file against it, and both derive the frame's codec id from the pair of hashes
(:func:`tasknet_edge.link.frame.codec_id`), so a robot and a server agree on the id without sharing
files beyond the export.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasknet_edge.artifacts import sha256_file
from tasknet_edge.errors import UserError
from tasknet_edge.link.frame import codec_id, mac_key

ROBOT_FILE, SERVER_FILE = "robot.tflite", "server.onnx"
EXPORT_DIRS = ("export_edgetpu", "export_cpu")


@dataclass(frozen=True)
class Deployment:
    """One exported pair as the link sees it."""

    export_dir: Path
    codec_id: int
    message: str  # message kind (tasknet_edge.message.MESSAGES)
    message_bytes: int  # Z
    task: str  # "classification" or "regression"
    report: dict[str, Any]

    @property
    def robot_model(self) -> Path:
        return self.export_dir / ROBOT_FILE

    @property
    def server_model(self) -> Path:
        return self.export_dir / SERVER_FILE


def read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{str(path)!r} is missing: not an export directory ('tasknet export RUN_DIR')") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"cannot read {what} {str(path)!r}: {type(e).__name__}") from None
    if not isinstance(data, dict):
        raise UserError(f"{what} {str(path)!r} is not a JSON object")
    return data


def find_export(run_dir: str | os.PathLike) -> Path:
    """The export directory of ``run_dir`` (itself when it holds manifest.json)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"run directory {str(d)!r} does not exist")
    for cand in (d, *(d / e for e in EXPORT_DIRS)):
        if (cand / "manifest.json").is_file() and (cand / "export.json").is_file():
            return cand
    raise UserError(f"{str(d)!r} has no export (no export_edgetpu/ with manifest.json); run "
                    f"'tasknet export {str(d)} --target edgetpu' first")


def load_deployment(run_dir: str | os.PathLike, *, verify: tuple[str, ...] = ()) -> Deployment:
    """Read an export; each file named in ``verify`` (ROBOT_FILE, SERVER_FILE) must match its manifest hash."""
    d = find_export(run_dir)
    manifest = read_json(d / "manifest.json", "export manifest")
    report = read_json(d / "export.json", "export report")
    outputs = manifest.get("outputs")
    if not isinstance(outputs, dict) or not all(isinstance(outputs.get(f), str) for f in (ROBOT_FILE, SERVER_FILE)):
        raise UserError(f"export manifest {str(d / 'manifest.json')!r} lacks the hashes of {ROBOT_FILE} and "
                        f"{SERVER_FILE}; re-export the run")
    for name in verify:
        path = d / name
        if not path.is_file():
            raise UserError(f"{str(path)!r} is missing from the export")
        if sha256_file(path) != outputs[name]:
            raise UserError(f"{str(path)!r} does not match the SHA-256 in its export manifest: "
                            f"the file was changed or belongs to another export")
    z = report.get("message_bytes")
    if not isinstance(z, int) or z < 1:
        raise UserError(f"export report {str(d / 'export.json')!r} has no message size (message_bytes)")
    return Deployment(d, codec_id(outputs[ROBOT_FILE], outputs[SERVER_FILE]), str(report.get("message", "scalar")),
                      z, str(report.get("task", "classification")), report)


def read_tag_key(path: str | None) -> bytes | None:
    """The tag key for a shared secret in a file (16-64 bytes after stripping whitespace), or None."""
    if path is None:
        return None
    try:
        key = Path(path).read_bytes().strip()
    except OSError as e:
        raise UserError(f"cannot read tag key file {path!r}: {e.strerror}") from None
    if not 16 <= len(key) <= 64:
        raise UserError(f"tag key file {path!r} holds {len(key)} bytes; a shared key is 16-64 bytes")
    return mac_key(key)
