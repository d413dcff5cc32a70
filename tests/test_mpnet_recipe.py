"""The mpnet2d recipe end to end on a tiny configuration (a few environments, tiny nets, seconds):
pre-training, codec points scored by planning, the table's task-kind columns, and the side inputs'
path (they never reach the robot's model)."""

from __future__ import annotations

import csv
import inspect
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from tasknet_edge.cli.main import main

TINY = """
from tasknet_edge.planning.dataset import PlanningConfig
from tasknet_edge.recipes.mpnet2d import MPNetRecipe


class Tiny(MPNetRecipe):
    name = "mpnet-tiny"
    net_kwargs = {"encoder_width": 0.05, "planner_width": 0.05, "dropout": 0.1, "move_scale": 4.0}
    pretrain_kwargs = {"cae_epochs": 1, "epochs": 1, "batch_size": 64, "spacing": 4.0, "turn_weight": 8.0}
    codec_kwargs = {"hidden": 8}
    loop_kwargs = {**MPNetRecipe.loop_kwargs, "samples": 2, "pull": 2}  # best of K and pulling, at a test's cost


RECIPE = Tiny(PlanningConfig(train_envs=6, train_paths=4, seen_envs=6, seen_paths=2, valid_envs=2, valid_paths=3, unseen_envs=2,
                             unseen_paths=3, ood_envs=1, ood_paths=3, cae_envs=4))
"""


@pytest.fixture(scope="session")
def tiny_pretrained(shared_tmp):
    """The tiny recipe's folder, pre-trained once per run for every pytest-xdist worker (behind a file lock),
    its task-model home at ``home``."""
    from filelock import FileLock

    d = shared_tmp / "mpnet"
    with FileLock(str(shared_tmp / "mpnet.lock")):
        if not (d / ".ready").is_file():
            d.mkdir(exist_ok=True)
            (d / "tiny.py").write_text(TINY)
            res = CliRunner().invoke(main, ["pretrain", str(d / "tiny.py")], env={"TASKNET_HOME": str(d / "home")},
                                     catch_exceptions=False)
            assert res.exit_code == 0, res.output
            (d / ".ready").touch()
    return d


@pytest.fixture
def tiny(tiny_pretrained, monkeypatch):
    monkeypatch.setenv("TASKNET_HOME", str(tiny_pretrained / "home"))
    return tiny_pretrained


def test_pretrain_records_planning_scores(tiny):
    rec = next((tiny / "home" / "models" / "mpnet-tiny").glob("*/task_model.json"))
    info = json.loads(rec.read_text())
    for s in ("valid", "seen", "unseen", "ood"):
        assert 0.0 <= info[s]["success_rate"] <= 1.0 and info[s]["problems"] > 0
    assert info["task_metric"] == "planning_success" and info["test_accuracy"] is None
    res = CliRunner().invoke(main, ["pretrain", str(tiny / "tiny.py")], catch_exceptions=False)
    assert "already stored" in res.output  # stored by hash, not retrained


