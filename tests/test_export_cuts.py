"""Export beyond the MNIST codec: the robot side at an EfficientNet cut, and an end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch


@pytest.mark.slow
def test_efficientnet_cut_exports_fully_mapped_with_pytorch_bytes(tmp_path):
    """Prefix (EfficientNet-B0 up to block 2b, random weights, 32x32 input) + encoder -> full-int8 TFLite:
    every op maps (emulated check), the parameters fit on chip, and the bytes are PyTorch's within a step."""
    from tasknet_edge.export.pipeline import export_pair

    from tasknet_edge.codec import Codec, RobotSide, ServerSide
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.split import feature_codec_kwargs, split_model

    torch.manual_seed(0)
    model = get_recipe("terrain").build_task_model(32).eval()
    sp = split_model(model, "2b", (3, 32, 32))
    codec = Codec(sp.feature_shape, 8, **feature_codec_kwargs(tuple(sp.feature_shape), 8)).eval()
    robot, server = RobotSide(codec.encoder, sp.prefix).eval(), ServerSide(codec.decoder, sp.suffix).eval()
    rng = np.random.default_rng(0)
    x = rng.random((96, 3, 32, 32), dtype=np.float32)
    rep = export_pair(robot, server, calib_x=x[:64], test_x=x[64:], test_y=rng.integers(0, 8, 32), out_dir=tmp_path / "out",
                      target="edgetpu", log=None)
    assert rep["robot_full_integer"]
    if rep["edgetpu_check"] is not None:
        assert rep["ops_on_edgetpu"] == rep["ops_total"] > 10, rep["edgetpu_check"]
        assert rep["off_chip_param_bytes"] == 0
    ag = rep["message_agreement"]
    assert ag["within_1_step_fraction"] >= 0.9 and ag["max_abs_steps"] <= 4, ag
    assert rep["message_bytes"] == 8


@pytest.mark.slow
def test_an_end_to_end_run_exports_its_own_task_network(mnist_home, tmp_path):
    """end-to-end also trains f: the server side must carry the trained copy, not the frozen one."""
    from click.testing import CliRunner
    from tasknet_edge.cli.main import main

    from tasknet_edge.options import TrainOptions
    from tasknet_edge.sweep import sweep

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

    from tasknet_edge.runs import load_run

    loaded = load_run(run, load_data=False, home=mnist_home)
    ckpt = torch.load(run / "codec.pt", weights_only=True)
    served = loaded.server.suffix.state_dict()
    assert all(torch.equal(served[k], v) for k, v in ckpt["task"].items())
