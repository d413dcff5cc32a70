"""Export beyond the MNIST codec: the robot side at an EfficientNet cut, and an end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch


def _imagenet_lite0(size: int):
    """Lite0 at ``size`` px with the shipped ImageNet weights (an 8-class head): real feature magnitudes."""
    from tasknet_edge.models.backbones import load_lite0_imagenet
    from tasknet_edge.recipes import get_recipe

    model = get_recipe("terrain").build_task_model(size)
    load_lite0_imagenet(model)
    return model.eval()


@pytest.mark.slow
@pytest.mark.parametrize("recipe", ["terrain", "terrain-b0"])
def test_efficientnet_cut_exports_fully_mapped_with_pytorch_bytes(tmp_path, recipe):
    """Prefix (Lite0 with ImageNet weights, or B0 with random ones, up to block 2b, 32x32 input) + encoder ->
    full-int8 TFLite: every op maps (emulated check), the parameters fit on chip, and the bytes are PyTorch's
    within a step.  Lite0's prefix starts with its input normalisation."""
    from tasknet_edge.export.pipeline import export_pair

    from tasknet_edge.codec.codec import Codec, RobotSide, ServerSide
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.split.cut import feature_codec_kwargs, split_model

    torch.manual_seed(0)
    model = _imagenet_lite0(32) if recipe == "terrain" else get_recipe(recipe).build_task_model(32).eval()
    sp = split_model(model, "2b", (3, 32, 32))
    codec = Codec(sp.feature_shape, 8, **feature_codec_kwargs(tuple(sp.feature_shape), 8)).eval()
    robot, server = RobotSide(codec.encoder, sp.prefix).eval(), ServerSide(codec.decoder, sp.suffix).eval()
    rng = np.random.default_rng(0)
    x = rng.random((96, 3, 32, 32), dtype=np.float32)
    rep = export_pair(robot, server, calib_x=x[:64], test_x=x[64:], test_y=rng.integers(0, 8, 32), out_dir=tmp_path / "out",
                      target="edgetpu", log=None)
    assert rep["robot_full_integer"]
    assert rep["edgetpu_check"]["emulated"] is True  # the check ran: its verdict below is not skipped
    assert rep["ops_on_edgetpu"] == rep["ops_total"] > 10, rep["edgetpu_check"]
    assert rep["off_chip_param_bytes"] == 0
    ag = rep["message_agreement"]
    if recipe == "terrain-b0":
        assert ag["within_1_step_fraction"] >= 0.9 and ag["max_abs_steps"] <= 4, ag
    else:  # ImageNet features carry outliers (|max| ~60 at 2b on noise) that widen the int8 grid of the map;
        # an untrained encoder's random projection passes that on (measured: 4 steps mean, 22 max on terrain)
        assert ag["mean_abs_steps"] <= 8 and ag["max_abs_steps"] <= 40, ag
    assert rep["message_bytes"] == 8
    assert "TRANSPOSE" not in {o["op"] for o in rep["robot_operators"]}


@pytest.mark.slow
def test_a_prefix_alone_exports_channels_last_without_a_trailing_transpose(tmp_path):
    """A feature-map output used to end in onnx2tf's TRANSPOSE back to NCHW (not mapped): it now stays NHWC,
    every op maps, and the int8 features are PyTorch's (in NHWC order) within a few quantization steps."""
    from ai_edge_litert.interpreter import Interpreter
    from tasknet_edge.export.tflite_export import tflite_summary, to_tf_layout, torch_to_int8_tflite

    from tasknet_edge.check.emulator import check_model
    from tasknet_edge.split.cut import split_model

    sp = split_model(_imagenet_lite0(32), "2b", (3, 32, 32))
    x = np.round(np.random.default_rng(1).random((48, 3, 32, 32), dtype=np.float32) * 255) / 255
    path = torch_to_int8_tflite(sp.prefix, x[:32], tmp_path / "prefix.tflite")
    s = tflite_summary(path)
    assert s["output"]["shape"] == [1, 8, 8, 24] and s["operators"][-1]["op"] != "TRANSPOSE"
    rep = check_model(path).to_dict()
    assert rep["ops_on_edgetpu"] == rep["ops_total"] == s["ops_total"]
    interp = Interpreter(model_path=str(path))
    interp.allocate_tensors()
    i, o = interp.get_input_details()[0], interp.get_output_details()[0]
    (si, zi), (so, zo) = i["quantization"], o["quantization"]
    with torch.no_grad():
        ref = to_tf_layout(sp.prefix(torch.from_numpy(x[32:])).numpy())
    got = []
    for xi in to_tf_layout(x[32:]):
        interp.set_tensor(i["index"], np.clip(np.rint(xi[None] / si) + zi, -128, 127).astype(np.int8))
        interp.invoke()
        got.append((interp.get_tensor(o["index"]).astype(np.float32) - zo) * so)
    err = np.abs(np.concatenate(got) - ref) / so
    assert np.median(err) <= 1.0 and np.percentile(err, 99) <= 8, (np.median(err), err.max())


@pytest.mark.slow
def test_an_end_to_end_run_exports_its_own_task_network(mnist_home, tmp_path):
    """end-to-end also trains f: the server side must carry the trained copy, not the frozen one."""
    from click.testing import CliRunner
    from tasknet_edge.cli.main import main

    from tasknet_edge.train.options import TrainOptions
    from tasknet_edge.train.sweep import sweep

    sweep("mnist", ["end-to-end"], [8], [0.01], tmp_path / "sweep", opts=TrainOptions(epochs=1, limit=1500,
          test_limit=300, progress=False), home=mnist_home, log=lambda *_: None)
    run = tmp_path / "sweep" / "end-to-end_z8_lam0.01"
    res = CliRunner().invoke(main, ["export", str(run), "--limit", "200"])
    assert res.exit_code == 0, res.output
    rep = json.loads((run / "export_edgetpu" / "export.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    # the deployed float pair reproduces the run's own (trained-f) accuracy on the same inputs
    assert abs(rep["float_test_accuracy"] - metrics["test_accuracy"]) <= 0.05
    assert abs(rep["int8_test_accuracy"] - rep["float_test_accuracy"]) <= 0.05

    from tasknet_edge.store.runs import load_run

    loaded = load_run(run, load_data=False, home=mnist_home)
    ckpt = torch.load(run / "codec.pt", weights_only=True)
    served = loaded.server.suffix.state_dict()
    assert all(torch.equal(served[k], v) for k, v in ckpt["task"].items())
