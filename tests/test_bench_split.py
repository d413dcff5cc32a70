"""``bench_split`` rows and their arithmetic, link parsing, sweep accuracy, and the ``tasknet bench split`` CLI."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from click.testing import CliRunner

from tasknet_edge.bench.split import HEADER_BYTES, bench_split, parse_link
from tasknet_edge.check.facts import DEFAULT_ON_CHIP_BUDGET_BYTES, edgetpu_estimate_ms
from tasknet_edge.errors import UserError

ROW_KEYS = {"cut", "prefix_macs", "suffix_macs", "robot_macs", "server_macs", "robot_share", "robot_params",
            "robot_param_bytes_int8", "fits_on_chip", "feature_shape", "feature_bytes_int8", "payload_bytes",
            "message_bytes", "payload_pct_of_input", "message_pct_of_input", "messages_per_second", "transfer_ms",
            "robot_cpu_ms", "edgetpu_ms_estimate", "accuracy", "encoder_macs", "decoder_macs"}



def _b0(image_size: int = 32):
    from efficientnet_pytorch import EfficientNet

    torch.manual_seed(0)
    m = EfficientNet.from_name("efficientnet-b0", num_classes=8, image_size=image_size)
    m.set_swish(memory_efficient=False)
    return m


@pytest.fixture(scope="session")
def result():
    return bench_split(_b0(), (3, 32, 32), cuts=["2b", "5c", "7a"], z=8, link_bps=1e6, repeats=1, warmup=0)


def test_rows_keys_and_consistency(result):
    from tasknet_edge.codec.codec import Codec
    from tasknet_edge.split.cut import feature_codec_kwargs
    from tasknet_edge.split.macs import count

    assert {"model", "input_shape", "z", "link_bits_per_second", "rows", "note"} <= set(result)
    assert "ESTIMATE" in result["note"] and result["z"] == 8 and result["input_shape"] == [3, 32, 32]
    assert [r["cut"] for r in result["rows"]] == ["2b", "5c", "7a"]
    prev = -1
    for r in result["rows"]:
        assert ROW_KEYS <= set(r)
        assert r["prefix_macs"] + r["suffix_macs"] == result["full_model_macs"]  # the halves are the whole
        shape = tuple(r["feature_shape"])
        enc = Codec(shape, 8, **feature_codec_kwargs(shape, 8))
        assert r["encoder_macs"] == count(enc.encoder, shape).macs
        assert r["decoder_macs"] == count(enc.decoder, (8,)).macs
        assert r["robot_macs"] == r["prefix_macs"] + r["encoder_macs"]
        assert r["server_macs"] == r["decoder_macs"] + r["suffix_macs"]
        assert 0 <= r["robot_share"] <= 1
        assert math.isclose(r["robot_share"], r["robot_macs"] / (r["robot_macs"] + r["server_macs"]))
        assert r["robot_params"] == r["prefix_params"] + r["encoder_params"]
        assert r["fits_on_chip"] == (r["robot_param_bytes_int8"] <= DEFAULT_ON_CHIP_BUDGET_BYTES)
        assert r["feature_bytes_int8"] == math.prod(shape)
        assert r["payload_bytes"] == 8 and r["message_bytes"] == 8 + HEADER_BYTES
        assert math.isclose(r["payload_pct_of_input"], 100 * 8 / (3 * 32 * 32))
        assert HEADER_BYTES == 4  # the link's frame header (tasknet_edge.link.frame), one message per frame
        assert math.isclose(r["message_pct_of_input"], 100 * 12 / (3 * 32 * 32))
        assert math.isclose(r["messages_per_second"], 1e6 / (8 * 12))
        assert math.isclose(r["transfer_ms"], 1e3 * 96 / 1e6)
        assert r["robot_cpu_ms"] > 0 and r["robot_cpu_runtime"] == "torch-float32"
        assert r["accuracy"] is None
        assert r["prefix_macs"] > prev
        prev = r["prefix_macs"]
    json.dumps(result)  # serialisable as is


@pytest.mark.parametrize("name,macs,params,ms", [
    ("MobileNet v1", 569e6, 4.2e6, 2.4),  # coral.ai/docs/edgetpu/benchmarks, USB 3 host
    ("MobileNet v2", 300e6, 3.5e6, 2.6),
    ("ResNet-50", 4.1e9, 25.6e6, 49.0),  # parameters stream past the on-chip cache
])
def test_edgetpu_estimate_is_within_2x_of_coral_measurements(name, macs, params, ms):
    """The estimate against Coral's own published latencies (not against its own formula)."""
    est = edgetpu_estimate_ms(int(macs), int(params), 224 * 224 * 3, 1001)
    assert ms / 2 <= est <= 2 * ms, (name, est, ms)
    assert edgetpu_estimate_ms(0, 10, 0, 0, budget_bytes=100) == 0.0  # parameters that fit cost no transfer


