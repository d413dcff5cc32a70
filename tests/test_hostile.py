"""Hostile inputs and damaged artifacts, generated here: every one ends in exit code 2 and one line on
stderr naming the file (or value) and the problem, with no traceback and nothing new or changed on disk;
a damaged artifact is refused before it is used.  Full and read-only disks use small tmpfs mounts
(skipped, with the reason, where mounting is not allowed).

Files that must stay data (recipes, ``.pt2`` programs, images, robot inputs) are probed too: a payload
that ran leaves a marker file, and the probes that could hang or allocate without bound run in a subprocess
with a time and memory limit.

``python tests/test_hostile.py`` runs the same probes outside pytest and prints the counts (code executions,
tracebacks, hangs, silent uses; then per kind of probe: other exit codes, multi-line errors, partial writes)
as JSON.
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import itertools
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from tasknet_edge.cli.main import main

RUN = "tasknet_z2_lam0.01"
_COPIES = itertools.count()  # unique names for the copies and outputs of each probe
TRAIN = ["--epochs", "1", "--limit", "300", "--test-limit", "50", "--no-progress", "--jobs", "1"]  # the fixture sweep's options


# --- what a probe observes ------------------------------------------------------------------------------------

def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every path under ``roots`` with its size and modification time: 'nothing new on disk' is equality."""
    out: dict[str, tuple] = {}
    for root in roots:
        if not root.exists():
            continue
        for dirpath, dirnames, filenames in os.walk(root):
            for n in dirnames + filenames:
                p = Path(dirpath) / n
                st = p.lstat()
                out[str(p)] = (p.is_dir(), st.st_size if not p.is_dir() else 0, st.st_mtime_ns if not p.is_dir() else 0)
        out[str(root)] = (True, 0, 0)
    return out


@dataclass
class Outcome:
    exit_code: int
    error_lines: list[str]
    traceback: str | None
    changed: list[str] = field(default_factory=list)

    def problems(self, needles: tuple[str, ...]) -> list[str]:
        """Why this outcome breaks the promise (empty: it keeps it)."""
        bad = []
        if self.traceback:
            bad.append(f"traceback: {self.traceback}")
        if self.exit_code != 2:
            bad.append(f"exit code {self.exit_code}")
        if len(self.error_lines) != 1:
            bad.append(f"{len(self.error_lines)} error lines: {self.error_lines}")
        text = " ".join(self.error_lines)
        bad += [f"{n!r} not in {text!r}" for n in needles if n not in text]
        if self.changed:
            bad.append(f"partial write: {self.changed[:5]}")
        return bad


def invoke(args: list[str], watch: list[Path], env: dict[str, str] | None = None) -> Outcome:
    before = snapshot(*watch)
    res = CliRunner().invoke(main, [str(a) for a in args], env=env, catch_exceptions=True)
    tb = None
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        tb = f"{type(res.exception).__name__}: {res.exception}"
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]  # a refusal is exactly one line, nothing else
    after = snapshot(*watch)
    changed = sorted(set(before.items()) ^ set(after.items()))
    return Outcome(res.exit_code, err, tb, sorted({p for p, _ in changed}))


# --- generated inputs -----------------------------------------------------------------------------------------

def write_idx(path: Path, arr: np.ndarray, gz: bool = False) -> Path:
    code = {np.uint8: 0x08}[arr.dtype.type]
    data = bytes([0, 0, code, arr.ndim]) + struct.pack(f">{arr.ndim}I", *arr.shape) + arr.tobytes()
    path = path.with_name(path.name + ".gz") if gz else path
    path.write_bytes(gzip.compress(data) if gz else data)
    return path


def idx_dir(root: Path, name: str, n_train: int = 40, n_test: int = 10, labels_max: int = 9,
            damage: Callable[[Path], None] | None = None) -> Path:
    """An MNIST-format directory; ``damage`` spoils its training images file (written gzipped)."""
    d = root / name
    d.mkdir(parents=True)
    rng = np.random.default_rng(0)
    img = write_idx(d / "train-images-idx3-ubyte", rng.integers(0, 255, (n_train, 28, 28), dtype=np.uint8),
                    gz=damage is not None)
    write_idx(d / "train-labels-idx1-ubyte", rng.integers(0, labels_max + 1, n_train, dtype=np.uint8))
    write_idx(d / "t10k-images-idx3-ubyte", rng.integers(0, 255, (n_test, 28, 28), dtype=np.uint8))
    write_idx(d / "t10k-labels-idx1-ubyte", rng.integers(0, labels_max + 1, n_test, dtype=np.uint8))
    if damage is not None:
        damage(img)
    return d


def flip_deflate(p: Path) -> None:
    b = bytearray(p.read_bytes())
    for i in range(20, min(len(b) - 8, 60)):
        b[i] ^= 0x5A
    p.write_bytes(bytes(b))


