"""An export directory loaded back only with the bytes its manifest.json hashed.

:mod:`tasknet_edge.export.runtime` stays free of anything but numpy and an interpreter (it is what a
robot runs); this module reads and checks the files, then hands the runtime verified bytes.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasknet_edge.errors import UserError, reading
from tasknet_edge.link.deploy import load_prior as read_verified_prior
from tasknet_edge.store.artifacts import json_field, read_json

from .runtime import RobotEncoder, ServerDecoder

if TYPE_CHECKING:
    import numpy as np


def export_hashes(export_dir: str | os.PathLike) -> dict[str, str]:
    """{file name: sha256} of an export's outputs, from its manifest.json."""
    path = Path(export_dir) / "manifest.json"
    outputs = json_field(read_json(path, "export manifest"), "outputs", dict, path)
    if not all(isinstance(v, str) for v in outputs.values()):
        raise UserError(f"{str(path)!r}: 'outputs' should map file names to sha256 strings")
    return outputs


def verified_bytes(path: str | os.PathLike, sha256: str | None) -> bytes:
    """The bytes of an exported file, refused before use if they are not the recorded ones."""
    with reading(path, "exported model"), open(path, "rb") as f:
        data = f.read()
    if sha256 is None:
        raise UserError(f"exported model {os.fspath(path)!r} has no sha256 in its manifest.json; export it again")
    if hashlib.sha256(data).hexdigest() != sha256:
        raise UserError(f"exported model {os.fspath(path)!r} does not match the sha256 in its manifest.json: "
                        f"damaged or replaced")
    return data


def load_prior(export_dir: str | os.PathLike, z: int | None = None) -> np.ndarray:
    """The export's entropy-coding prior table (``prior.json``), only with the bytes its manifest hashed (one
    reader for both: the link's, which a robot imports without this module)."""
    return read_verified_prior(Path(export_dir), export_hashes(export_dir), z)


def load_export(export_dir: str | os.PathLike, *, message: str = "scalar",
                **robot_kw: Any) -> tuple[RobotEncoder, ServerDecoder]:
    """The robot encoder and server decoder of an export directory, each verified against its manifest."""
    hashes = export_hashes(export_dir)
    d = Path(export_dir)
    robot = RobotEncoder(verified_bytes(d / "robot.tflite", hashes.get("robot.tflite")), message=message, **robot_kw)
    server = ServerDecoder(verified_bytes(d / "server.onnx", hashes.get("server.onnx")))
    return robot, server