@pytest.mark.parametrize("text,bps", [("2Mbit/s", 2e6), ("2 mbit/s", 2e6), ("250kbps", 2.5e5), ("1.5 Gbit/s", 1.5e9),
                                      ("9600bit/s", 9600.0), ("100 Kbit/s", 1e5),
                                      ("3Mbps", 3e6), ("1e6", 1e6), (64000, 64000.0)])
def test_parse_link(text, bps):
    assert parse_link(text) == bps


@pytest.mark.parametrize("text", ["2MB/s", "2MBps", "2 furlongs", "2M", "fast", "-1Mbit/s", "0bps", "2Mbit/S"])
def test_parse_link_refuses_bad_units(text):
    with pytest.raises(UserError, match=r"bit/s|positive"):
        parse_link(text)


def _write_sweep(d, recipe="toy", rows=(("5c", 8, 0.9), ("5c", 8, 0.93), ("5c", 16, 0.99), ("block2b_add", 8, 0.7))):
    for i, (cut, z, acc) in enumerate(rows):
        p = d / f"run{i}"
        p.mkdir(parents=True)
        (p / "metrics.json").write_text(json.dumps({"recipe": recipe, "scheme": "tasknet", "z": z, "lam": 0.0,
                                                    "cut": cut, "test_accuracy": acc}))


def test_accuracy_from_a_codec_sweep(tmp_path):
    _write_sweep(tmp_path)
    r = bench_split(_b0(), (3, 32, 32), cuts=["2b", "5c", "6a"], z=8, repeats=1, warmup=0, measure_latency=False,
                    codec_sweep_dir=tmp_path, recipe="toy")
    acc = {row["cut"]: row["accuracy"] for row in r["rows"]}
    assert acc == {"2b": 0.7, "5c": 0.93, "6a": None}
    assert r["rows"][1]["accuracy_source"]["path"] == "run1/metrics.json"
    with pytest.raises(UserError, match="recipe toy, not 'mnist'"):
        bench_split(_b0(), (3, 32, 32), cuts=["5c"], codec_sweep_dir=tmp_path, recipe="mnist",
                    measure_latency=False)
    empty = tmp_path / "empty-sweep"
    empty.mkdir()
    with pytest.raises(UserError, match="no metrics.json"):
        bench_split(_b0(), (3, 32, 32), cuts=["5c"], codec_sweep_dir=empty, measure_latency=False)


def test_bad_inputs_are_user_errors(tmp_path):
    m = _b0()
    with pytest.raises(UserError, match="unknown cut 'zz'"):
        bench_split(m, (3, 32, 32), cuts=["zz"], measure_latency=False)
    with pytest.raises(UserError, match="Z=0"):
        bench_split(m, (3, 32, 32), cuts=["5c"], z=0, measure_latency=False)
    with pytest.raises(UserError, match="one robot model was given for 2 cuts"):
        bench_split(m, (3, 32, 32), cuts=["2b", "5c"], robot_tflite=tmp_path / "r.tflite", measure_latency=False)
    with pytest.raises(UserError, match="does not exist"):
        bench_split(m, (3, 32, 32), cuts=["5c"], robot_tflite=tmp_path / "r.tflite", measure_latency=False)
    with pytest.raises(UserError, match="does not exist"):
        bench_split(m, (3, 32, 32), cuts=["5c"], codec_sweep_dir=tmp_path / "nope", measure_latency=False)