def truncate_half(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: max(1, p.stat().st_size // 2)])


def flip_zip_member(p: Path, n: int = 64) -> None:
    """Flip ``n`` bytes inside the largest stored tensor of a torch zip: the zip still opens."""
    import zipfile

    with zipfile.ZipFile(p) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)
    b = bytearray(p.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 64
    for i in range(start, start + n):
        b[i] ^= 0x7F
    p.write_bytes(bytes(b))


def set_json(path: Path, change: Callable[[object], object] | str) -> None:
    if isinstance(change, str):
        path.write_text(change)
        return
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


def edit(key: str, value: object, sub: str | None = None) -> Callable[[object], object]:
    def f(obj):
        target = obj[sub] if sub else obj
        if value is KeyError:
            target.pop(key)
        else:
            target[key] = value
        return obj
    return f


# --- the world the probes run in ------------------------------------------------------------------------------

@dataclass
class World:
    root: Path
    home: Path
    sweep: Path

    def copy_sweep(self, name: str) -> Path:
        dst = self.root / "copies" / name
        shutil.copytree(self.sweep, dst)
        return dst

    def copy_home(self, name: str) -> Path:
        dst = self.root / "homes" / name
        shutil.copytree(self.home, dst)
        return dst


def make_world(root: Path, home: Path) -> World:
    """A trained one-point sweep (seconds) beside the task-model home."""
    sweep = root / "sweep"
    res = CliRunner().invoke(main, ["train", "mnist", "--z", "2", *TRAIN, "--out", str(sweep)],
                             env={"TASKNET_HOME": str(home)}, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return World(root, home, sweep)


def untrained_home(home: Path) -> Path:
    """A TASKNET_HOME holding an untrained MNIST task net, recorded as ``pretrain`` records one: the probes
    need a stored model, not an accurate one, and evaluating a trained one on 20,000 images costs ~20 s."""
    import torch

    from tasknet_edge.models.store import model_dir
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import save_checkpoint, sha256_file, state_dict_sha256, write_json

    torch.manual_seed(0)
    recipe = get_recipe("mnist")
    model = recipe.build_task_model().eval()
    d = model_dir(recipe, recipe.load_data().sha256, home)
    d.mkdir(parents=True)
    save_checkpoint(d / "task_model.pt", {"state_dict": model.state_dict()})
    sha = sha256_file(d / "task_model.pt")
    write_json(d / "task_model.json", {"recipe": "mnist", "test_accuracy": 0.1, "valid_accuracy": 0.1,
                                       "limit": 1, "weights": "task_model.pt", "file_sha256": sha,
                                       "state_sha256": state_dict_sha256(model)})
    return home


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    root = tmp_path_factory.mktemp("hostile")
    return make_world(root, untrained_home(root.parent / f"{root.name}-home"))


# --- the probes -----------------------------------------------------------------------------------------------

@dataclass
class Probe:
    """A command and what its error line must name; ``setup`` builds damaged inputs and returns
    (args, extra paths to watch, TASKNET_HOME or None)."""

    id: str
    setup: Callable[[World], tuple[list[str], list[Path], Path | None]]
    needles: tuple[str, ...]


def values(cmd: list[str], needles: tuple[str, ...]) -> Callable[[World], tuple]:
    """Bad values on the command line: the --out (a new directory) must not appear."""
    def setup(w: World):
        out = w.root / f"never-{next(_COPIES)}"  # one per probe: a probe that wrote cannot spoil the next
        return [*cmd, "--out", str(out)] if cmd[0] in ("train", "bench") else cmd, [w.root], None
    return setup


def _train(*extra: str) -> list[str]:
    return ["train", "mnist", "--z", "2", *TRAIN, *extra]


VALUE_PROBES = [
    ("seed-huge", _train("--seed", str(2**70)), ("seed", "0..4294967295")),
    ("seed-negative", _train("--seed", "-1"), ("seed",)),
    ("epochs-absurd", _train("--epochs", "1000000000"), ("epochs", "1..1000")),
    ("epochs-zero", _train("--epochs", "0"), ("epochs",)),
    ("baseline-epochs-zero", _train("--baseline-epochs", "0"), ("baseline epochs",)),
    ("test-limit-zero", _train("--test-limit", "0"), ("test limit", ">= 1")),
    ("test-limit-minus-one", _train("--test-limit", "-1"), ("test limit", ">= 1")),
    ("limit-zero", _train("--limit", "0"), ("limit", ">= 1")),
    ("batch-zero", _train("--batch-size", "0"), ("batch size",)),
    ("batch-huge", _train("--batch-size", str(10**9)), ("batch size",)),
    ("lr-nan", _train("--lr", "nan"), ("learning rate",)),
    ("lr-inf", _train("--lr", "inf"), ("learning rate",)),
    ("lr-negative", _train("--lr", "-1"), ("learning rate",)),
    ("temperature-nan", _train("--temperature", "nan"), ("temperature",)),
    ("restarts-absurd", _train("--max-restarts", "99"), ("max restarts",)),
    ("restarts-negative", _train("--max-restarts", "-1"), ("max restarts",)),
    ("warmup-negative", _train("--warmup-steps", "-1"), ("warm-up",)),
    ("z-above-input", ["train", "mnist", "--z", "785", *TRAIN], ("Z = 785", "784")),
    ("z-list-above-input", ["train", "mnist", "--z", "2,3,785", *TRAIN], ("Z = 785",)),
    ("z-empty", ["train", "mnist", "--z", "", *TRAIN], ("Z list is empty",)),
    ("z-comma", ["train", "mnist", "--z", ",", *TRAIN], ("Z list",)),
    ("z-huge-list", ["train", "mnist", "--z", ",".join(map(str, range(1, 20001))), *TRAIN], ("at most",)),
    ("z-float", ["train", "mnist", "--z", "1e3", *TRAIN], ("integers",)),
    ("scheme-comma", ["train", "mnist", "--scheme", ",", *TRAIN], ("scheme list",)),
    ("scheme-empty", ["train", "mnist", "--scheme", "", *TRAIN], ("scheme list",)),
    ("lam-nan", ["train", "mnist", "--z", "2", "--lam", "nan", *TRAIN], ("lambda",)),
    ("lam-inf", ["train", "mnist", "--z", "2", "--lam", "inf", *TRAIN], ("lambda",)),
    ("jobs-zero", _train("--jobs", "0"), ("jobs",)),
    ("linear-z-above-n", ["train", "linear", "--scheme", "tasknet", "--z", "7"], ("z must be an integer in [1, 6]",)),
    ("linear-z-list", ["train", "linear", "--scheme", "tasknet", "--z", "2,7"], ("[1, 6]",)),
    ("linear-lam-huge", ["train", "linear", "--scheme", "tasknet", "--z", "2", "--lam", "1e308"], ("lam must be at most",)),
    ("linear-seed-huge", ["train", "linear", "--z", "2", "--seed", str(2**70)], ("seed",)),
    ("pretrain-seed-huge", ["pretrain", "mnist", "--seed", str(2**70)], ("seed",)),
    ("pretrain-epochs-absurd", ["pretrain", "mnist", "--epochs", str(10**9)], ("epochs",)),
    ("pretrain-epochs-zero", ["pretrain", "mnist", "--epochs", "0"], ("epochs",)),
    ("bench-budget-nan", ["bench", "split", "mnist", "--budget-mib", "nan"], ("--budget-mib",)),
    ("bench-budget-inf", ["bench", "split", "mnist", "--budget-mib", "inf"], ("--budget-mib",)),
    ("bench-budget-neg-inf", ["bench", "split", "mnist", "--budget-mib", "-inf"], ("--budget-mib",)),
    ("bench-budget-zero", ["bench", "split", "mnist", "--budget-mib", "0"], ("--budget-mib",)),
    ("bench-z-zero", ["bench", "split", "mnist", "--z", "0"], ("--z",)),
    ("bench-z-huge", ["bench", "split", "mnist", "--z", str(2**40)], ("--z",)),
    ("bench-repeats-zero", ["bench", "split", "mnist", "--repeats", "0"], ("--repeats",)),
    ("bench-link-words", ["bench", "split", "mnist", "--link", "fast"], ("link",)),
    ("bench-link-nan", ["bench", "split", "mnist", "--link", "nan Mbit/s"], ("link",)),
    ("bench-input-size", ["bench", "split", "mnist", "--input-size", "3"], ("--input-size",)),
    ("bench-cuts-comma", ["bench", "split", "mnist", "--cuts", ","], ("--cuts",)),
]

PROBES: list[Probe] = [Probe(i, values(c, n), n) for i, c, n in VALUE_PROBES]


def _export(run: Path, *extra: str) -> list[str]:
    return ["export", str(run), "--out", str(run.parent.parent / f"export-never-{next(_COPIES)}"), "--limit", "20",
            *extra]


def export_values(*extra: str) -> Callable[[World], tuple]:
    def setup(w: World):
        return _export(w.sweep / RUN, *extra), [w.root], None
    return setup


PROBES += [
    Probe("export-budget-nan", export_values("--budget-mib", "nan"), ("--budget-mib",)),
    Probe("export-budget-inf", export_values("--budget-mib", "inf"), ("--budget-mib",)),
    Probe("export-budget-zero", export_values("--budget-mib", "0"), ("--budget-mib",)),
    Probe("export-cpu-input-type", export_values("--target", "cpu", "--input-type", "uint8"), ("--input-type",)),
    Probe("export-not-a-run", lambda w: (_export(w.sweep), [w.root], None), ("not a trained run",)),
    Probe("export-missing", lambda w: (_export(w.root / "nope" / "run"), [w.root], None), ("does not exist",)),
    Probe("check-missing", lambda w: (["check", str(w.root / "nope.tflite")], [w.root], None), ("nope.tflite",)),
]


# Damaged IDX data: every command that reads it refuses it before writing (train: its --out; pretrain: the home).
IDX_DAMAGE = [
    ("idx-4-images", dict(n_train=4, n_test=4), ("at least 10 training images",)),
    ("idx-0-images", dict(n_train=0, n_test=0), ("at least 10 training images",)),
    ("idx-labels-out-of-range", dict(labels_max=12), ("class indices must be in 0..9", "labels")),
    ("idx-corrupt-deflate", dict(damage=flip_deflate), ("train-images-idx3-ubyte.gz", "damaged")),
    ("idx-truncated-gz", dict(damage=truncate_half), ("train-images-idx3-ubyte.gz", "damaged")),
]


def idx_probe(name: str, kw: dict, cmd: str) -> Callable[[World], tuple]:
    def setup(w: World):
        d = idx_dir(w.root / "idx" / cmd, name, **kw)
        if cmd == "train":
            return _train("--data-dir", str(d), "--targets", "labels", "--out", str(w.root / f"never-{next(_COPIES)}")), \
                [w.root], None
        home = w.root / "homes" / f"empty-{name}"
        home.mkdir(parents=True)
        return ["pretrain", "mnist", "--data-dir", str(d), "--epochs", "1"], [w.root], home
    return setup


PROBES += [Probe(f"{n}-{cmd}", idx_probe(n, kw, cmd), nd) for n, kw, nd in IDX_DAMAGE for cmd in ("train", "pretrain")]


def damaged_run(file: str, change: Callable[[Path], None], cmd: str) -> Callable[[World], tuple]:
    """A copy of the trained sweep with one file of its point damaged, then resumed / exported / benched."""
    def setup(w: World):
        sweep = w.copy_sweep(f"{cmd}-{file}-{next(_COPIES)}")
        change(sweep / RUN / file)
        if cmd == "resume":
            return ["train", "mnist", "--z", "2", *TRAIN, "--out", str(sweep)], [w.root], None
        if cmd == "export":
            return _export(sweep / RUN), [w.root], None
        return ["bench", "split", "mnist", "--codecs", str(sweep), "--repeats", "1", "--out",
                str(w.root / f"never-{next(_COPIES)}")], [w.root], None
    return setup


def _json(change) -> Callable[[Path], None]:
    return lambda p: set_json(p, change)


METRICS_DAMAGE = [
    ("list", _json("[]"), ("metrics.json", "JSON object")),
    ("truncated", lambda p: truncate_half(p), ("metrics.json", "not valid JSON")),
    ("accuracy-string", _json(edit("test_accuracy", "high")), ("metrics.json", "test_accuracy")),
    ("z-string", _json(edit("z", "two")), ("metrics.json", "'z'")),
    ("cut-number", _json(edit("cut", 3)), ("metrics.json", "'cut'")),
    ("sha-number", _json(edit("codec_sha256", 123)), ("metrics.json", "codec_sha256")),
]
METRICS_RESUME_ONLY = [
    ("no-recon", _json(edit("recon_loss", KeyError)), ("metrics.json", "recon_loss")),
    ("attempts-string", _json(edit("attempts", "x")), ("metrics.json", "attempts")),
    ("chosen-out-of-range", _json(edit("chosen_attempt", 99)), ("metrics.json", "chosen_attempt")),
]
MANIFEST_DAMAGE = [
    ("list", _json("[]"), ("manifest.json", "JSON object")),
    ("truncated", lambda p: truncate_half(p), ("manifest.json", "not valid JSON")),
    ("inputs-string", _json(edit("inputs", "x")), ("manifest.json", "inputs")),
]
MANIFEST_EXPORT_ONLY = [
    ("config-list", _json(edit("config", [])), ("manifest.json", "config")),
    ("recipe-number", _json(edit("recipe", 5, sub="config")), ("manifest.json", "recipe")),
    ("task-model-number", _json(edit("task_model", 7, sub="inputs")), ("manifest.json", "task_model")),
]
CODEC_DAMAGE = [
    ("flipped-64", flip_zip_member, ("codec.pt", "sha256")),
    ("truncated", truncate_half, ("codec.pt", "sha256")),
    ("garbage", lambda p: p.write_bytes(b"PK\x03\x04 not a checkpoint"), ("codec.pt", "sha256")),
]

PROBES += [Probe(f"metrics-{n}-{c}", damaged_run("metrics.json", f, c), nd) for n, f, nd in METRICS_DAMAGE
           for c in ("resume", "export", "bench")]
PROBES += [Probe(f"metrics-{n}-resume", damaged_run("metrics.json", f, "resume"), nd) for n, f, nd in METRICS_RESUME_ONLY]
PROBES += [Probe(f"manifest-{n}-{c}", damaged_run("manifest.json", f, c), nd) for n, f, nd in MANIFEST_DAMAGE
           for c in ("resume", "export")]
PROBES += [Probe(f"manifest-{n}-export", damaged_run("manifest.json", f, "export"), nd) for n, f, nd in MANIFEST_EXPORT_ONLY]
PROBES += [Probe(f"codec-{n}-export", damaged_run("codec.pt", f, "export"), nd) for n, f, nd in CODEC_DAMAGE]


def damaged_home(change: Callable[[Path], None], cmd: str) -> Callable[[World], tuple]:
    def setup(w: World):
        home = w.copy_home(f"{cmd}-{next(_COPIES)}")
        (record,) = (home / "models" / "mnist").glob("*/task_model.json")
        change(record)
        args = ["pretrain", "mnist"] if cmd == "pretrain" else _train("--out", str(w.root / f"never-{next(_COPIES)}"))
        return args, [w.root], home
    return setup


TASK_MODEL_DAMAGE = [
    ("list", _json("[]"), ("task_model.json", "JSON object")),
    ("truncated", truncate_half, ("task_model.json", "not valid JSON")),
    ("sha-number", _json(edit("file_sha256", 123)), ("task_model.json", "file_sha256")),
    ("accuracy-missing", _json(edit("test_accuracy", KeyError)), ("task_model.json", "test_accuracy")),
    ("weights-outside", _json(edit("weights", "../../../etc/passwd")), ("task_model.json", "weights")),
    ("sha-wrong", _json(edit("file_sha256", "0" * 64)), ("task_model.pt", "recorded hash")),
]
PROBES += [Probe(f"task-model-{n}-{c}", damaged_home(f, c), nd) for n, f, nd in TASK_MODEL_DAMAGE
           for c in ("train", "pretrain") if not (c == "pretrain" and n in ("weights-outside", "sha-wrong"))]


def run_probe(p: Probe, w: World) -> Outcome:
    args, watch, home = p.setup(w)
    return invoke(args, [*watch, home or w.home], env={"TASKNET_HOME": str(home or w.home)})


@pytest.mark.parametrize("probe", PROBES, ids=[p.id for p in PROBES])
def test_hostile_input_is_one_line_and_writes_nothing(world, probe):
    problems = run_probe(probe, world).problems(probe.needles)
    assert not problems, problems


# --- the one place that decides what is expected ---------------------------------------------------------------

def test_expected_failures_are_one_line_and_bugs_keep_their_traceback(monkeypatch):
    import errno
    import zlib

    from tasknet_edge import errors

    full = OSError(errno.ENOSPC, "No space left on device", "/x/codec.pt")
    assert errors.explain(full) == "file system error on '/x/codec.pt': No space left on device (ENOSPC)"
    assert "zlib.error" in errors.explain(zlib.error("invalid stored block lengths"))
    assert "linear algebra" in errors.explain(np.linalg.LinAlgError("Singular matrix"))
    assert errors.explain(AttributeError("'list' object has no attribute 'get'")) is None
    assert errors.explain(KeyError("x")) is None

    import tasknet_edge.recipes as recipes

    def bug(*_a, **_k):
        raise AttributeError("a genuine bug")

    monkeypatch.setattr(recipes, "get_recipe", bug)
    res = CliRunner().invoke(main, ["train", "mnist"], catch_exceptions=True)
    assert isinstance(res.exception, AttributeError) and res.exit_code == 1  # not turned into exit 2


# --- damaged artifacts on resume: never "finished" ------------------------------------------------------------

def test_resume_retrains_a_point_whose_codec_changed(world):
    """Only metrics.json used to mark a point finished; now a codec.pt that is not the one metrics.json
    hashed is trained again, and the new one is what the new metrics hash."""
    from tasknet_edge.store.artifacts import sha256_file

    sweep = world.copy_sweep("resume-flipped")
    flip_zip_member(sweep / RUN / "codec.pt")
    res = CliRunner().invoke(main, ["train", "mnist", "--z", "2", *TRAIN, "--out", str(sweep)],
                             env={"TASKNET_HOME": str(world.home)}, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "not finished after all" in res.output and "training it again" in res.output
    m = json.loads((sweep / RUN / "metrics.json").read_text())
    assert m["codec_sha256"] == sha256_file(sweep / RUN / "codec.pt")


def test_damaged_epoch_checkpoint_restarts_the_point(world):
    """last.pt is scratch: a damaged one costs its epochs, never the sweep."""
    sweep = world.copy_sweep("resume-last")
    (sweep / RUN / "metrics.json").unlink()
    (sweep / RUN / "last.pt").write_bytes(b"PK\x03\x04garbage")
    res = CliRunner().invoke(main, ["train", "mnist", "--z", "2", *TRAIN, "--out", str(sweep)],
                             env={"TASKNET_HOME": str(world.home)}, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "unusable" in res.output and (sweep / RUN / "metrics.json").is_file()


def test_truncated_terrain_cache_is_regenerated(tmp_path):
    """Its docstring promised it; a truncated .npz (BadZipFile) used to be a traceback."""
    from tasknet_edge.data.terrain import synthetic_arrays

    sizes = {"train": 2, "valid": 1, "test": 1}
    first = synthetic_arrays(size=32, sizes=sizes, cache=tmp_path)
    (cache,) = tmp_path.glob("*.npz")
    truncate_half(cache)
    again = synthetic_arrays(size=32, sizes=sizes, cache=tmp_path)
    assert all(np.array_equal(first[s][0], again[s][0]) for s in sizes)
    assert not list(tmp_path.glob(".*.tmp"))


def test_stale_scratch_of_dead_processes_is_removed(tmp_path):
    """A killed write leaves .<name>.<pid>-XXXX.tmp; the next write of that target removes it, but never
    the scratch of a live process."""
    from tasknet_edge.store.artifacts import atomic_dir, write_json

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    stale_dir = tmp_path / f".export_edgetpu.{dead}-abcd1234.tmp"
    stale_dir.mkdir()
    (stale_dir / "robot.tflite").write_bytes(b"x")
    stale_file = tmp_path / f".m.json.{dead}-zz.tmp"
    stale_file.write_text("{")
    live = tmp_path / f".m.json.{os.getpid()}-yy.tmp"
    live.write_text("{")
    with atomic_dir(tmp_path / "export_edgetpu") as stage:
        (stage / "a").write_text("1")
    write_json(tmp_path / "m.json", {})
    assert not stale_dir.exists() and not stale_file.exists() and live.exists()


# --- full and read-only disks ----------------------------------------------------------------------------------

@contextlib.contextmanager
def tmpfs(path: Path, size: str, readonly: bool = False) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root; full/read-only disk probes not run")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); full/read-only disk probes not run")
    try:
        if readonly:
            subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True)
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(path: Path, leave: int) -> None:
    """Fill the file system of ``path`` until ``leave`` bytes are free."""
    free = shutil.disk_usage(path).free
    with open(path / "filler", "wb") as f:
        f.write(b"\0" * max(0, free - leave))


def test_full_disk_under_out_is_one_line_and_keeps_earlier_results(world, tmp_path):
    """A sweep into a nearly full --out: the point's checkpoint cannot be written.  One line names the file
    and ENOSPC; the earlier point and results are untouched, and no scratch file is left."""
    with tmpfs(tmp_path / "full", "16m") as mnt:
        out = mnt / "sweep"
        shutil.copytree(world.sweep, out)
        fill(mnt, 64 * 1024)
        before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
        o = invoke(["train", "mnist", "--z", "1,2,4", *TRAIN, "--out", str(out)], [],
                   env={"TASKNET_HOME": str(world.home)})
        assert not o.problems(("No space left on device", "ENOSPC", str(out))), o
        assert all(p.read_bytes() == b for p, b in before.items())
        assert not [p for p in out.rglob("*.tmp")]


def test_read_only_out_and_home_refuse_before_work(world, tmp_path):
    """Read-only --out (train, bench split, export) and read-only TASKNET_HOME (pretrain) are refused before
    any training or conversion."""
    with tmpfs(tmp_path / "ro", "1m", readonly=True) as mnt:
        pass_through = []
        for args, env_home, needle in (
                (_train("--out", str(mnt / "sweep")), world.home, "not writable"),
                (["bench", "split", "mnist", "--out", str(mnt / "b"), "--repeats", "1"], world.home, "not writable"),
                (["export", str(world.sweep / RUN), "--out", str(mnt / "e")], world.home, "not writable"),
                (["pretrain", "mnist", "--force", "--epochs", "1", "--limit", "100"], mnt, "not writable")):
            o = invoke(args, [mnt], env={"TASKNET_HOME": str(env_home)})
            pass_through += o.problems((needle,))
        assert not pass_through, pass_through


def test_full_home_refuses_pretraining_before_it_trains(tmp_path):
    with tmpfs(tmp_path / "fullhome", "1m") as mnt:
        fill(mnt, 64 * 1024)
        o = invoke(["pretrain", "mnist", "--epochs", "1", "--limit", "100"], [mnt], env={"TASKNET_HOME": str(mnt)})
        assert not o.problems(("bytes free", str(mnt))), o


# --- counts outside pytest ------------------------------------------------------------------------------------

PROBE_SECONDS = 20  # the promise is about failing fast: a hostile value still running after this was accepted


def count(world_root: Path, home: Path) -> dict[str, object]:
    """Run every probe and count how each one broke the promise."""
    w = make_world(world_root, home)
    tally = {"probes": 0, "kept": 0, "tracebacks": 0, "accepted_silently": 0, "other_exit_codes": 0,
             "multi_or_no_line": 0, "missing_file_or_problem": 0, "partial_writes": 0}
    failed = {}
    def too_long(*_a) -> None:
        raise TimeoutError(f"still running after {PROBE_SECONDS} s: the value was accepted")

    signal.signal(signal.SIGALRM, too_long)
    for p in PROBES:
        signal.alarm(PROBE_SECONDS)  # an accepted absurd value (a billion epochs) would run for ever
        try:
            o = run_probe(p, w)
        finally:
            signal.alarm(0)
        tally["probes"] += 1
        probs = o.problems(p.needles)
        tally["kept"] += not probs
        accepted = o.exit_code == 0 or bool(o.traceback and o.traceback.startswith("TimeoutError"))
        tally["accepted_silently"] += accepted
        tally["tracebacks"] += bool(o.traceback) and not accepted
        tally["other_exit_codes"] += o.exit_code not in (0, 2) and not o.traceback
        tally["multi_or_no_line"] += len(o.error_lines) != 1 and not o.traceback
        tally["partial_writes"] += bool(o.changed)
        tally["missing_file_or_problem"] += any(" not in " in x for x in probs)
        if probs:
            failed[p.id] = probs[0][:200]
    files = count_files(world_root / "files", failed)
    totals = {"code_executions": files["code_executions"], "tracebacks": tally["tracebacks"] + files["tracebacks"],
              "hangs": files["hangs"], "silent_uses": tally["accepted_silently"] + files["silent_uses"]}
    return {**totals, "values_and_artifacts": tally, "files": files, "failed": failed}



# --- files that must stay data: recipes, programs, images, robot inputs ----------------------------------------
#
# Each probe builds its files in a fresh folder and runs one command.  A payload, if it ran, creates the file
# PWNED there (a code execution); a probe that could hang or allocate without bound runs in a subprocess with a
# time and memory limit.  A refusal must be one stderr line, exit 2, nothing new on disk; an "ok" probe must
# exit 0 having run nothing it should not.

MARKER = "PWNED"
FILE_PROBE_SECONDS = 60  # a subprocess imports torch on a loaded machine; a hang is still a hang
SUBPROCESS_MEMORY = 6 << 30  # input_shape = [3, 60000, 60000] used to try 43 GB
NET = """from torch import nn


def build(num_classes=2):
    return nn.Sequential(nn.Flatten(), nn.Linear(144, num_classes))
"""

TUPLE_NET = NET + """

class Pair(nn.Module):
    def forward(self, x):
        return x.flatten(1)[:, :2], x
"""
TUPLE_NET = TUPLE_NET.replace("return nn.Sequential(nn.Flatten(), nn.Linear(144, num_classes))", "return Pair()")
NAN_NET = NET.replace("nn.Linear(144, num_classes))", "nn.Linear(144, num_classes), Nan())") + """

class Nan(nn.Module):
    def forward(self, x):
        return x * float("nan")
"""


class Payload:
    """Unpickling this creates ``path``: the proof that a loader ran code from a file."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def png(path: Path, width: int, height: int) -> Path:
    """A grey PNG whose header claims ``width`` x ``height`` (only its first rows are stored: a decoder that
    trusts the header allocates it all)."""
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    rows = zlib.compress(b"\0" * (width + 1) * 4)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path


def toy_arrays(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.random((n, 1, 12, 12), dtype=np.float32), (np.arange(n) % 2).astype(np.int64)


def image_classes(root: Path, n: int = 12, mode: str = "L") -> Path:
    from PIL import Image

    x, y = toy_arrays(2 * n)
    for i in range(2 * n):
        d = root / f"c{y[i]}"
        d.mkdir(parents=True, exist_ok=True)
        Image.fromarray((x[i, 0] * 255).astype(np.uint8)).convert(mode).save(d / f"{i}.png")
    return root


def recipe_file(d: Path, model: str = 'build = "net.py:build"', data: str | None = None, extra: str = "",
                net: str = NET, cuts: str = "[]") -> Path:
    """A small valid recipe in ``d`` (npz data, a linear net beside it), changed by the arguments."""
    d.mkdir(parents=True, exist_ok=True)
    (d / "net.py").write_text(net)
    np.savez(d / "toy.npz", *(), **dict(zip("xy", toy_arrays(), strict=True)))
    data = data or 'format = "npz"\npath = "toy.npz"\ninput_shape = [1, 12, 12]'
    r = d / "r.toml"
    r.write_text(f'[recipe]\nname = "probe"\nnum_classes = 2\n\n[model]\n{model}\ncuts = {cuts}\n\n[data]\n{data}\n'
                 f'\n{extra}\n')
    return r


@functools.cache
def plain_program(root: str) -> Path:
    """A torch.export program of a small CNN with a dynamic batch, as the README says to save one."""
    import torch

    m = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.Flatten(), torch.nn.Linear(200, 2)).eval()
    x = torch.zeros(2, 1, 12, 12)
    path = Path(root) / "net.pt2"
    torch.export.save(torch.export.export(m, (x,), dynamic_shapes=({0: torch.export.Dim("batch")},)), str(path))
    return path


def rewrite_zip(src: Path, dst: Path, change: Callable[[str, bytes], bytes]) -> Path:
    import zipfile

    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for info in zi.infolist():
            zo.writestr(info, change(info.filename, zi.read(info.filename)))
    return dst


def pickled_weight(marker: Path) -> Callable[[str, bytes], bytes]:
    """The first weight marked use_pickle and replaced by a pickle payload (torch.export.load unpickles it)."""
    import io

    import torch

    def change(name: str, data: bytes) -> bytes:
        if name.endswith("_weights_config.json"):
            cfg = json.loads(data)
            first = next(iter(cfg["config"].values()))
            first["use_pickle"] = True
            return json.dumps(cfg).encode()
        if name.endswith("data/weights/weight_0"):
            buf = io.BytesIO()
            torch.save(Payload(str(marker)), buf)
            return buf.getvalue()
        return data
    return change


def model_json(edit_model: Callable[[dict], None]) -> Callable[[str, bytes], bytes]:
    def change(name: str, data: bytes) -> bytes:
        if name.endswith("models/model.json"):
            d = json.loads(data)
            edit_model(d)
            return json.dumps(d).encode()
        return data
    return change


def guard_code(marker: Path) -> Callable[[str, bytes], bytes]:
    """Guard code ep.module() exec()s."""
    return model_json(lambda d: d.__setitem__("guards_code", [f"open({str(marker)!r}, 'w') is not None"]))


def shape_expression(marker: Path) -> Callable[[str, bytes], bytes]:
    """A symbolic-shape expression torch.export.load hands to sympy.sympify (eval)."""
    evil = (f"Max.__new__.__globals__['__builtins__']['open']({str(marker)!r}, 'w') and "
            f"Symbol('s0', positive=True, integer=True)")

    def edit_model(d: dict) -> None:
        def walk(o):
            if isinstance(o, dict):
                for k, v in o.items():
                    if k == "expr_str":
                        o[k] = evil
                    else:
                        walk(v)
            elif isinstance(o, list):
                for v in o:
                    walk(v)
        walk(d)
    return model_json(edit_model)


def program_recipe(d: Path, change: Callable[[Path], Callable[[str, bytes], bytes]]) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    rewrite_zip(plain_program(str(d.parent)), d / "net.pt2", change(d / MARKER))
    return recipe_file(d, model='program = "net.pt2"')


def fifo(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(path)
    return path


def outside_module(d: Path) -> Path:
    """A module outside the recipe's folder that would create the marker when imported."""
    out = d.parent / f"{d.name}-outside"
    out.mkdir(parents=True, exist_ok=True)
    (out / "evil.py").write_text(f"open({str(d / MARKER)!r}, 'w').close()\n{NET}")
    return out / "evil.py"


def _symlinked(d: Path) -> str:
    d.mkdir(parents=True, exist_ok=True)
    (d / "link.py").symlink_to(outside_module(d))
    return 'build = "link.py:build"'


def _torch_load_payload(d: Path) -> str:
    import torch

    d.mkdir(parents=True, exist_ok=True)
    torch.save(Payload(str(d / MARKER)), d / "evil.pkl")
    return f'build = "torch:load"\nargs = {{ f = "{d / "evil.pkl"}", weights_only = false }}'


def _npz(d: Path, x: np.ndarray) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    np.savez(d / "x.npz", x=x)
    return d / "x.npz"


# Under pytest, the run's tiny export (the tiny_export fixture); outside it, one cache beside the probes' folders
TINY_EXPORT: dict[str, Path] = {}


def _tiny_export(d: Path, edit: bool = True) -> Path:
    """A copy of the tiny export; ``edit``: its export.json claims another accuracy (its manifest hash no
    longer fits)."""
    from tasknet_edge.train.samples import cached_tiny_export

    src = TINY_EXPORT.get("out_dir") or cached_tiny_export(d.parent / "tiny-export-cache")["out_dir"]
    dst = d / "export"
    shutil.copytree(src, dst)
    if not edit:
        return dst
    rep = json.loads((dst / "export.json").read_text())
    rep["int8_test_accuracy"] = 0.999
    (dst / "export.json").write_text(json.dumps(rep))
    return dst


def _ok_inputs(d: Path) -> Path:
    return _npz(d, np.zeros((4, 1, 28, 28), np.float32))


@dataclass
class FileProbe:
    """``setup(folder)`` builds the files and returns the command; ``expect`` "refused" (one line, exit 2,
    nothing written) or "ok" (exit 0); ``isolate``: a subprocess with time and memory limits."""

    id: str
    setup: Callable[[Path], list[str]]
    needles: tuple[str, ...] = ()
    expect: str = "refused"
    isolate: bool = False
    export: bool = False  # its setup copies the tiny export


def show(r: Path) -> list[str]:
    return ["recipes", "show", str(r)]


def pre(r: Path) -> list[str]:
    return ["pretrain", str(r)]


def train(r: Path) -> list[str]:
    return ["train", str(r), "--z", "2", "--epochs", "1", "--no-progress", "--out", str(r.parent / "sweep")]


def bad(model: str = 'build = "net.py:build"', data: str | None = None, extra: str = "", net: str = NET,
        cmd: Callable[[Path], list[str]] = pre) -> Callable[[Path], list[str]]:
    return lambda d: cmd(recipe_file(d, model, data, extra, net))


FILE_PROBES = [
    # what a config may run (finding 1)
    # cuts = "auto": reading the recipe used to build the network to find them
    FileProbe("build-reexported-command", lambda d: show(recipe_file(
        d, f'build = "sympy.utilities.autowrap:check_output"\nargs = {{ args = ["touch", "{d / MARKER}"] }}',
        cuts='"auto"')), ("not allowed", "module:function")),
    FileProbe("build-torch-load-pickle", lambda d: show(recipe_file(d, _torch_load_payload(d), cuts='"auto"')),
              ("not allowed",)),
    FileProbe("build-absolute-path-outside", lambda d: show(recipe_file(
        d, f'build = "{outside_module(d)}:build"')), ("outside the config's folder",)),
    FileProbe("build-dotdot-outside", lambda d: show(recipe_file(
        d, f'build = "../{outside_module(d).parent.name}/evil.py:build"')), ("outside the config's folder",)),
    FileProbe("build-symlink-outside", lambda d: show(recipe_file(d, _symlinked(d))), ("outside the config's folder",)),
    FileProbe("generator-reexported-command", lambda d: pre(recipe_file(
        d, data=f'format = "npz"\ninput_shape = [1, 12, 12]\ngenerator = "sympy.utilities.autowrap:check_output"\n'
                f'generator_args = {{ args = ["touch", "{d / MARKER}"] }}')), ("not allowed", "[data] generator")),
    FileProbe("generator-builtin-replaces-a-folder", lambda d: pre(recipe_file(
        d, data=f'format = "npz"\ninput_shape = [1, 12, 12]\ngenerator = "tasknet_edge.data.sensors:simulate"\n'
                f'generator_args = {{ out_dir = "{_write(d / "victim" / "keep.txt", "mine").parent}" }}')),
        ("takes no argument 'out_dir'",)),
    FileProbe("show-imports-nothing", lambda d: show(recipe_file(
        d, net=f"open({str(d / MARKER)!r}, 'w').close()\n{NET}")), expect="ok"),
    # programs (finding 2)
    FileProbe("program-pickled-weight", lambda d: pre(program_recipe(d, pickled_weight)), ("use_pickle",)),
    FileProbe("program-guard-code", lambda d: pre(program_recipe(d, guard_code)), ("guard code",)),
    FileProbe("program-shape-expression", lambda d: pre(program_recipe(d, shape_expression)), ("shape expression",)),
    # resource bounds and tracebacks (finding 7)
    # refused by the TOML reader's recursion limit ("nests ... too deeply"), or, where an imported library
    # raised that limit (onnx2tf sets it to 2**31 - 1), by the depth check after reading ("nested more than")
    FileProbe("toml-100k-deep", lambda d: show(_write(d / "r.toml", "x = " + "[" * 100_000 + "]" * 100_000)),
              ("nest",)),
    FileProbe("input-shape-43GB", bad(data='format = "npz"\npath = "toy.npz"\ninput_shape = [3, 60000, 60000]',
                                      cmd=show), ("input_shape", "64 MiB"), isolate=True),
    FileProbe("input-shape-2d-images", lambda d: pre(recipe_file(
        d, data=f'format = "image-folder"\npath = "{image_classes(d / "imgs")}"\ninput_shape = [12, 12]')),
        ("input_shape", "[C, H, W]")),
    FileProbe("num-classes-negative", lambda d: show(_write(d / "r.toml", recipe_file(d).read_text().replace(
        "num_classes = 2", "num_classes = -1"))), ("[recipe] num_classes",)),
    FileProbe("pretrain-batch-zero", bad(extra="[pretrain]\nbatch_size = 0"), ("[pretrain] batch_size",)),
    FileProbe("pretrain-epochs-negative", bad(extra="[pretrain]\nepochs = -5"), ("[pretrain] epochs",)),
    FileProbe("pretrain-lr-zero", bad(extra="[pretrain]\nlr = 0"), ("[pretrain] lr",)),
    FileProbe("codec-channels-string", bad(extra='[codec]\nchannels = ["x"]', cmd=train), ("[codec] channels",)),
    FileProbe("codec-channels-empty", bad(extra="[codec]\nchannels = []", cmd=train), ("[codec] channels",)),
    FileProbe("codec-depth-1e6", bad(extra="[codec]\ndepth = 1000000", cmd=train), ("[codec] depth", "4")),
    FileProbe("sweep-z-string", bad(extra='[sweep]\nz = ["a"]', cmd=train), ("[sweep] z",)),
    FileProbe("args-datetime", bad('build = "net.py:build"\nargs = { num_classes = 1979-05-27T07:32:00Z }'),
              ("[model] args", "datetime")),
    FileProbe("model-returns-tuple", bad(net=TUPLE_NET), ("tuple",)),
    FileProbe("module-sys-exit-5", bad(net="import sys\nsys.exit(5)\n"), ("sys.exit(5)",)),
    FileProbe("image-20000x20000", lambda d: pre(recipe_file(d, data=_one_image_folder(d, 20000, 20000))),
              ("too large",)),
    FileProbe("image-fifo", lambda d: pre(recipe_file(d, data=_one_image_folder(d, 12, 12, fifo_name="x.png"))),
              ("FIFO",), isolate=True),
    FileProbe("recipe-file-fifo", lambda d: show(fifo(d / "r.toml")), ("not a regular file",), isolate=True),
    FileProbe("appledouble-skipped", lambda d: pre(recipe_file(d, data=_one_image_folder(d, 12, 12, apple=True))),
              ("skipped 1 hidden",), expect="ok"),
    # data checks (finding 6)
    FileProbe("normalize-std-zero", bad(data='format = "npz"\npath = "toy.npz"\ninput_shape = [1, 12, 12]\n'
                                             'normalize = { mean = [0.5], std = [0.0] }'), ("std",)),
    FileProbe("net-outputs-nan", bad(net=NAN_NET), ("NaN",)),
    FileProbe("robot-data-nan", lambda d: ["robot", str(d / "no-export"), "--data", str(_npz(
        d, np.full((4, 1, 28, 28), np.nan, np.float32)))], ("NaN",)),
    FileProbe("robot-data-0-255-floats", lambda d: ["robot", str(_tiny_export(d, edit=False)), "--data", str(_npz(
        d, np.full((4, 1, 28, 28), 200.0, np.float32))), "--timeout", "2"], ("covers [0, 1]",), export=True),
    FileProbe("robot-data-bomb", lambda d: ["robot", str(d / "no-export"), "--data", str(
        png(_mkdir(d / "imgs") / "x.png", 20000, 20000).parent)], ("too large",)),
    FileProbe("robot-data-npz-claims-4TB", lambda d: ["robot", str(d / "no-export"), "--data", str(
        huge_npz(d / "x.npz"))], ("claims shape",), isolate=True),
    FileProbe("recipe-npz-claims-4TB", lambda d: pre(recipe_file(
        d, data=f'format = "npz"\npath = "{huge_npz(d / "big.npz")}"\ninput_shape = [1, 12, 12]')),
        ("claims shape",), isolate=True),
    FileProbe("robot-data-fifo", lambda d: ["robot", str(d / "no-export"), "--data", str(fifo(d / "x.npz"))],
              ("FIFO",), isolate=True),
    FileProbe("robot-export-json-edited", lambda d: ["robot", str(_tiny_export(d)), "--data", str(_ok_inputs(d)),
                                                     "--timeout", "2"], ("export.json", "SHA-256"), export=True),
    FileProbe("serve-export-json-edited", lambda d: ["serve", str(_tiny_export(d)), "--duration", "2", "--listen",
                                                     "tcp/127.0.0.1:7391"], ("export.json", "SHA-256"), export=True),
]


def huge_npz(path: Path) -> Path:
    """An .npz of a few bytes whose arrays' headers claim 10^12 floats (numpy allocated them before reading)."""
    import io
    import zipfile

    path.parent.mkdir(parents=True, exist_ok=True)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10**6, 10**6)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name in ("x.npy", "y.npy"):
            z.writestr(name, header.getvalue())
    return path


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _mkdir(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    return d


def _one_image_folder(d: Path, width: int, height: int, fifo_name: str | None = None, apple: bool = False) -> str:
    """An image folder of 12 x 12 images with one extra image of ``width`` x ``height`` (or a FIFO, or an
    AppleDouble file) in class c0: the [data] lines of a recipe reading it."""
    root = image_classes(d / "imgs")
    if fifo_name:
        fifo(root / "c0" / fifo_name)
    elif apple:
        (root / "c0" / "._0.png").write_bytes(b"\0\5\26\7\0\2\0\0Mac OS X        ")
    elif (width, height) != (12, 12):
        png(root / "c0" / "big.png", width, height)
    return f'format = "image-folder"\npath = "{root}"\ninput_shape = [1, 12, 12]'


@dataclass
class FileOutcome(Outcome):
    code_ran: bool = False
    hung: bool = False
    stderr: list[str] = field(default_factory=list)

    def file_problems(self, probe: FileProbe) -> list[str]:
        bad = ["a payload ran (PWNED exists)"] if self.code_ran else []
        bad += ["hung (killed after the time limit)"] if self.hung else []
        if probe.expect == "ok":
            bad += [f"exit code {self.exit_code}: {self.stderr[-3:]}"] if self.exit_code != 0 else []
            bad += [f"traceback: {self.traceback}"] if self.traceback else []
            text = " ".join(self.stderr)
            return bad + [f"{n!r} not in {text!r}" for n in probe.needles if n not in text]
        # exactly one stderr line, whatever it starts with
        self.error_lines = self.stderr
        return bad + self.problems(probe.needles)


def run_file_probe(p: FileProbe, folder: Path) -> FileOutcome:
    folder.mkdir(parents=True, exist_ok=True)
    home = folder / "home"
    args = p.setup(folder)
    before = snapshot(folder)
    env = {"TASKNET_HOME": str(home)}
    tb, hung = None, False
    if p.isolate:
        def limits() -> None:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, (SUBPROCESS_MEMORY, SUBPROCESS_MEMORY))
        try:
            r = subprocess.run([sys.executable, "-m", "tasknet_edge.cli.main", *map(str, args)], capture_output=True,
                               text=True, timeout=FILE_PROBE_SECONDS, env={**os.environ, **env}, preexec_fn=limits)
            code, err = r.returncode, r.stderr
        except subprocess.TimeoutExpired as e:
            code, err, hung = -9, (e.stderr or b"").decode(errors="replace") if isinstance(e.stderr, bytes) \
                else (e.stderr or ""), True
        if "Traceback" in err:
            tb = err.strip().splitlines()[-1]
    else:
        def too_long(*_a) -> None:
            raise TimeoutError(f"still running after {FILE_PROBE_SECONDS} s")

        old = signal.signal(signal.SIGALRM, too_long)
        signal.alarm(FILE_PROBE_SECONDS)
        try:
            res = CliRunner().invoke(main, [str(a) for a in args], env=env, catch_exceptions=True)
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        code, err = res.exit_code, res.stderr
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            hung = isinstance(res.exception, TimeoutError)
            tb = f"{type(res.exception).__name__}: {res.exception}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    marker = any(folder.rglob(MARKER))
    after = snapshot(folder)
    changed = sorted({q for q, _ in set(before.items()) ^ set(after.items())} - {str(folder / MARKER)})
    o = FileOutcome(code, lines, tb, changed if p.expect == "refused" else [], code_ran=marker, hung=hung,
                    stderr=lines)
    return o


@pytest.mark.parametrize("probe", FILE_PROBES, ids=[p.id for p in FILE_PROBES])
def test_files_stay_data(probe, tmp_path, request):
    """No payload runs, nothing hangs or traces back; a refusal is exactly one stderr line, exit 2, nothing
    written."""
    if probe.export:
        TINY_EXPORT["out_dir"] = request.getfixturevalue("tiny_export")["out_dir"]
    o = run_file_probe(probe, tmp_path / probe.id)
    problems = o.file_problems(probe)
    assert not problems, problems


# --- what the probes cannot see from the outside ----------------------------------------------------------------

def test_16bit_and_palette_images_are_converted_not_clipped(tmp_path):
    """A 16-bit PNG is scaled from 0..65535 (it was clipped: 99.5% of its pixels became 1.0) and a palette
    image goes through its palette (not its indices), in the recipe loader and in the robot's image folder."""
    from PIL import Image

    from tasknet_edge.data.user import load_image_folder
    from tasknet_edge.link.robot import load_inputs

    ramp = (np.arange(144).reshape(12, 12) * 455).astype(np.uint16)  # 0 .. 65065
    colours = np.zeros((12, 12, 3), np.uint8)
    colours[..., 0] = 200  # one red: palette index 0
    for c in ("c0", "c1"):
        (tmp_path / "sixteen" / c).mkdir(parents=True)
        (tmp_path / "palette" / c).mkdir(parents=True)
        for i in range(4):
            Image.fromarray(ramp).save(tmp_path / "sixteen" / c / f"{i}.png")
            Image.fromarray(colours).convert("P", palette=Image.ADAPTIVE).save(tmp_path / "palette" / c / f"{i}.png")
    split = {"valid": 0.25, "test": 0.25}
    parts, *_ = load_image_folder(tmp_path / "sixteen", (1, 12, 12), None, split)
    assert np.allclose(parts["train"].x[0, 0], ramp / 65535.0, atol=1e-6)
    parts, *_ = load_image_folder(tmp_path / "palette", (3, 12, 12), None, split)
    assert np.allclose(parts["train"].x[0, :, 0, 0], [200 / 255, 0, 0])
    x, _ = load_inputs(str(tmp_path / "sixteen"), "test", "unused", None)
    assert x.dtype == np.float32 and np.allclose(x[0], ramp / 65535.0, atol=1e-6)
    x, _ = load_inputs(str(tmp_path / "palette"), "test", "unused", None)
    assert x.dtype == np.uint8 and tuple(x[0, 0, 0]) == (200, 0, 0)


def test_image_size_is_checked_before_decoding(tmp_path, monkeypatch):
    """A 12000 x 12000 image in a 12 x 12 recipe was decoded (1.7 GB) before its size was refused."""
    from PIL import ImageFile

    from tasknet_edge.data.user import load_image_folder
    from tasknet_edge.errors import UserError

    root = image_classes(tmp_path / "imgs", n=3)
    png(root / "c1" / "big.png", 12000, 12000)

    load = ImageFile.ImageFile.load

    def no_decoding(self, *a, **k):
        if self.size == (12000, 12000):
            raise AssertionError("pixels decoded before the size was checked")
        return load(self, *a, **k)

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_decoding)
    with pytest.raises(UserError, match="12000x12000"):
        load_image_folder(root, (1, 12, 12), None, {})


def test_a_nan_loss_is_a_failure_and_json_never_holds_nan(tmp_path):
    """A NaN loss used to train on (and a NaN-output net wrote bare NaN into metrics.json)."""
    import torch

    from tasknet_edge.store.artifacts import write_json
    from tasknet_edge.train.loop import NonFiniteLoss, run_epochs

    w = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.SGD([w], lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _s: 1.0)
    with pytest.raises(NonFiniteLoss, match="nan at epoch 1, batch 2"):
        run_epochs(lambda idx, s: w.sum() * (float("nan") if s == 1 else 1.0), n=8, batch_size=4, epochs=2,
                   opt=opt, sched=sched, gen=torch.Generator().manual_seed(0), progress=False)
    assert torch.isfinite(w).all()  # the NaN step was never taken
    with pytest.raises(ValueError):
        write_json(tmp_path / "m.json", {"task_loss": float("nan")})
    assert not (tmp_path / "m.json").exists()


def test_a_registered_model_factory_is_allowed(tmp_path, monkeypatch):
    """The third kind of build a config may name: an entry point of group tasknet_edge.models."""
    from tasknet_edge.recipes.user import ConfigRecipe

    site = tmp_path / "site"
    dist = site / "netplug-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: netplug\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[tasknet_edge.models]\nlinear-144 = netplug_mod:build\n")
    (site / "netplug_mod.py").write_text(NET)
    monkeypatch.syspath_prepend(str(site))
    r = recipe_file(tmp_path / "r", 'build = "linear-144"')
    model = ConfigRecipe(r).build_task_model()
    assert model[1].out_features == 2
    sys.modules.pop("netplug_mod", None)


