"""The classical baseline: real encoded files, lossless PNG, choices on validation, and ``tasknet bench codecs``."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from tasknet_edge.bench import classical as ic
from tasknet_edge.data.splits import ArraySplit
from tasknet_edge.errors import UserError

MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG", "webp": b"RIFF"}


def _digits(n: int = 40, seed: int = 0) -> np.ndarray:
    """MNIST-like inputs on the k/256 grid: blobs on black, (n, 1, 28, 28)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:28, :28]
    x = np.zeros((n, 1, 28, 28), np.float32)
    for i in range(n):
        cy, cx, r = rng.uniform(8, 20), rng.uniform(8, 20), rng.uniform(3, 7)
        x[i, 0] = np.clip(255 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r)), 0, 255).round() / 256
    return x


class _Bright(torch.nn.Module):
    """A fixed classifier of 3 classes from the mean brightness of the top, middle and bottom thirds."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[:, :, a:b].mean((1, 2, 3)) for a, b in ((0, 9), (9, 19), (19, 28))], 1)


def _split(x: np.ndarray) -> ArraySplit:
    return ArraySplit(x, _Bright()(torch.as_tensor(x)).argmax(1).numpy())


def test_layout_finds_the_8bit_grid_and_grey_planes():
    x = _digits(4)
    lay = ic.layout(x)
    assert lay.scale == 256 and lay.grey and lay.exact
    assert np.array_equal(ic.from_pixels(ic.to_pixels(x, lay), lay), x)
    rgb = np.repeat(np.round(x * 255) / 255, 3, axis=1).astype(np.float32)  # terrain: grey replicated, k/255
    lay3 = ic.layout(rgb)
    assert lay3.scale == 255 and lay3.grey and lay3.channels == 3
    assert ic.to_pixels(rgb, lay3).shape == (4, 28, 28)
    rgb[:, 1] *= 0.5
    assert not ic.layout(rgb).grey and ic.to_pixels(rgb, ic.layout(rgb)).shape == (4, 28, 28, 3)


@pytest.mark.parametrize("fmt,q", [("jpeg", 10), ("webp", 0), ("png", None)])
def test_sizes_are_the_lengths_of_real_files(fmt, q):
    x = _digits(6)
    lay = ic.layout(x)
    px = ic.to_pixels(x, lay)
    s = ic.Setting(fmt, q)
    sizes, dec, _ = ic.code_images(px, s)
    for img, n, d in zip(px, sizes, dec, strict=True):
        data = ic.encode(img, s)
        assert len(data) == n and data.startswith(MAGIC[fmt])
        with Image.open(io.BytesIO(data)) as im:
            assert im.format == {"jpeg": "JPEG", "webp": "WEBP", "png": "PNG"}[fmt] and im.size == (28, 28)
        assert np.array_equal(ic.decode(data, img.shape), d)
    assert ic.mean_sizes(x, [s]) == {s.label: pytest.approx(sizes.mean())}


def test_png_is_lossless_so_accuracy_equals_uncompressed_and_lossy_is_smaller_at_low_quality():
    x = _digits(60)
    splits = {"valid": _split(x[:30]), "test": _split(x[30:])}
    setts = ic.settings(["png", "jpeg", "webp"], {"jpeg": [1, 90], "webp": [0, 90]}, [1.0, 0.5])
    res = ic.measure(_Bright(), splits, setts)
    rows = {r["label"]: r for r in res["rows"]}
    for split in ("valid", "test"):
        unc = res["uncompressed"][split]
        assert unc["accuracy"] == unc["accuracy_8bit"] == 1.0 and unc["bytes"] == 784
        assert rows["png"][split]["accuracy"] == unc["accuracy"]
        assert rows["png"][split]["agreement_with_f"] == 1.0
        assert rows["jpeg q1"][split]["mean_bytes"] < rows["jpeg q90"][split]["mean_bytes"]
        assert rows["webp q0"][split]["mean_bytes"] < rows["webp q90"][split]["mean_bytes"]
        assert rows["webp q0 x0.5"][split]["mean_bytes"] < rows["webp q0"][split]["mean_bytes"]
        assert rows["png x0.5"][split]["mean_bytes"] < rows["png"][split]["mean_bytes"]
        assert rows["png"][split]["min_bytes"] <= rows["png"][split]["median_bytes"] <= rows["png"][split]["max_bytes"]
    assert res["pixels"] == {"scale": 256.0, "grey": True, "exact_8bit": True, "shape": [28, 28]}


@pytest.mark.parametrize("args,msg", [
    ((["gif"],), "unknown image format 'gif'"),
    ((["jpeg"], {"jpeg": [101]}), "jpeg quality 101 is out of range"),
    ((["jpeg"], {"jpeg": [0]}), "jpeg quality 0 is out of range"),
    ((["webp"], {"webp": [-1]}), "webp quality -1 is out of range"),
    ((["webp"], {"webp": []}), "webp quality list is empty"),
    ((["png"], {"png": [5]}), "lossless"),
    ((["jpeg"], {"tiff": [5]}), "unknown image format 'tiff'"),
    ((["jpeg"], None, [0.0]), "scale 0.0 is out of range"),
    ((["jpeg"], None, [1.5]), "scale 1.5 is out of range"),
    (([],), "no image format"),
])
def test_bad_settings_are_user_errors(args, msg):
    with pytest.raises(UserError, match=msg):
        ic.settings(*args)


def _point(label, vb, va, tb=None, ta=None, **kw):
    return {"label": label, "family": kw.pop("family", "JPEG"), "valid_bytes": vb, "test_bytes": vb if tb is None
            else tb, "valid_accuracy": va, "test_accuracy": va if ta is None else ta, **kw}


def test_headline_chooses_on_validation_and_reports_test(monkeypatch):
    # "a" is the smallest on test accuracy but misses the target on validation: "b" must be chosen
    classical = [_point("a", 100, 0.975, ta=0.99), _point("b", 200, 0.985, tb=210, ta=0.97), _point("c", 400, 0.999)]
    monkeypatch.setattr(ic, "classical_points", lambda result: classical)
    result = {"uncompressed": {"valid": {"accuracy": 0.99}, "test": {"accuracy": 0.99}}}
    learned = [_point("Z=1", 1, 0.90, scheme="tasknet", family="tasknet categorical"),
               _point("Z=3", 3, 0.9810, ta=0.983, scheme="tasknet", family="tasknet int8"),
               _point("Z=8", 8, 0.99, scheme="tasknet", family="tasknet int8"),
               _point("Z=32", 32, 0.9995, scheme="task-agnostic", family="task-agnostic VAE (int8)"),
               _point("Z=4", 4, None, scheme="tasknet")]
    h = ic.headline(result, learned, tolerance=0.01, header_bytes=12)
    assert math.isclose(h["target_valid_accuracy"], 0.98)
    assert h["learned_point"]["label"] == "Z=3"
    r = h["vs_within_tolerance"]
    assert r["classical"] == "b" and r["classical_test_bytes"] == 210 and r["classical_test_accuracy"] == 0.97
    assert math.isclose(r["ratio_payload"], 70.0) and math.isclose(r["ratio_framed"], 222 / 15)
    assert h["vs_same_accuracy"]["classical"] == "b"  # b's 0.985 >= Z=3's 0.981
    by = {m["label"]: m for m in h["matches"]}
    assert by["Z=8"]["classical"] == "c" and by["Z=32"]["classical"] is None and "Z=4" not in by
    assert h["learned_without_valid_accuracy"] == ["Z=4"]
    assert any("70.0x fewer bytes" in line for line in ic.headline_lines(h, "toy"))
    h = ic.headline(result, [p for p in learned if p["label"] == "Z=1"])
    assert h["learned_point"] is None and h["vs_within_tolerance"] is None
    assert "no tasknet point" in ic.headline_lines(h, "toy")[1]


def _metrics(d, scheme, z, acc, valid, message="scalar", recipe="mnist"):
    d.mkdir(parents=True)
    m = {"recipe": recipe, "scheme": scheme, "z": z, "lam": 0.01, "cut": None, "test_accuracy": acc,
         "payload_bytes": z, "message": message, "chosen_attempt": 1,
         "attempts": [{"valid": {"accuracy": 0.1}}, {"valid": {"accuracy": valid}}]}
    (d / "metrics.json").write_text(json.dumps(m))


@pytest.fixture
def sweep(tmp_path):
    root = tmp_path / "sweep"
    _metrics(root / "tasknet_z1", "tasknet", 1, 0.95, 0.955, "categorical")
    _metrics(root / "tasknet_z3", "tasknet", 3, 0.982, 0.984)
    _metrics(root / "agnostic_z32", "task-agnostic", 32, 0.90, 0.91)
    return root


def test_learned_points_from_a_sweep(sweep):
    pts = {p["label"]: p for p in ic.learned_points(sweep, "mnist")}
    assert pts["Z=1"]["family"] == "tasknet categorical" and pts["Z=3"]["family"] == "tasknet int8"
    assert pts["Z=32"]["family"] == "task-agnostic VAE (int8)"
    assert pts["Z=3"]["valid_accuracy"] == 0.984 and pts["Z=3"]["test_bytes"] == 3  # the kept attempt's
    with pytest.raises(UserError, match="not 'terrain'"):
        ic.learned_points(sweep, "terrain")
    seen = []
    assert ic.learned_points(sweep, "mnist", [lambda d, r, n: seen.append((d, r, n)) or []], limit=7) == []
    assert seen == [(sweep, "mnist", 7)]  # a new payload kind is one more source


def test_entropy_coded_points_are_counted_from_real_frames(mnist_home, tmp_path):
    """A trained sweep's tasknet point also appears entropy-coded: bytes per message from the block frames the
    link would send (decoded back exactly, else measure_point fails), beside its fixed-length bytes; the
    headline keeps to one message per frame."""
    from tasknet_edge.bench.wire_bytes import measure_point
    from tasknet_edge.train.options import TrainOptions
    from tasknet_edge.train.sweep import sweep

    opts = TrainOptions(epochs=1, limit=600, test_limit=200, max_restarts=0, progress=False)
    sweep("mnist", ["tasknet"], [2], [0.01], tmp_path / "s", opts=opts, home=mnist_home, log=lambda *_: None)
    pts = {p["family"]: p for p in ic.learned_points(tmp_path / "s", "mnist", limit=600)}
    coded, raw = pts["tasknet entropy-coded"], pts["tasknet categorical"]
    assert coded["label"] == raw["label"] == "Z=2" and coded["frame_messages"] == ic.ENTROPY_FRAME
    m = measure_point(tmp_path / "s" / "tasknet_z2_lam0.01", [ic.ENTROPY_FRAME], limit=600)
    assert m["limit"] == 600 and m["splits"]["test"]["messages"] == m["splits"]["valid"]["messages"] == 600
    assert coded["test_bytes"] == m["splits"]["test"]["bytes_per_message"]["entropy"][str(ic.ENTROPY_FRAME)]
    assert 0 < coded["test_bytes"] < raw["test_bytes"] and 0 < coded["valid_bytes"] < 2
    assert 0 < coded["test_accuracy"] <= 1
    result = {"uncompressed": {"valid": {"accuracy": 0.0}}, "rows": [], "pixels": {"shape": [1, 28, 28]}}
    head = ic.headline(result, list(pts.values()), header_bytes=4)
    assert head["learned_point"]["family"] == "tasknet categorical"
    assert any(m["family"] == "tasknet entropy-coded" for m in head["matches"])


def test_bench_split_puts_raw_image_sizes_beside_the_message():
    from tasknet_edge.bench.split import HEADER_BYTES, bench_split, format_table, to_csv

    x = _digits(8)
    setts = ic.settings(["jpeg", "webp"], {"jpeg": [75], "webp": [80]})
    model = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, 2, 1), torch.nn.ReLU(), torch.nn.Flatten(),
                                torch.nn.Linear(4 * 14 * 14, 3))
    r = bench_split(model, (1, 28, 28), cuts=["1"], z=4, link_bps=1e5, measure_latency=False, raw_inputs=x,
                    raw_codecs=setts)
    want = ic.mean_sizes(x, setts)
    row = r["rows"][0]
    assert row["raw_image_bytes"] == want and r["raw_image_codecs"]["settings"] == ["jpeg q75", "webp q80"]
    for k, b in want.items():
        assert math.isclose(row["raw_image_messages_per_second"][k], 1e5 / (8 * (b + HEADER_BYTES)))
    table = format_table(r)
    assert "jpeg q75 msg" in table and f"{want['webp q80'] + HEADER_BYTES:.0f}B" in table
    assert "raw jpeg q75 bytes" in to_csv(r).splitlines()[0]
    with pytest.raises(UserError, match="raw inputs are"):
        bench_split(model, (1, 28, 28), cuts=["1"], measure_latency=False, raw_inputs=x[:, :, :14],
                    raw_codecs=setts)


def _cli(*args):
    from tasknet_edge.cli.main import main

    return CliRunner().invoke(main, ["bench", "codecs", *args])


@pytest.mark.parametrize("args,msg", [
    (["mnist", "--formats", "jpeg,gif"], "unknown image format 'gif'"),
    (["mnist", "--quality", "jpeg=101"], "jpeg quality 101 is out of range"),
    (["mnist", "--quality", "webp=-1"], "webp quality -1 is out of range"),
    (["mnist", "--quality", "jpeg=high"], "FORMAT=Q"),
    (["mnist", "--scales", "2"], "scale 2.0 is out of range"),
    (["mnist", "--scales", "half"], "--scales"),
    (["cifar"], "unknown recipe 'cifar'"),
    (["linear"], "not an image classifier"),
    (["mnist", "--codecs", "/nonexistent/sweep"], "does not exist"),
    (["mnist", "--headline-scheme", "magic"], "unknown scheme 'magic'"),
])
def test_cli_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, args, msg):
    out = tmp_path / "o"
    res = _cli(*args, "--out", str(out))
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0] and "Traceback" not in res.output
    assert not out.exists()


def test_cli_measures_writes_and_compares(mnist_home, tmp_path, sweep):
    out = tmp_path / "bench"
    res = _cli("mnist", "--codecs", str(sweep), "--formats", "png,webp", "--quality", "webp=0,75", "--limit", "40",
               "--out", str(out))
    assert res.exit_code == 0, res.output
    data = json.loads((out / "codecs.json").read_text())
    png = next(r for r in data["rows"] if r["format"] == "png")
    for split in ("valid", "test"):
        assert png[split]["accuracy"] == data["uncompressed"][split]["accuracy"] and png[split]["n"] == 40
    assert {p["label"] for p in data["learned"]} == {"Z=1", "Z=3", "Z=32"}
    assert data["headline"]["target_valid_accuracy"] == pytest.approx(data["uncompressed"]["valid"]["accuracy"] - 0.01)
    csv_text = (out / "codecs.csv").read_text()
    assert csv_text.startswith("family,label,format") and "tasknet categorical" in csv_text
    assert (out / "codecs.png").read_bytes()[:4] == b"\x89PNG"
    assert "webp q75" in (out / "codecs.txt").read_text() and "webp q75" in res.output
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["settings"] == ["png", "webp q0", "webp q75"] and "task_model" in man["inputs"]
    assert any(k.startswith("sweep/") for k in man["inputs"])
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    # again without the sweep and with one more quality: only that one is coded; the learned points are gone
    res = _cli("mnist", "--formats", "png,webp", "--quality", "webp=0,5,75", "--limit", "40", "--out", str(out))
    assert res.exit_code == 0 and "3 of 4 settings were measured" in res.output
    assert "webp q5:" in res.output and "webp q75:" not in res.output  # the progress lines of coded settings
    again = json.loads((out / "codecs.json").read_text())
    assert [r["label"] for r in again["rows"]] == ["png", "webp q0", "webp q5", "webp q75"]
    assert again["rows"][3] == data["rows"][2] and again["learned"] == []
    assert json.loads((out / "manifest.json").read_text())["config"]["reused_settings"] == ["png", "webp q0", "webp q75"]


def test_bench_split_cli_image_quality(tmp_path):
    from tasknet_edge.cli.main import main

    def split(*args):
        return CliRunner().invoke(main, ["bench", "split", "mnist", "--cuts", "stage1", "--z", "3", "--repeats", "1",
                                         *args])

    res = split("--image-quality", "jpeg=50", "--out", str(tmp_path / "a"))
    assert res.exit_code == 0, res.output
    header = next(line for line in res.output.splitlines() if "robot MACs" in line)
    assert "jpeg q50 msg" in header and "jpeg q50 msgs/s" in header and "webp" not in header
    data = json.loads((tmp_path / "a" / "split.json").read_text())
    assert data["raw_image_codecs"]["inputs"] == 500 and "validation inputs" in data["raw_image_codecs"]["source"]
    res = split("--image-quality", "none", "--out", str(tmp_path / "b"))
    assert res.exit_code == 0 and " msg " not in res.output
    for bad, msg in (("gif=3", "unknown image format 'gif'"), ("webp=101", "out of range"), ("jpeg", "FORMAT=Q")):
        res = split("--image-quality", bad, "--out", str(tmp_path / "c"))
        assert res.exit_code == 2 and msg in res.output and len(res.output.strip().splitlines()) == 1
        assert not (tmp_path / "c").exists()
