"""Mutation testing (mutmut) of the modules where a silent bug costs most, each against the tests that cover
it: the mutation score per module, and every surviving mutant's diff, recorded in docs/figures/mutation.json.

    python -m tasknet_edge.benchmarks.mutation                          # every module (make mutants)
    python -m tasknet_edge.benchmarks.mutation --only message --label after
    python -m tasknet_edge.benchmarks.mutation --only frame --tests-rev fd1cc0f --label before

Each module is mutated in a temporary copy of the working tree laid out as installed (``cli``, ``export``
and ``benchmarks`` inside ``tasknet_edge/``), so mutmut's copy in ``mutants/`` is the package the tests
import.  ``--tests-rev`` takes ``tests/`` from a git revision (the score of an older test suite against
today's code).  mutmut runs only the tests that reach the mutated function (its own coverage pass), one
mutant at a time (``--jobs``); minutes to tens of minutes a module on two cores, so not part of make test.

Score: mutants killed (a test failed, or it hung past mutmut's timeout) over the mutants tested (all those
made, or with ``--sample N`` N of them evenly spaced in name order: the same code gives the same sample, so
scores before and after a change of the tests compare); a mutant no test reaches counts as surviving.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

from tasknet_edge.benchmarks.plant_bugs import ROOT, make_copy

OUT = ROOT / "docs" / "figures" / "mutation.json"
KILLED = {"killed", "timeout", "caught by type check"}
# Surviving mutants that compute the same thing for every valid input (argued here, so a survivor is either
# killed by a test or listed with its reason).
EQUIVALENT = {
    "tasknet_edge.codec.message.x_decode_block__mutmut_39":
        "code index + 128 instead of - 128, then cast to int8: the cast wraps mod 256, so the bytes are the same",
    "tasknet_edge.codec.message.x_code_block__mutmut_9":
        "drops the int8 cast before widening: messages are int8 (every caller passes int8 arrays), unchanged by it",
    "tasknet_edge.export.tflite_export.x_pixel_grid__mutmut_9":
        "<= instead of < against 1e-3 of a step: only a distance of exactly 1e-3 tells them apart, and no "
        "float32 pixel times 255 or 256 lands there (a pixel is within ~1e-5 of its grid or far from it)",
    "tasknet_edge.codec.schemes.x_pairwise_task_loss__mutmut_9":
        "log_softmax over dim None: torch's implicit dim for the 2-D [C, K] logits is 1, the dim given",
    # the same mutant of floor_for, numbered 28 in the code of a0713b8 and 38 since d651796
    **dict.fromkeys(("tasknet_edge.train.sweep.x__run__mutmut_28", "tasknet_edge.train.sweep.x__run__mutmut_38"),
                    "q.z <= p.z instead of <: the only point of a chain at p's own Z is p itself, never finished "
                    "when its floor is asked (floor_for is called for unfinished points), and a sweep's Z are "
                    "deduplicated (sweep._check_grid)"),
    "tasknet_edge.codec.schemes.x_refines_one_byte__mutmut_25":
        "variational None instead of the scheme's flag at Z = 1: a variational scheme already returned False "
        "(its bytes are scalar at every Z), and for the others None and False resolve alike",
}


@dataclass(frozen=True)
class Target:
    name: str
    what: str
    files: tuple[str, ...]  # as installed (tasknet_edge/...)
    mutants: tuple[str, ...]  # fnmatch patterns of mutmut's mutant names to run
    tests: tuple[str, ...]  # pytest arguments selecting the covering tests
    inner: tuple[str, str] | None = None  # (function, nested function): keep mutants of that nested one only


TARGETS: tuple[Target, ...] = (
    Target("message", "message format and entropy coder", ("tasknet_edge/codec/message.py",),
           ("tasknet_edge.codec.message.*",),
           ("tests/test_entropy.py", "tests/test_message.py")),
    Target("frame", "frame encode/decode", ("tasknet_edge/link/frame.py",),
           ("tasknet_edge.link.frame.*",),
           ("tests/test_link.py", "tests/test_entropy.py", "tests/test_frame.py", "-k",
            "header or split_bench or frames or parse or truncation or bad_frames or tags or codec_id or block "
            "or frame or results")),
    Target("restarts", "restart rules", ("tasknet_edge/train/restarts.py",), ("tasknet_edge.train.restarts.*",),
           ("tests/test_claims.py", "tests/test_core.py", "-k", "chance or floor_rule or boundaries or restarted or stuck")),
    Target("floor", "the sweep's restart floor (sweep.floor_for)", ("tasknet_edge/train/sweep.py",),
           ("tasknet_edge.train.sweep.x__run__mutmut_*",), ("tests/test_claims.py", "-k", "floor"),
           inner=("_run", "floor_for")),
    Target("schemes", "the schemes' losses", ("tasknet_edge/codec/schemes.py",), ("tasknet_edge.codec.schemes.*",),
           ("tests/test_schemes.py", "tests/test_expected_code.py", "tests/test_core.py::test_weighted_objective_matches_eq_1",
            "tests/test_core.py::test_task_loss_is_zero_only_when_outputs_agree",
            "tests/test_core.py::test_soft_target_temperature", "-k", "not carries_the_digit and not augmented")),
    Target("export-quantization", "the export's quantization parameters (input range and grid)",
           ("tasknet_edge/export/tflite_export.py",),
           ("tasknet_edge.export.tflite_export.x_pixel_grid__mutmut_*",
            "tasknet_edge.export.tflite_export.x_pin_input_range__mutmut_*"),
           ("tests/test_export.py", "-k", "pinned or pixel_grid or grid_and_its_pin")),
    Target("partitioner", "the emulated Edge TPU check's partitioner",
           ("tasknet_edge/check/partition.py", "tasknet_edge/check/judge.py"),
           ("tasknet_edge.check.partition.x_partition__mutmut_*",
            "tasknet_edge.check.judge.x*Judge*is_input_edge__mutmut_*",
            "tasknet_edge.check.judge.x*Judge*is_output_edge__mutmut_*",
            "tasknet_edge.check.judge.x*Judge*is_edge__mutmut_*"),
           ("tests/test_edgetpu_check.py",)),
)


def _toml_list(items: tuple[str, ...] | list[str]) -> str:
    return "[" + ", ".join(json.dumps(i) for i in items) + "]"


def configure(repo: Path, target: Target, timeout_multiplier: float) -> None:
    """mutmut's settings for ``target`` in the copy's pyproject.toml."""
    existing = [t for t in target.tests if not t.startswith("tests/") or (repo / t.split("::")[0]).exists()]
    with open(repo / "pyproject.toml", "a") as f:
        f.write(f"""