NAN_ON_DATA_NET = """import torch
from torch import nn


class Net(nn.Module):
    def __init__(self, num_classes=2):
        super().__init__()
        self.fc = nn.Linear(144, num_classes)

    def forward(self, x):
        # finite on zero inputs, NaN on the data (its mean is about 0.5)
        return self.fc(x.flatten(1)) + torch.sqrt(0.1 - x.flatten(1).mean(dim=1, keepdim=True))


def build(num_classes=2):
    return Net(num_classes)
"""


def test_a_point_whose_loss_is_nan_fails_and_no_json_holds_nan(tmp_path):
    """A task network that gives NaN on the data: each attempt diverges, the point fails with one line and
    no metrics (it used to train on and write bare NaN into metrics.json)."""
    import torch

    from tasknet_edge.recipes.user import import_file

    d = tmp_path / "r"
    r = recipe_file(d, 'build = "net.py:build"\nweights = "w.pt"', net=NAN_ON_DATA_NET)
    torch.manual_seed(0)
    torch.save(import_file(d / "net.py").build().state_dict(), d / "w.pt")
    env = {"TASKNET_HOME": str(tmp_path / "home")}
    assert CliRunner().invoke(main, ["pretrain", str(r)], env=env).exit_code == 0  # measured, not trained
    res = CliRunner().invoke(main, ["train", str(r), "--z", "2", "--epochs", "1", "--no-progress", "--out",
                                    str(tmp_path / "sweep")], env=env)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and "every attempt diverged" in lines[0], res.output
    assert not list((tmp_path / "sweep").rglob("metrics.json"))
    def no_constants(c: str) -> None:
        pytest.fail(f"a JSON file holds {c}")

    for p in tmp_path.rglob("*.json"):
        json.loads(p.read_text(), parse_constant=no_constants)


