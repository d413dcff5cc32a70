"""The command line as a user meets it: instant help, one-line errors with exit code 2, nothing
half-written, files from strangers treated as data, and a tiny end-to-end ``tasknet train``."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from tasknet_edge.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def assert_clean_error(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    out = res.output.strip()
    assert "Traceback" not in out
    for n in needles:
        assert n in out, out


def test_help_imports_nothing_heavy():
    code = ("import sys; from tasknet_edge.cli.main import main; "
            "heavy = [m for m in ('torch', 'tensorflow', 'onnx', 'onnxruntime', 'numpy') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"CLI start-up imports {out}"


def test_recipes_lists_every_recipe():
    res = run("recipes")
    assert res.exit_code == 0
    for name in ("linear", "mnist"):
        assert name in res.output


@pytest.mark.parametrize("args,needles", [
    (["train", "cifar"], ["unknown recipe 'cifar'", "mnist"]),
    (["train", "mnist", "--scheme", "magic"], ["unknown scheme 'magic'", "task-agnostic"]),
    (["train", "mnist", "--z", "0,3"], ["Z must be >= 1"]),
    (["train", "mnist", "--z", "two"], ["comma-separated list of integers"]),
    (["train", "mnist", "--lam", "-1"], ["lambda must be >= 0"]),
    (["train", "mnist", "--scheme", "tasknet", "--lam", "0"], ["needs lambda > 0"]),
    (["train", "mnist", "--cut", "block99"], ["unknown cut 'block99'", "stage1"]),
    (["train", "mnist", "--cut", "stage1,block99"], ["unknown cut 'block99'", "stage1"]),
    (["train", "mnist", "--temperature", "0"], ["temperature must be > 0"]),
    (["pretrain", "nope"], ["unknown recipe"]),
    (["pretrain", "linear"], ["no task network"]),
])
def test_bad_input_is_one_line_and_exit_2(args, needles, tmp_path):
    out = tmp_path / "out"
    res = run(*args, *(["--out", str(out)] if args[0] == "train" else []))
    assert_clean_error(res, *needles)
    assert not out.exists(), "nothing may be written for bad input"


def test_unwritable_output_directory(mnist_home, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    res = run("train", "mnist", "--z", "2", "--out", str(blocker / "sub"), "--limit", "100")
    assert_clean_error(res, "not writable")


def test_data_dir_without_idx_files(mnist_home, tmp_path):
    (tmp_path / "empty").mkdir()
    res = run("train", "mnist", "--z", "2", "--data-dir", str(tmp_path / "empty"), "--out", str(tmp_path / "o"))
    assert_clean_error(res, "has no IDX files", "train-images-idx3-ubyte")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_missing_task_model(tmp_path, monkeypatch):
    monkeypatch.setenv("TASKNET_HOME", str(tmp_path / "home"))
    res = run("train", "mnist", "--z", "2", "--out", str(tmp_path / "o"), "--limit", "100")
    assert_clean_error(res, "no task model", "tasknet pretrain mnist")


def test_corrupt_task_model_is_refused(mnist_home, tmp_path, monkeypatch):
    import shutil

    home = tmp_path / "home"
    shutil.copytree(mnist_home / "models", home / "models")  # not the caches other workers may be writing
    monkeypatch.setenv("TASKNET_HOME", str(home))
    (weights,) = (home / "models" / "mnist").glob("*/task_model.pt")
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    res = run("train", "mnist", "--z", "2", "--out", str(tmp_path / "o"), "--limit", "100")
    assert_clean_error(res, "does not match its recorded hash")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/tasknet_pwned",))


def test_malicious_checkpoint_is_refused(tmp_path):
    from tasknet_edge.errors import UserError
    from tasknet_edge.store.artifacts import load_checkpoint

    path = tmp_path / "evil.pt"
    torch.save({"state_dict": _Evil()}, path)
    with pytest.raises(UserError, match="refused"):
        load_checkpoint(path)
    assert not Path("/tmp/tasknet_pwned").exists()


def test_malicious_data_pickle_is_refused(tmp_path):
    import gzip

    from tasknet_edge.data.idx import load_array_pickle
    from tasknet_edge.errors import UserError

    path = tmp_path / "mnist.pkl.gz"
    with gzip.open(path, "wb") as f:
        pickle.dump(_Evil(), f)
    with pytest.raises(UserError, match="refused global posix.system|refused global os.system"):
        load_array_pickle(path)
    assert not Path("/tmp/tasknet_pwned").exists()


def test_corrupt_codec_checkpoint(mnist_home, tmp_path):
    from tasknet_edge.errors import UserError
    from tasknet_edge.store.runs import load_run

    d = tmp_path / "run"
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps({"recipe": "mnist", "scheme": "tasknet", "z": 2, "lam": 0.01,
                                                "cut": None}))
    (d / "codec.pt").write_bytes(b"PK\x03\x04 this is not a checkpoint")
    with pytest.raises(UserError, match="corrupt or not a checkpoint"):
        load_run(d, load_data=False, home=mnist_home)
    with pytest.raises(UserError, match="not a trained run"):
        load_run(tmp_path, load_data=False, home=mnist_home)


def test_tiny_end_to_end_train(mnist_home, tmp_path):
    out = tmp_path / "sweep"
    res = run("train", "mnist", "--scheme", "tasknet,task-agnostic", "--z", "2,8", "--lam", "0.01", "--epochs", "1",
              "--limit", "1000", "--test-limit", "300", "--max-restarts", "0", "--out", str(out), "--no-progress",
              "--jobs", "1")
    # 8 steps a point: the points that stay at chance are STUCK, exit 3 (the machinery is what is tested here;
    # restarting them would only train them again)
    assert res.exit_code == 0 or (res.exit_code == 3 and "STUCK" in res.output), res.output
    assert "accuracy" in res.output and "results.csv" in res.output
    rows = (out / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4
    m = json.loads((out / "tasknet_z2_lam0.01" / "metrics.json").read_text())
    assert m["cut"] is None and m["payload_bytes"] == 2 and m["recipe"] == "mnist"
    again = run("train", "mnist", "--scheme", "tasknet,task-agnostic", "--z", "2,8", "--lam", "0.01", "--epochs",
                "1", "--limit", "1000", "--test-limit", "300", "--max-restarts", "0", "--out", str(out), "--no-progress")
    assert again.output.count("skipped") == 4


def test_wheel_has_one_top_level_package(tmp_path):
    import shutil

    # Build from a copy, so no build/ directory is left in (or reused from) the source tree.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv*", ".git", "build", "dist", "runs", "*.egg-info",
                                                             "__pycache__", ".hypothesis", "docs"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path), str(src)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("tasknet_edge-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"tasknet_edge", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}, top
    for sub in ("cli/main.py", "check/emulator.py", "bench/split.py", "export/runtime.py", "codec/message.py",
                "recipes/mnist.py", "data/splits.py", "models/store.py", "split/cut.py", "train/sweep.py",
                "store/artifacts.py"):
        assert f"tasknet_edge/{sub}" in names, sub
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "tasknet = tasknet_edge.cli.main:main" in entry