[tool.mutmut]
source_paths = ["tasknet_edge"]
only_mutate = {_toml_list(target.files)}
pytest_add_cli_args_test_selection = {_toml_list(existing)}
pytest_add_cli_args = ["-p", "no:xdist", "-p", "no:cacheprovider", "-p", "no:timeout"]
# torch is not fork-safe after use: fork each mutant from a clean server process
process_isolation = "forkserver"
use_git_change_detection = false
timeout_multiplier = {timeout_multiplier}
""")


def copy_tests(repo: Path, rev: str) -> None:
    """Replace the copy's tests/ with the tests of git revision ``rev``."""
    import shutil

    shutil.rmtree(repo / "tests")
    with tempfile.TemporaryFile() as tar:
        subprocess.run(["git", "-C", str(ROOT), "archive", rev, "tests"], stdout=tar, check=True)
        tar.seek(0)
        with tarfile.open(fileobj=tar) as t:
            t.extractall(repo, filter="data")


@contextmanager
def _cwd(path: Path):
    old = Path.cwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _mutmut(repo: Path, args: list[str], log, timeout_s: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(repo)}
    exe = Path(sys.executable).parent / "mutmut"
    res = subprocess.run(["nice", "-n", "5", str(exe), *args], cwd=repo, env=env, capture_output=True, text=True,
                         timeout=timeout_s)
    log.write(f"$ mutmut {' '.join(args)}\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}\n")
    log.flush()
    return res


def statuses(repo: Path, files: tuple[str, ...]) -> dict[str, str]:
    """Mutant name -> mutmut's status, from its per-file records."""
    from mutmut.stats import status_by_exit_code

    out = {}
    for f in files:
        meta = repo / "mutants" / (f + ".meta")
        if meta.is_file():
            for k, v in json.loads(meta.read_text())["exit_code_by_key"].items():
                out[k] = status_by_exit_code[v]
    return out


def _file_of(name: str, files: tuple[str, ...]) -> str:
    """The one of ``files`` that mutant ``name`` (``package.module.x_function__mutmut_N``) mutates."""
    module = name.rpartition(".x")[0]
    return next(f for f in files if f.removesuffix(".py").replace("/", ".") == module)


def diffs(repo: Path, names: list[str], files: tuple[str, ...]) -> dict[str, str]:
    """Each mutant's diff against the original function (mutmut's own rendering)."""
    from mutmut.configuration import reset_config
    from mutmut.mutation.diff_apply import get_diff_for_mutant

    with _cwd(repo):
        reset_config()
        try:
            return {n: get_diff_for_mutant(n, path=Path(_file_of(n, files))) for n in names}
        finally:
            reset_config()


