"""A real ``edgetpu_compiler`` beside the emulation: run it (when one is on PATH) into a scratch folder and read
its verdict, counts and operator table out of its ``-s`` log.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from typing import Any

from tasknet_edge.check.facts import KIB, MAPPED, MIB

REAL_COMPILER_TIMEOUT_S = 300.0

_SIZE_RE = r"([0-9.]+)\s*(MiB|KiB|B)"


def _parse_size(text: str, label: str) -> int | None:
    mm = re.search(re.escape(label) + r":\s*" + _SIZE_RE, text)
    if not mm:
        return None
    scale = {"MiB": MIB, "KiB": KIB, "B": 1}[mm.group(2)]
    return round(float(mm.group(1)) * scale)


def _parse_int(text: str, label: str) -> int | None:
    mm = re.search(re.escape(label) + r":\s*(\d+)", text)
    return int(mm.group(1)) if mm else None


def parse_compiler_output(text: str, returncode: int) -> dict[str, Any]:
    """Read the counts and verdict out of ``edgetpu_compiler -s`` output."""
    version = re.search(r"Edge TPU Compiler version (\S+)", text)
    rows = []
    table = re.search(r"^Operator\s+Count\s+Status\s*$", text, re.M)
    if table:
        for line in text[table.end():].splitlines():
            mm = re.match(r"^([A-Z0-9_]+)\s+(\d+)\s+(\S.*?)\s*$", line)
            if mm:
                rows.append({"op": mm.group(1), "count": int(mm.group(2)), "status": mm.group(3)})
            elif line.strip() and rows:
                break
    total = _parse_int(text, "Total number of operations")
    tpu = _parse_int(text, "Number of operations that will run on Edge TPU")
    cpu = _parse_int(text, "Number of operations that will run on CPU")
    if tpu is None and rows:
        tpu = sum(r["count"] for r in rows if r["status"] == MAPPED)
    if tpu is None and total is not None:
        tpu = total
    if cpu is None and total is not None and tpu is not None:
        cpu = total - tpu
    fatal_lines = [ln.strip() for ln in text.splitlines()
                   if re.match(r"\s*(Invalid model|Model not quantized|Model could not be parsed|ERROR:|"
                               r"Compilation failed|Internal compiler error)", ln)]
    off_chip = _parse_size(text, "Off-chip memory used for streaming uncached model parameters")
    fatal: str | None = " / ".join(dict.fromkeys(fatal_lines[-3:])) if fatal_lines else None
    if fatal is None and returncode != 0:
        fatal = f"exit status {returncode}"
    if fatal is None and total is None:
        fatal = "its output holds no operation counts"
    exit_code = 2 if fatal is not None else 1 if cpu or off_chip else 0
    return {
        "version": version.group(1) if version else None,
        "returncode": returncode,
        "exit_code": exit_code,
        "verdict": {0: "mapped", 1: "partial", 2: "rejected"}[exit_code],
        "fatal": fatal,
        "ops_total": total,
        "ops_on_edgetpu": tpu,
        "ops_on_cpu": cpu,
        "edgetpu_subgraphs": _parse_int(text, "Number of Edge TPU subgraphs"),
        "on_chip_param_bytes": _parse_size(text, "On-chip memory used for caching model parameters"),
        "off_chip_param_bytes": off_chip,
        "operators": rows,
        "output_tail": text[-4000:],
    }


def run_real_compiler(model_path: str | os.PathLike[str], exe: str | None = None,
                      timeout_s: float = REAL_COMPILER_TIMEOUT_S) -> dict[str, Any] | None:
    """Run a real ``edgetpu_compiler -s`` (if one is on PATH) into a scratch dir; None when there is none."""
    exe = exe or shutil.which("edgetpu_compiler")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory(prefix="tasknet-edgetpu-") as tmp:
        try:
            proc = subprocess.run([exe, "-s", "-o", tmp, str(model_path)], capture_output=True, text=True,
                                  errors="replace", timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            return {"path": exe, "error": f"timed out after {timeout_s:.0f} s", "exit_code": None}
        except OSError as e:
            return {"path": exe, "error": f"could not run: {e.strerror or e}", "exit_code": None}
    return {"path": exe, **parse_compiler_output(proc.stdout + "\n" + proc.stderr, proc.returncode)}