@pytest.mark.slow
def test_train_sweep_reports_planning_not_accuracy(tiny):
    out = tiny / "runs"
    res = CliRunner().invoke(main, ["train", str(tiny / "tiny.py"), "--scheme", "tasknet,task-agnostic,uncompressed",
                                    "--z", "2", "--epochs", "1", "--jobs", "1", "--out", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    head = res.output.split("results:")[0].strip().splitlines()[-5]
    assert "success unseen" in head and "accuracy" not in head
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert "test_accuracy" not in rows[0] and "success_ood" in rows[0]
    assert {r["scheme"] for r in rows} == {"tasknet", "task-agnostic", "uncompressed"}
    m = json.loads((out / "tasknet_z2_lam0.01" / "metrics.json").read_text())
    assert m["epochs"] == 1 and m["payload_bytes"] == 2 and m["side_inputs"] == ["current", "goal"]
    assert (out / "tasknet_z2_lam0.01" / "codec.pt").is_file() and (out / "results.png").is_file()
    again = CliRunner().invoke(main, ["train", str(tiny / "tiny.py"), "--scheme", "tasknet", "--z", "2",
                                      "--epochs", "1", "--out", str(out)], catch_exceptions=False)
    assert "done already" in again.output


def test_side_inputs_never_reach_the_robot_model(tiny):
    from tasknet_edge.planning.deploy import robot_model, server_model
    from tasknet_edge.recipes import get_recipe

    r = get_recipe(str(tiny / "tiny.py"))
    net, _ = r.load_task_net()
    from tasknet_edge.planning.nets import EmbeddingCodec

    codec = EmbeddingCodec(3, hidden=8)
    robot, server = robot_model(net, codec), server_model(net, codec)
    assert list(inspect.signature(robot.forward).parameters) == ["cloud"]
    assert list(inspect.signature(server.forward).parameters) == ["message", "current", "goal"]
    # nothing of the planner (which reads the side inputs) is inside the robot's model
    planner_params = {id(p) for p in net.planner.parameters()}
    assert not planner_params & {id(p) for p in robot.parameters()}
    cloud = torch.randn(4, 2800) * 10
    q = robot(cloud)
    assert q.shape == (4, 3)
    cur, goal = torch.zeros(4, 2), torch.ones(4, 2)
    with torch.no_grad():
        ref = net.planner.eval()(codec.eval()(net.encoder(cloud)), cur, goal)
        got = server.eval()(q, cur, goal)
    assert np.allclose(got.numpy(), ref.numpy(), atol=1e-4)


def test_exported_robot_is_the_encoder_and_codec_encoder(tiny):
    from tasknet_edge.planning.export import robot_for_export
    from tasknet_edge.planning.nets import EmbeddingCodec
    from tasknet_edge.recipes import get_recipe

    net, _ = get_recipe(str(tiny / "tiny.py")).load_task_net()
    codec = EmbeddingCodec(4, hidden=8).eval()
    cloud = torch.rand(5, 2800) * 40 - 20
    robot = robot_for_export(net, codec)
    with torch.no_grad():
        assert torch.allclose(robot(cloud), codec.encoder(net.encoder(cloud)), atol=1e-5)
    # the scaling is folded into weights: only Linear, PReLU and Tanh (ops the Edge TPU maps)
    assert {type(m).__name__ for m in robot} == {"Linear", "PReLU", "Tanh"}


def test_exported_server_samples_dropout(tiny, tmp_path):
    """MPNet replans with dropout on: the ONNX server must sample (an exported nn.Dropout runs as the identity
    in ONNX Runtime, and a deterministic server replans the same failed path)."""
    import onnxruntime as ort

    from tasknet_edge.planning.export import export_server
    from tasknet_edge.planning.nets import EmbeddingCodec
    from tasknet_edge.recipes import get_recipe

    net, _ = get_recipe(str(tiny / "tiny.py")).load_task_net()
    path = export_server(net, EmbeddingCodec(3, hidden=8).eval(), tmp_path / "server.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {"message": np.zeros((64, 3), np.int8), "current": np.zeros((64, 2), np.float32),
            "goal": np.full((64, 2), 5.0, np.float32)}
    a, b = sess.run(None, feed)[0], sess.run(None, feed)[0]
    assert not np.allclose(a, b)  # sampled per call and per row
    assert not np.allclose(a[0], a[1])


@pytest.mark.slow
def test_serve_and_robot_plan_a_split_over_loopback(tiny, tmp_path):
    """tasknet serve RUN answers a robot's obstacle message and step requests with the exported server half;
    tasknet robot RUN plans a split's first problems over tcp/127.0.0.1 and reports success, cost, bytes."""
    import os
    import signal
    import subprocess
    import sys

    from tasknet_edge.link.bench import free_port

    out = tmp_path / "runs"
    res = CliRunner().invoke(main, ["train", str(tiny / "tiny.py"), "--scheme", "tasknet,uncompressed", "--z", "2",
                                    "--epochs", "1", "--jobs", "1", "--out", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    run = out / "tasknet_z2_lam0.01"
    assert CliRunner().invoke(main, ["export", str(run)], catch_exceptions=False).exit_code == 0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cli = [sys.executable, "-c", "import sys; from tasknet_edge.cli.main import main; main()"]
    server = subprocess.Popen([*cli, "serve", str(run), "--listen", endpoint, "--duration", "120"], env=os.environ,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        robot = subprocess.run([*cli, "robot", str(run), "--split", "unseen", "--limit", "4", "--connect", endpoint,
                                "--timeout", "20", "--json"], env=os.environ, capture_output=True, text=True,
                               timeout=120)
        assert robot.returncode == 0, robot.stderr
        r = json.loads(robot.stdout)
        assert r["problems"] == 4 and r["environments"] == 2 and r["message_bytes"] == 2 and r["resends"] == 0
        assert 0.0 <= r["success_rate"] <= 1.0 and r["loop"]["samples"] == 2 and r["bytes_in"] > 0
        assert r["requests"] > 2 and r["bytes_out"] > r["requests"] * 16  # side inputs of every open problem
        table = CliRunner().invoke(main, ["robot", str(run), "--limit", "1", "--connect", endpoint],
                                   catch_exceptions=False)  # in this process: a second interpreter costs seconds
        assert table.exit_code == 0 and "success" in table.output and "uplink" in table.output, table.output
    finally:
        server.send_signal(signal.SIGINT)
        served = server.communicate(timeout=30)[0]
    import re

    second = int(re.search(r"in (\d+) requests", table.output).group(1))
    assert server.returncode == 0 and f"answered {r['requests'] + second} planning requests" in served, served
    assert "dropped: {}" in served
    # bad input is refused before anything connects: in this process (a subprocess each cost seconds)
    for bad, why in ((["--limit", "0"], "--limit 0"), (["--connect", "tcp/10.1.2.3:7447"], "loopback only"),
                     (["--split", "test"], "invalid choice"), (["--connect", endpoint], "no codec")):
        target = out / "uncompressed" if why == "no codec" else run
        res = CliRunner().invoke(main, ["robot", str(target), *bad], catch_exceptions=False)
        errors = [ln for ln in res.output.strip().splitlines() if ln.startswith("error")]
        assert res.exit_code == 2 and len(errors) == 1 and why in errors[0] and "Traceback" not in res.output, \
            res.output