def inner_lines(repo: Path, path: str, outer: str, inner: str) -> set[str]:
    """The stripped source lines of function ``inner`` nested in ``outer`` of ``path``."""
    src = (repo / path).read_text()
    fn = next(n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.FunctionDef) and n.name == outer)
    sub = next(n for n in ast.walk(fn) if isinstance(n, ast.FunctionDef) and n.name == inner)
    lines = src.splitlines()[sub.lineno - 1:sub.end_lineno]
    return {ln.strip() for ln in lines if ln.strip()}


def _changed_lines(diff: str) -> list[str]:
    return [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]


def _natural(name: str) -> tuple[str, int]:
    """Sort key of a mutant name: its function, then its number."""
    stem, _, num = name.rpartition("__mutmut_")
    return stem, int(num) if num.isdigit() else -1


def run_target(target: Target, *, tests_rev: str | None, jobs: int, timeout_s: float, sample: int | None,
               log) -> dict[str, Any]:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"mutants-{target.name}-") as tmp:
        repo = make_copy(Path(tmp), nested=True)
        if tests_rev:
            copy_tests(repo, tests_rev)
        configure(repo, target, 15.0)
        # first pass: mutmut makes every mutant of the files and maps tests to functions (its coverage
        # pass); a name that matches nothing stops it there
        _mutmut(repo, ["run", "--max-children", str(jobs), "tasknet_edge.no_such_mutant"], log, timeout_s)
        names = sorted((n for n in statuses(repo, target.files) if any(fnmatch(n, p) for p in target.mutants)),
                       key=_natural)
        if target.inner is not None:  # mutmut mutates top-level functions: keep the nested one's mutants
            keep = inner_lines(repo, target.files[0], *target.inner)
            d = diffs(repo, names, target.files)
            names = [n for n in names if _changed_lines(d[n]) and all(c in keep for c in _changed_lines(d[n]))]
        if not names:
            raise RuntimeError(f"{target.name}: mutmut made no mutant the patterns select")
        made = len(names)
        if sample and made > sample:  # evenly spaced, so the same code gives the same sample
            names = [names[i * made // sample] for i in range(sample)]
        res = _mutmut(repo, ["run", "--max-children", str(jobs), *names], log, timeout_s)
        status = {n: s for n, s in statuses(repo, target.files).items() if n in set(names)}
        if not status or all(s == "not checked" for s in status.values()):
            raise RuntimeError(f"{target.name}: mutmut ran no mutant (exit {res.returncode}): "
                               f"{(res.stdout + res.stderr).strip()[-300:]}")
        counts = Counter(status.values())
        survivors = sorted(n for n, s in status.items() if s not in KILLED)
        survivor_diffs = diffs(repo, survivors, target.files) if survivors else {}
    killed = sum(counts[s] for s in KILLED)
    return {"module": target.name, "what": target.what, "files": list(target.files), "tests": list(target.tests),
            "mutants_made": made, "mutants": len(status), "killed": killed, "counts": dict(sorted(counts.items())),
            "score": round(killed / len(status), 4),
            "survivors": [{"name": n, "status": status[n],
                           "diff": re.sub(r"^(---|\+\+\+) .*\n", "", survivor_diffs[n], flags=re.M)}
                          for n in survivors],
            "seconds": round(time.perf_counter() - t0, 1)}


FLOOR_TEST = "tests/test_claims.py::test_the_floor_comes_from_the_same_chain_capped_by_f_and_only_for_task_trained_points"
# Survivors of a recorded run that a test written after it kills: the test, checked by applying the mutant's
# diff to a copy of the tree and running that test file (not a new mutmut run).
KILLED_AFTER_RUN = {
    "tasknet_edge.codec.message.x_decode__mutmut_27":
        "tests/test_message.py::test_scalar_bytes_round_half_to_even_and_saturate_as_training_does (float32)",
    "tasknet_edge.codec.schemes.x_get_scheme__mutmut_3": "tests/test_schemes.py::test_the_schemes_and_their_flags",
    "tasknet_edge.codec.schemes.x_get_scheme__mutmut_9": "tests/test_schemes.py::test_the_schemes_and_their_flags",
    **dict.fromkeys((f"tasknet_edge.train.sweep.x__run__mutmut_{n}" for n in (12, 23, 34, 36, 39, 42)), FLOOR_TEST),
    "tasknet_edge.link.frame.x__checked_head__mutmut_72": "tests/test_frame.py::test_refusals_say_what_is_wrong",
    **dict.fromkeys(("tasknet_edge.link.frame.x__checked_head__mutmut_1", "tasknet_edge.link.frame.x_encode__mutmut_10",
                     "tasknet_edge.link.frame.x_read_plan__mutmut_35"),
                    "tests/test_frame.py::test_the_bounds_themselves_are_inside_codec_zero_the_largest_frame_and_a_short_"
                    "message_named"),
    **dict.fromkeys(("tasknet_edge.check.judge.x\u01c1Judge\u01c1is_output_edge__mutmut_9",
                     "tasknet_edge.check.judge.x\u01c1Judge\u01c1is_output_edge__mutmut_14",
                     "tasknet_edge.check.judge.x\u01c1Judge\u01c1is_output_edge__mutmut_17",
                     "tasknet_edge.check.partition.x_partition__mutmut_51"),
                    "tests/test_edgetpu_check.py::test_only_a_dequantize_into_an_unread_model_output_is_an_edge"),
    "tasknet_edge.export.edgetpu_check.x__partition__mutmut_10":
        "tests/test_edgetpu_check.py::test_an_op_with_no_outputs_names_no_output_tensor",
    **dict.fromkeys((f"tasknet_edge.export.edgetpu_check.x__partition__mutmut_{n}" for n in (23, 25, 27)),
                    "tests/test_edgetpu_check.py::test_an_op_that_does_not_read_a_cpu_output_still_maps"),
}


# Runs recorded before the sub-packages name their mutants by the flat module paths of then
MOVED = (("tasknet_edge.message.", "tasknet_edge.codec.message."), ("tasknet_edge.schemes.", "tasknet_edge.codec.schemes."),
         ("tasknet_edge.sweep.", "tasknet_edge.train.sweep."))


def _lookup(table: dict[str, str], name: str) -> str | None:
    """``table``'s entry for mutant ``name``, also under the module path it has moved to."""
    moved = next((new + name[len(old):] for old, new in MOVED if name.startswith(old)), name)
    return table.get(name) or table.get(moved)


def annotate(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with each survivor's equivalence argument (``EQUIVALENT``) or the test written since that kills
    it (``KILLED_AFTER_RUN``), and the score without the equivalent ones."""
    for s in row["survivors"]:
        s["equivalent"] = _lookup(EQUIVALENT, s["name"])
        s["killed_after_run_by"] = _lookup(KILLED_AFTER_RUN, s["name"])
    row["equivalent"] = sum(1 for s in row["survivors"] if s["equivalent"])
    row["score_without_equivalent"] = round(row["killed"] / max(1, row["mutants"] - row["equivalent"]), 4)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=[t.name for t in TARGETS], help="these modules only")
    ap.add_argument("--label", default="after", help="record the scores under this label (before, after, ...)")
    ap.add_argument("--tests-rev", help="take tests/ from this git revision (e.g. the suite before a change)")
    ap.add_argument("--jobs", type=int, default=1, help="mutants tested at once (default 1: CPU is shared)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per mutmut run")
    ap.add_argument("--sample", type=int, help="test at most this many mutants a module, evenly spaced")
    ap.add_argument("--out", type=Path, default=OUT, help="the JSON record (merged by label and module)")
    ap.add_argument("--log", type=Path, default=Path(tempfile.gettempdir()) / "tasknet-mutation.log")
    args = ap.parse_args(argv)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    runs = json.loads(args.out.read_text()).get("runs", {}) if args.out.is_file() else {}
    with open(args.log, "a") as log:
        for target in (t for t in TARGETS if not args.only or t.name in args.only):
            row = run_target(target, tests_rev=args.tests_rev, jobs=args.jobs, timeout_s=args.timeout,
                             sample=args.sample, log=log)
            row.update({"code_commit": commit, "tests_rev": args.tests_rev or commit,
                        "load_avg_1m": round(os.getloadavg()[0], 2),
                        "measured": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            runs.setdefault(args.label, {})[target.name] = row
            print(f"{args.label:8s} {target.name:20s} score {row['score']:.3f} ({row['killed']}/{row['mutants']}), "
                  f"{len(row['survivors'])} surviving, {row['seconds']:.0f} s", flush=True)
            write_record(args.out, runs)
    return 0


def write_record(out: Path, runs: dict[str, dict[str, Any]]) -> Path:
    """The figures record (README table rows: each module's score under each label) with every run's details."""
    from tasknet_edge.bench.figures import record

    rows = []
    for target in TARGETS:
        got = [(label, annotate(r[target.name])) for label, r in runs.items() if target.name in r]
        if got:
            scores = ", ".join(f"{label} {r['score']:.2f} ({r['killed']}/{r['mutants']}"
                               + (f", {r['equivalent']} equivalent" if r["equivalent"] else "")
                               + (f"; {r['partial']})" if r.get("partial") else ")") for label, r in got)
            made = next((r["mutants_made"] for _, r in got if r.get("mutants_made")), "?")
            rows.append((f"mutation score, {target.what}", f"{scores} of {made} mutants made"))
    return record(out.stem, "python -m tasknet_edge.benchmarks.mutation --sample 40", rows, out_dir=out.parent,
                  extra={"score": "killed (a test failed or hung) / mutants tested; no test reaching one: survived",
                         "runs": runs})


if __name__ == "__main__":
    sys.exit(main())