def count_files(root: Path, failed: dict[str, str]) -> dict[str, int]:
    """Run every file probe under ``root`` and count how each one broke the promise."""
    files = {"probes": 0, "kept": 0, "code_executions": 0, "tracebacks": 0, "hangs": 0, "silent_uses": 0,
             "other_exit_codes": 0, "multi_or_no_line": 0, "partial_writes": 0}
    for p in FILE_PROBES:
        o = run_file_probe(p, root / p.id)
        probs = o.file_problems(p)
        files["probes"] += 1
        files["kept"] += not probs
        files["code_executions"] += o.code_ran
        files["hangs"] += o.hung
        files["tracebacks"] += bool(o.traceback) and not o.hung
        refused = p.expect == "refused"
        files["silent_uses"] += refused and o.exit_code == 0
        files["other_exit_codes"] += o.exit_code not in ((0, 2) if refused else (0,)) and not o.traceback and not o.hung
        files["multi_or_no_line"] += refused and len(o.stderr) != 1 and not o.traceback
        files["partial_writes"] += bool(o.changed)
        if probs:
            failed[f"files:{p.id}"] = probs[0][:200]
    return files


if __name__ == "__main__":
    import tempfile

    base = Path(tempfile.mkdtemp(prefix="hostile-"))
    print(json.dumps(count(base / "world", untrained_home(base / "home")), indent=1))
