"""What both ends of the link read from an export (the model file, its verified hash, the codec id) and the
shared tag key.  Standard library only, as are :mod:`tasknet_edge.store.artifacts` and :mod:`tasknet_edge.codec.message` at
import (a robot imports them); numpy only to read an entropy-coding prior.

``RUN_DIR`` may be a trained run (its
``export_edgetpu/`` or ``export_cpu/`` is used) or an export directory itself.  The export's
``manifest.json`` holds the SHA-256 of ``robot.tflite`` and ``server.onnx``; the end that loads a model
checks that file against it, and both derive the frame's codec id from the pair of hashes
(:func:`tasknet_edge.link.frame.codec_id`), so a robot and a server agree on the id without sharing
files beyond the export.

Entropy-coded payloads (``payload="entropy"``) also read the export's ``prior.json``, only as the bytes
its manifest hashed (as :func:`tasknet_edge.export.verify.load_prior`, which a robot cannot import), and
take the codec id of the pair *and* that prior, so an int8 end and an entropy end refuse each other's frames.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasknet_edge.codec.message import PAYLOADS
from tasknet_edge.errors import UserError
from tasknet_edge.link.frame import codec_id, mac_key
from tasknet_edge.link.transport import read_small_file
from tasknet_edge.store.artifacts import sha256_bytes, sha256_file

ROBOT_FILE, SERVER_FILE, PRIOR_FILE = "robot.tflite", "server.onnx", "prior.json"
EXPORT_DIRS = ("export_edgetpu", "export_cpu")


@dataclass(frozen=True)
class Deployment:
    """One exported pair as the link sees it."""

    export_dir: Path
    codec_id: int
    message: str  # message kind (tasknet_edge.codec.message.MESSAGES)
    message_bytes: int  # Z
    task: str  # "classification" or "regression"
    report: dict[str, Any]
    prior: Any = None  # the prior table [Z, 256] (numpy) of entropy-coded payloads, else None

    @property
    def payload(self) -> str:
        """The payload kind (tasknet_edge.codec.message.PAYLOADS) these ends send: entropy-coded when a prior is loaded."""
        return "int8" if self.prior is None else "entropy"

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


def _not_the_manifests(path: Path) -> UserError:
    return UserError(f"{str(path)!r} does not match the SHA-256 in its export manifest: "
                     f"the file was changed or belongs to another export")


def load_deployment(run_dir: str | os.PathLike, *, verify: tuple[str, ...] = (), payload: str = "int8") -> Deployment:
    """Read an export; each file named in ``verify`` (ROBOT_FILE, SERVER_FILE) must match its manifest hash.
    ``payload="entropy"``: also its prior table (:func:`load_prior`), and the codec id that goes with it."""
    if payload not in PAYLOADS:
        raise UserError(f"unknown payload {payload!r}; valid: {', '.join(PAYLOADS)}")
    d = find_export(run_dir)
    manifest = read_json(d / "manifest.json", "export manifest")
    report = read_json(d / "export.json", "export report")
    outputs = manifest.get("outputs")
    if not isinstance(outputs, dict) or not all(isinstance(outputs.get(f), str)
                                                for f in (ROBOT_FILE, SERVER_FILE, "export.json")):
        raise UserError(f"export manifest {str(d / 'manifest.json')!r} lacks the hashes of {ROBOT_FILE}, "
                        f"{SERVER_FILE} and export.json; re-export the run")
    for name in ("export.json", *verify):  # the report too: its message size and task steer both ends
        path = d / name
        if not path.is_file():
            raise UserError(f"{str(path)!r} is missing from the export")
        if sha256_file(path) != outputs[name]:
            raise _not_the_manifests(path)
    z = report.get("message_bytes")
    if not isinstance(z, int) or z < 1:
        raise UserError(f"export report {str(d / 'export.json')!r} has no message size (message_bytes)")
    prior = load_prior(d, outputs, z) if payload == "entropy" else None
    cid = codec_id(outputs[ROBOT_FILE], outputs[SERVER_FILE], outputs[PRIOR_FILE] if prior is not None else None)
    return Deployment(d, cid, str(report.get("message", "scalar")), z, str(report.get("task", "classification")),
                      report, prior)


def load_prior(export_dir: Path, outputs: dict[str, Any], z: int | None) -> Any:
    """The prior table of ``export_dir/prior.json`` for ``z``-byte messages (None: any Z), read once and used
    only if those bytes are the ones ``outputs`` (the manifest's hashes) recorded."""
    from tasknet_edge.export.runtime import read_prior  # numpy: only where entropy coding is asked for

    path = export_dir / PRIOR_FILE
    if not isinstance(outputs.get(PRIOR_FILE), str):
        raise UserError(f"export {str(export_dir)!r} has no {PRIOR_FILE} in its manifest, so it cannot send "
                        f"entropy-coded payloads: re-export the run ('tasknet export'), or use --payload int8")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{str(path)!r} is missing from the export (entropy-coded payloads need it; "
                        f"or use --payload int8)") from None
    except OSError as e:
        raise UserError(f"cannot read {str(path)!r}: {e.strerror}") from None
    if sha256_bytes(data) != outputs[PRIOR_FILE]:
        raise _not_the_manifests(path)
    try:
        return read_prior(data, z)
    except ValueError as e:
        raise UserError(f"{str(path)!r} is not a prior table{f' for {z}-byte messages' if z else ''}: "
                        f"{str(e)[:120]}") from None


TAG_KEY_BYTES = (16, 64)
_TEXT_KEY = frozenset(range(0x20, 0x7F))  # printable ASCII: hex, base64, a passphrase


def read_tag_key(path: str | None) -> bytes | None:
    """The tag key for a shared secret in a file, or None.

    The file must be a regular file (a FIFO or device is refused at once, never read) holding 16-64 bytes.
    A *text* key (every byte printable ASCII, e.g. ``openssl rand -hex 32 > key``) may end with one
    newline (``\\n`` or ``\\r\\n``), which is not part of the key; any other file is the key byte for
    byte, whitespace bytes included."""
    if path is None:
        return None
    data = read_small_file(path, "tag key file", TAG_KEY_BYTES[1] + 2)
    text = data.removesuffix(b"\n").removesuffix(b"\r") if data.endswith(b"\n") else data
    key = text if text and set(text) <= _TEXT_KEY else data
    if not TAG_KEY_BYTES[0] <= len(key) <= TAG_KEY_BYTES[1]:
        raise UserError(f"tag key file {path!r} holds a {len(key)}-byte key; a shared key is "
                        f"{TAG_KEY_BYTES[0]}-{TAG_KEY_BYTES[1]} bytes (a text key may end with one newline)")
    return mac_key(key)
