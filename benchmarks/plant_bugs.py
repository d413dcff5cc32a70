"""Plant plausible bugs one at a time in a temporary copy of the repository and run the tests that claim to
cover each: a bug is *caught* when a covering test fails, *missed* when they all pass.

    python -m tasknet_edge.benchmarks.plant_bugs                 # every plant, record in docs/figures
    python -m tasknet_edge.benchmarks.plant_bugs --only kl-summed-over-batch --control

The copy is the working tree without its virtual environments; the package is imported from it (the
copy's ``tasknet_edge/`` with ``cli``, ``export`` and ``benchmarks`` linked in, first on ``PYTHONPATH``), so
the planted code is what the tests and their subprocesses run.  ``--control`` also runs each plant's tests
on the unplanted copy: a bug counts as caught only where they pass without it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "figures" / "plant_bugs.json"
SUBPACKAGES = ("cli", "export", "benchmarks")  # top-level folders installed as tasknet_edge.<name>
IGNORE = shutil.ignore_patterns(".venv*", ".git", "runs", "mutants", "build", "dist", "*.egg-info", "__pycache__",
                                ".pytest_cache", ".ruff_cache", ".hypothesis")


@dataclass(frozen=True)
class Plant:
    name: str
    item: int  # the gap it stands for (issue numbering of the seven)
    what: str
    path: str  # repository-relative file the bug goes into
    old: str  # exact text replaced (must occur once)
    new: str
    tests: tuple[str, ...]  # pytest arguments: the tests that claim to cover it


PLANTS: tuple[Plant, ...] = (
    Plant("kl-summed-over-batch", 1, "the VAE's KL summed over the batch instead of averaged",
          "tasknet_edge/codec/codec.py",
          "kl = 0.5 * (mean.pow(2) + logvar.exp() - 1 - logvar).sum(dim=1).mean()",
          "kl = 0.5 * (mean.pow(2) + logvar.exp() - 1 - logvar).sum()",
          ("tests/test_claims.py::test_tasknet_at_z2_beats_chance_and_the_task_agnostic_codec",)),
    Plant("floor-for-returns-none", 2, "the sweep gives no point a restart floor",
          "tasknet_edge/train/sweep.py",
          "        p = plan[i]\n        if native is not None or not (p.scheme.uses_task",
          "        return None\n        p = plan[i]\n        if native is not None or not (p.scheme.uses_task",
          ("tests/test_claims.py", "tests/test_refine.py", "tests/test_core.py", "-k",
           "sweep or chain or speculative or refin or resume or floor")),
    Plant("second-stderr-line", 3, "the CLI prints a second stderr line after every error",
          "cli/main.py",
          '            click.echo(f"error: {line}", err=True)\n',
          '            click.echo(f"error: {line}", err=True)\n            click.echo("see above", err=True)\n',
          ("tests/test_hostile.py",)),
    Plant("input-quantize-on-cpu", 4, "the emulated check sends every input QUANTIZE to the CPU",
          "tasknet_edge/check/judge.py",
          "return t in self.model_inputs and t not in self.producer and self.m.tensors[t].type in FLOATS",
          "return t in self.model_inputs and t not in self.producer",
          ("tests/test_edgetpu_check.py",)),
    Plant("input-zero-point-off-by-one", 5, "the int8 input quantization shifted by one step",
          "export/runtime.py",
          "np.clip(np.rint(x / scale) + zero, info.min, info.max)",
          "np.clip(np.rint(x / scale) + zero + 1, info.min, info.max)",
          ("tests/test_export.py::test_message_bytes_match_pytorch",)),
    Plant("results-shifted-by-four-messages", 6,
          "the server answers each message with the result of the message four places on in its batch",
          "tasknet_edge/link/server.py",
          "        payloads = self.results(self.decode(q))\n",
          "        payloads = self.results(self.decode(q))\n"
          "        payloads = list(payloads[4:]) + list(payloads[:4])\n",
          ("tests/test_link.py",)),
    Plant("check-import-fails", 7, "the emulated Edge TPU check cannot be imported",
          "tasknet_edge/check/emulator.py",
          "from __future__ import annotations\n",
          "from __future__ import annotations\n\nimport tasknet_edge.planted_missing_module  # noqa: F401\n",
          ("tests/test_export.py::test_edgetpu_check_is_in_the_report",)),
)


def make_copy(dest: Path, *, nested: bool = False) -> Path:
    """The working tree copied to ``dest/repo``, importable as ``tasknet_edge`` from there; ``dest/shared``
    points at the tree's ``../shared`` (golden compiler outputs) when there is one.  The installed
    sub-packages are linked into ``tasknet_edge/``, or with ``nested`` moved there (linked back to their
    top-level names) for tools that do not follow links into folders."""
    repo = dest / "repo"
    shutil.copytree(ROOT, repo, ignore=IGNORE, symlinks=True)
    for name in SUBPACKAGES:
        inner, outer = repo / "tasknet_edge" / name, repo / name
        if nested:
            outer.rename(inner)
            outer.symlink_to(Path("tasknet_edge") / name, target_is_directory=True)
        else:
            inner.symlink_to(Path("..") / name, target_is_directory=True)
    shared = ROOT.parent / "shared"
    if shared.is_dir():
        (dest / "shared").symlink_to(shared.resolve(), target_is_directory=True)
    return repo


def apply(repo: Path, plant: Plant) -> None:
    path = repo / plant.path
    text = path.read_text()
    n = text.count(plant.old)
    if n != 1:
        raise RuntimeError(f"plant {plant.name}: the text to replace occurs {n} times in {plant.path} (code moved?)")
    path.write_text(text.replace(plant.old, plant.new))


def run_tests(repo: Path, tests: tuple[str, ...], timeout_s: float) -> dict[str, Any]:
    """The tests in ``repo`` with its package first on the path: exit code, failing test ids, seconds."""
    env = {**os.environ, "PYTHONPATH": str(repo), "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-n", "0", "-rfE", *tests]
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=timeout_s)
        code, out = res.returncode, res.stdout + res.stderr
    except subprocess.TimeoutExpired as e:
        code, out = -1, f"timed out after {timeout_s:g} s\n{e.stdout or ''}"
    failed = sorted(set(re.findall(r"^(?:FAILED|ERROR) (\S+)", out, re.M)))
    counts = re.findall(r"^=*\s*(\d+ (?:passed|failed|error|skipped|deselected).*?)\s*=*$", out, re.M)
    why = re.findall(r"^E\s+(.+)$", out, re.M)  # the first assertion or error a failing test printed
    return {"exit_code": code, "failed": failed, "summary": (counts[-1] if counts else out.strip()[-200:])[:300],
            "first_error": why[0][:300] if why else None, "seconds": round(time.perf_counter() - t0, 1)}


def verdict(planted: dict[str, Any], control: dict[str, Any] | None) -> str:
    """caught / missed, or why neither can be said (pytest exit 1: tests failed; 0: all passed)."""
    if control is not None and control["exit_code"] != 0:
        return "control-failed"  # the tests fail without the bug too: they prove nothing about it
    return {0: "missed", 1: "caught"}.get(planted["exit_code"], "error")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=[p.name for p in PLANTS], help="plant only these")
    ap.add_argument("--control", action="store_true", help="also run each plant's tests without the bug")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per test run")
    ap.add_argument("--out", type=Path, default=OUT, help="the JSON record (merged by plant name)")
    args = ap.parse_args(argv)
    plants = [p for p in PLANTS if not args.only or p.name in args.only]
    record = json.loads(args.out.read_text()) if args.out.is_file() else {}
    rows = {r["name"]: r for r in record.get("plants", [])}  # earlier runs of other plants are kept
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True,
                                text=True).stdout.strip())
    for plant in plants:
        with tempfile.TemporaryDirectory(prefix="plant-") as tmp:
            repo = make_copy(Path(tmp))
            control = run_tests(repo, plant.tests, args.timeout) if args.control else None
            apply(repo, plant)
            planted = run_tests(repo, plant.tests, args.timeout)
        row = {"name": plant.name, "item": plant.item, "what": plant.what, "file": plant.path,
               "tests": list(plant.tests), "verdict": verdict(planted, control), "planted": planted,
               "control": control, "commit": commit + ("+dirty" if dirty else ""),
               "load_avg_1m": round(os.getloadavg()[0], 2), "measured": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        rows[plant.name] = row
        print(f"{plant.name:40s} {row['verdict']:15s} {planted['seconds']:7.1f} s  {planted['summary']}", flush=True)
        write_record(args.out, rows)
    return 0


def write_record(out: Path, rows: dict[str, dict[str, Any]]) -> Path:
    """The figures record: a README table row per plant (its verdict) and every run's details."""
    from tasknet_edge.bench.figures import record

    order = [p.name for p in PLANTS]
    plants = sorted((r for r in rows.values() if r["name"] in order), key=lambda r: order.index(r["name"]))
    return record(out.stem, "python -m tasknet_edge.benchmarks.plant_bugs",
                  [(f"planted bug {r['item']}: {r['what']}", r["verdict"]) for r in plants], out_dir=out.parent,
                  extra={"plants": plants})


if __name__ == "__main__":
    sys.exit(main())
