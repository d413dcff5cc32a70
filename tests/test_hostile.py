"""Hostile inputs and damaged artifacts, generated here: every one ends in exit code 2 and one line on
stderr naming the file (or value) and the problem, with no traceback and nothing new or changed on disk;
a damaged artifact is refused before it is used.  Full and read-only disks use small tmpfs mounts
(skipped, with the reason, where mounting is not allowed).

``python tests/test_hostile.py`` runs the same probes outside pytest and prints the counts (probes,
tracebacks, other exit codes, multi-line errors, partial writes) as JSON.
"""

from __future__ import annotations

import contextlib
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
TRAIN = ["--epochs", "1", "--limit", "300", "--test-limit", "50", "--no-progress"]  # the fixture sweep's options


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
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("error") or "Traceback" in ln]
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

    from tasknet_edge.artifacts import save_checkpoint, sha256_file, state_dict_sha256, write_json
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.task_models import model_dir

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


@pytest.fixture(scope="module")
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
    from tasknet_edge.artifacts import sha256_file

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
    from tasknet_edge.recipes.terrain import synthetic_arrays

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
    from tasknet_edge.artifacts import atomic_dir, write_json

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
    with tmpfs(tmp_path / "full", "4m") as mnt:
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
    return {**tally, "failed": failed}


if __name__ == "__main__":
    import tempfile

    base = Path(tempfile.mkdtemp(prefix="hostile-"))
    print(json.dumps(count(base / "world", untrained_home(base / "home")), indent=1))
