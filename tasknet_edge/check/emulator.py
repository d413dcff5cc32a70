"""The emulated Edge TPU compiler check's entry point: a ``.tflite`` path or its bytes in, a :class:`CheckReport`
out, with a real ``edgetpu_compiler``'s verdict beside it when one is on PATH.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from tasknet_edge.check.facts import BUDGET_RULE, DEFAULT_ON_CHIP_BUDGET_BYTES, valid_budget_bytes
from tasknet_edge.check.partition import analyse
from tasknet_edge.check.reader import (
    MAX_FILE_BYTES,
    InvalidModelError,
    Malformed,
    parse_model,
    read_model_file,
)
from tasknet_edge.check.real_compiler import REAL_COMPILER_TIMEOUT_S, run_real_compiler
from tasknet_edge.check.report import CheckReport
from tasknet_edge.errors import UserError


def _printable(name: str) -> str:
    """The model name with control characters escaped, so that an error about it stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in name)


def check_model(model: str | os.PathLike[str] | bytes | bytearray | memoryview, *,
                on_chip_budget_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES, model_name: str | None = None,
                real_compiler: bool | None = None,
                real_compiler_timeout_s: float = REAL_COMPILER_TIMEOUT_S) -> CheckReport:
    """Judge a .tflite model (a path or its bytes) as edgetpu_compiler 16.0 would; see the module docstring.

    ``real_compiler``: None runs a real ``edgetpu_compiler`` when one is on PATH, False never, True requires
    one.  Raises :class:`InvalidModelError` for bytes that are not a loadable TFLite file and ``UserError``
    for a missing file or a bad budget; everything the compiler itself would refuse is a report with exit 2.
    """
    if not valid_budget_bytes(on_chip_budget_bytes):
        raise UserError(f"on-chip parameter budget {on_chip_budget_bytes!r} bytes is invalid; valid: {BUDGET_RULE}")
    path: Path | None = None
    if isinstance(model, bytes | bytearray | memoryview):
        data = bytes(model)
        if len(data) > MAX_FILE_BYTES:
            raise InvalidModelError("the model is larger than the 2 GiB a TFLite FlatBuffer can address")
        name = _printable(model_name or "model.tflite")
    else:
        path = Path(model)
        name = _printable(model_name or path.name)
        data = read_model_file(path)
    t0 = time.perf_counter()
    parsed = parse_model(data, name)
    report = CheckReport(model_name=name, model_path=str(path) if path else None, input_size_bytes=len(data),
                         on_chip_budget_bytes=int(on_chip_budget_bytes), model_ops=len(parsed.ops))
    try:
        analyse(parsed, report)
    except Malformed as e:  # an options table that points outside the file
        raise InvalidModelError(f"{name} is a corrupt or truncated TFLite file: {e}") from None
    report.elapsed_ms = (time.perf_counter() - t0) * 1000
    if real_compiler is not False:
        exe = shutil.which("edgetpu_compiler")
        if exe is None and real_compiler:
            raise UserError("no edgetpu_compiler on PATH; install it from Coral's apt repository or drop the "
                            "request for the real compiler")
        if exe is not None:
            report.real_compiler = _run_real(exe, path, data, name, real_compiler_timeout_s)
            if report.real_compiler.get("exit_code") is not None:
                report.real_compiler["agrees_with_emulation"] = \
                    report.real_compiler["exit_code"] == report.emulated_exit_code
    return report


def _run_real(exe: str, path: Path | None, data: bytes, name: str, timeout_s: float) -> dict[str, Any]:
    if path is not None:
        return run_real_compiler(path, exe, timeout_s) or {}
    with tempfile.TemporaryDirectory(prefix="tasknet-edgetpu-in-") as tmp:
        p = Path(tmp) / (Path(name).name or "model.tflite")
        p.write_bytes(data)
        return run_real_compiler(p, exe, timeout_s) or {}