from tasknet_edge.recipes.base import Recipe  # noqa: E402


class _ToyRecipe(Recipe):
    name = "toy"
    input_shape = (3, 32, 32)

    def build_task_model(self, image_size=None):
        return _b0(image_size or 32)

    def cuts(self, model=None):
        return ["2b", "5c"]


@pytest.fixture
def cli(monkeypatch):
    from tasknet_edge.cli.main import main

    import tasknet_edge.recipes as recipes

    real = recipes.get_recipe
    monkeypatch.setattr(recipes, "get_recipe", lambda name: _ToyRecipe() if name == "toy" else real(name))
    return lambda *args: CliRunner().invoke(main, ["bench", "split", *args])


def test_cli_writes_table_json_csv_png_manifest(cli, tmp_path):
    out = tmp_path / "out"
    res = cli("toy", "--z", "8", "--link", "500kbps", "--repeats", "1", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert "TPU ms(est)" in res.output and "5c" in res.output
    data = json.loads((out / "split.json").read_text())
    assert [r["cut"] for r in data["rows"]] == ["2b", "5c"] and data["link_bits_per_second"] == 5e5
    with open(out / "split.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[1]["cut"] == "5c" and rows[1]["feature_shape"] == "x".join(map(str, data["rows"][1]["feature_shape"]))
    assert (out / "split.png").read_bytes()[:4] == b"\x89PNG"
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["recipe"] == "toy" and "torch" in man["versions"]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("args,msg", [
    (["toy", "--link", "2MB/s"], "valid units|bit/s"),
    (["toy", "--cuts", "2b,9z"], "unknown cut '9z'"),
    (["toy", "--z", "0"], "--z 0"),
    (["nosuchrecipe"], "unknown recipe"),
    (["toy", "--budget-mib", "0"], "budget"),
])
def test_cli_bad_input_exits_2_with_one_line(cli, tmp_path, args, msg):
    import re

    res = cli(*args, "--out", str(tmp_path / "o"))
    assert res.exit_code == 2, res.output
    assert re.search(msg, res.output) and "Traceback" not in res.output


def test_robot_tflite_is_timed_with_the_runtime(tmp_path, monkeypatch):
    import tasknet_edge.export.runtime as runtime

    class FakeEncoder:
        def __init__(self, path):
            self.message_size = 8
            self.calls = 0

        def encode(self, frame):
            assert frame.shape == (3, 32, 32)
            self.calls += 1
            return bytes(8)

    model_file = tmp_path / "robot.tflite"
    model_file.write_bytes(b"not really a model")
    monkeypatch.setattr(runtime, "RobotEncoder", FakeEncoder)
    r = bench_split(_b0(), (3, 32, 32), cuts=["2b", "5c"], z=8, repeats=2, warmup=1,
                    robot_tflite={"block5c": model_file})
    assert r["rows"][0]["robot_cpu_runtime"] == "torch-float32"
    assert r["rows"][1]["robot_cpu_runtime"] == "tflite-int8 (robot.tflite)" and r["rows"][1]["robot_cpu_ms"] >= 0
    with pytest.raises(UserError, match="sends 8 values, but Z=16"):
        bench_split(_b0(), (3, 32, 32), cuts=["5c"], z=16, robot_tflite=model_file, measure_latency=False)

    class NoInterpreter:
        def __init__(self, path):
            raise ImportError("no TFLite interpreter")

    monkeypatch.setattr(runtime, "RobotEncoder", NoInterpreter)
    r = bench_split(_b0(), (3, 32, 32), cuts=["5c"], z=8, repeats=1, warmup=0, robot_tflite=model_file)
    assert r["rows"][0]["robot_cpu_runtime"] == "torch-float32" and "no TFLite interpreter" in r["notes"][0]


class _ToyLite(_ToyRecipe):
    name = "toy-lite"

    def build_task_model(self, image_size=None):
        from tasknet_edge.models.backbones import efficientnet_lite0

        torch.manual_seed(0)
        return efficientnet_lite0(8, image_size or 32)


@pytest.fixture
def cli2(monkeypatch):
    from tasknet_edge.cli.main import main

    import tasknet_edge.recipes as recipes

    real = recipes.get_recipe
    toys = {"toy": _ToyRecipe(), "toy-lite": _ToyLite()}
    monkeypatch.setattr(recipes, "get_recipe", lambda name: toys[name] if name in toys else real(name))
    return lambda *args: CliRunner().invoke(main, ["bench", "split", *args])


def test_two_nets_side_by_side(cli2, tmp_path):
    out = tmp_path / "cmp"
    res = cli2("toy-lite,toy", "--z", "16", "--repeats", "1", "--image-quality", "none", "--out", str(out))
    assert res.exit_code == 0, res.output
    data = json.loads((out / "compare.json").read_text())
    lite, b0 = data["results"]
    assert [r["cut"] for r in lite["rows"]] == ["2b", "5c"] and lite["recipe"] == "toy-lite"
    # no squeeze-excitation: the same blocks cost Lite0 fewer parameters than B0 at every cut
    assert all(a["robot_params"] < b["robot_params"] for a, b in zip(lite["rows"], b0["rows"], strict=True))
    text = (out / "compare.txt").read_text()
    assert text.count("toy-lite") >= 2 and "ops mapped (emulated)" in text
    assert (out / "toy" / "split.json").is_file() and (out / "toy-lite" / "split.png").is_file()


@pytest.mark.parametrize("args,msg", [
    (["toy,toy"], "distinct"),
    (["toy", "--check"], "calibrates on the recipe's validation inputs"),
    (["toy-lite,toy", "--robot-model", "x.tflite"], "one recipe"),
])
def test_compare_and_check_bad_input(cli2, tmp_path, args, msg):
    res = cli2(*args, "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and msg in res.output, res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_robot_side_check_counts_mapped_ops():
    """The robot side at 2b (prefix + encoder, as exported) maps fully (emulated); the comparison table
    shows the count beside a net benchmarked without the check.  (B0's robot side at 2b is converted and
    checked in test_export_cuts; one conversion here is enough for the bench's own bookkeeping.)"""
    import numpy as np

    from tasknet_edge.bench.split import format_comparison

    x = np.round(np.random.default_rng(0).random((24, 3, 32, 32), dtype=np.float32) * 255) / 255
    lite = bench_split(_ToyLite().build_task_model(), (3, 32, 32), cuts=["2b"], z=8, repeats=1, warmup=0,
                       measure_latency=False, recipe="lite0", check_inputs=x)
    c = lite["rows"][0]["robot_check"]
    assert c["emulated"] and c["ops_on_edgetpu"] == c["ops_total"] > 10 and not c["ops_not_mapped"], c
    assert c["off_chip_param_bytes"] == 0 and c["tflite_bytes"] > 10_000
    b0 = bench_split(_b0(), (3, 32, 32), cuts=["2b"], z=8, repeats=1, warmup=0, measure_latency=False, recipe="b0")
    assert b0["rows"][0]["robot_check"] is None
    text = format_comparison([lite, b0])
    assert "lite0" in text and "b0" in text and f"{c['ops_on_edgetpu']}/{c['ops_total']}" in text, text
    with pytest.raises(UserError, match="check inputs"):
        bench_split(_b0(), (3, 32, 32), cuts=["2b"], measure_latency=False, check_inputs=x[:, :, :16])
