"""Deploying an mpnet2d point at the embedding cut, and planning with the deployed pair.

* robot: MPNet's obstacle encoder + the codec's encoder as a full-integer int8 TFLite model (cloud in,
  the int8 message out: TFLite's int8 TANH output is the message grid), calibrated on training clouds
  and checked by the **emulated** Edge TPU compiler (every op must map);
* server: the codec's decoder + MPNet's planner as ONNX with three inputs (message, current, goal), the
  side inputs given by the server; dropout is sampled in the graph at run time, as MPNet plans with it.

:func:`export_point` writes both into a directory with ``export.json`` (hashes, the emulated report,
message agreement with PyTorch) and plans every test split with the deployed pair beside PyTorch.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import UserError
from .envs import BOUND
from .nets import MESSAGE_SCALE, EmbeddingCodec, MPNet


def robot_for_export(net: MPNet, codec: EmbeddingCodec) -> nn.Sequential:
    """Encoder + codec encoder as one plain MLP; the 1/20 input scaling folded into the first layer's
    weights (a DIV op would not map to the Edge TPU)."""
    layers = copy.deepcopy(list(net.encoder.net) + list(codec.encoder))
    with torch.no_grad():
        layers[0].weight /= BOUND
    return nn.Sequential(*layers).eval()


class SampledDropout(nn.Module):
    """Dropout written as its own random mask (ONNX RandomUniformLike), so the exported planner samples
    as MPNet's does at run time: ONNX Runtime runs an exported Dropout node as the identity even in a
    graph exported in training mode, and a deterministic planner replans the same failed path."""

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * (torch.rand_like(x) >= self.p).to(x.dtype) / (1.0 - self.p)


def with_sampled_dropout(module: nn.Module) -> nn.Module:
    """A copy of ``module`` with every nn.Dropout replaced by :class:`SampledDropout` of the same rate."""
    out = copy.deepcopy(module)
    for m in list(out.modules()):
        for child_name, child in list(m.named_children()):
            if isinstance(child, nn.Dropout):
                setattr(m, child_name, SampledDropout(child.p))
    return out.eval()


class _Server(nn.Module):
    def __init__(self, net: MPNet, codec: EmbeddingCodec):
        super().__init__()
        self.decoder, self.planner = codec.decoder, with_sampled_dropout(net.planner)

    def forward(self, message: torch.Tensor, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.planner(self.decoder(message.to(torch.float32) / MESSAGE_SCALE), current, goal)


def export_server(net: MPNet, codec: EmbeddingCodec, path: Path) -> Path:
    """The server half as ONNX: inputs message (int8, N x Z), current and goal (N x 2); output next (N x 2)."""
    z = codec.z
    ex = (torch.zeros(2, z, dtype=torch.int8), torch.zeros(2, 2), torch.zeros(2, 2))
    torch.onnx.export(_Server(net, codec), ex, str(path), dynamo=False, opset_version=17,
                      input_names=["message", "current", "goal"], output_names=["next"],
                      dynamic_axes={k: {0: "batch"} for k in ("message", "current", "goal", "next")},
                      do_constant_folding=False)
    return path


def tflite_messages(path: Path, clouds: np.ndarray) -> np.ndarray:
    from ..export.runtime import _interpreter_module

    mod = _interpreter_module()
    kw: dict[str, Any] = {"model_path": str(path), "num_threads": 1}
    if getattr(mod, "OpResolverType", None) is not None:  # the built-in kernels, as the robot runtime uses
        kw["experimental_op_resolver_type"] = mod.OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES
    it = mod.Interpreter(**kw)
    it.allocate_tensors()
    inp, out = it.get_input_details()[0], it.get_output_details()[0]
    s_in, z_in = inp["quantization"]
    s_out, z_out = out["quantization"]
    msgs = []
    for x in clouds.reshape(len(clouds), -1):
        q = np.clip(np.round(x / s_in + z_in), -128, 127).astype(np.int8) if inp["dtype"] == np.int8 else x
        it.set_tensor(inp["index"], q[None].astype(inp["dtype"]))
        it.invoke()
        y = it.get_tensor(out["index"])[0].astype(np.float32)
        msgs.append(np.clip(np.round((y - z_out) * s_out * MESSAGE_SCALE), -128, 127))  # on the message grid
    return np.stack(msgs).astype(np.int8)


def load_codec(run_dir: Path, task_sha256: str) -> EmbeddingCodec:
    """The codec of a trained point, checked against its recorded hash and the task model it was made for."""
    from tasknet_edge.store.artifacts import load_checkpoint, read_json

    m = read_json(run_dir / "metrics.json", "run metrics")
    ck = load_checkpoint(run_dir / "codec.pt", "codec checkpoint", sha256=m.get("codec_sha256"))
    if ck.get("task_model_sha256") != task_sha256:
        raise UserError(f"{run_dir}/codec.pt was trained around another task model; retrain it")
    codec = EmbeddingCodec(int(ck["config"]["z"]), hidden=int(ck["config"]["hidden"]))
    codec.load_state_dict(ck["state_dict"])
    return codec.eval()


def is_planning_run(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a point of a planning recipe (its metrics name planning success)."""
    import json

    try:
        return json.loads((run_dir / "metrics.json").read_text()).get("task_metric") == "planning_success"
    except (OSError, ValueError, AttributeError):
        return False  # the generic export reports what is wrong with the run


def export_point(run_dir: str | Path, out_dir: str | Path, *, home: Path | None = None, log=print) -> dict[str, Any]:
    """Export the mpnet2d point in ``run_dir`` and plan its test splits with the deployed pair."""
    import onnxruntime as ort

    from tasknet_edge.check import check_model
    from tasknet_edge.store.artifacts import read_json, sha256_file, write_json

    from ..export.tflite_export import torch_to_int8_tflite
    from ..recipes import get_recipe
    from . import train as T

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    m = read_json(run_dir / "metrics.json", "run metrics")
    if m.get("task_metric") != "planning_success" or m.get("z") is None:
        raise UserError(f"{run_dir} is not a trained mpnet2d codec point (an uncompressed point has no codec)")
    recipe = get_recipe(read_json(run_dir / "manifest.json", "run manifest")["config"]["recipe"])
    if not hasattr(recipe, "load_task_net"):
        raise UserError(f"{run_dir} was trained with recipe {recipe.name!r}, not a planning recipe")
    net, info = recipe.load_task_net(home)
    codec = load_codec(run_dir, info["state_sha256"])
    T.set_dropout(net.planner, recipe.plan_dropout)  # the server samples at the rate the planner is scored with
    splits, _ = recipe.planning_data(home, log=log)
    t0 = time.time()
    out_dir.mkdir(parents=True, exist_ok=True)
    robot = robot_for_export(net, codec)
    calib = splits["train"].clouds[:200]
    calib = calib.reshape(len(calib), -1).astype(np.float32)
    robot_path = torch_to_int8_tflite(robot, calib, out_dir / "robot_int8.tflite")
    rep = check_model(robot_path).to_dict()
    server_path = export_server(net, codec, out_dir / "server.onnx")
    z = codec.z
    sess = ort.InferenceSession(str(server_path), providers=["CPUExecutionProvider"])

    def onnx_step(msg: np.ndarray, cur: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return sess.run(None, {"message": msg.astype(np.int8), "current": cur.astype(np.float32),
                               "goal": goal.astype(np.float32)})[0]
    export_seconds = time.time() - t0
    step = recipe.plan_step(net.planner)
    res: dict[str, Any] = {}
    agree = []
    for s in ("seen", "unseen", "ood"):
        q_dep = tflite_messages(robot_path, splits[s].clouds)
        with torch.no_grad():
            q_pt = codec.message(T.embed(net.encoder, splits[s].clouds)).numpy()
        agree.append(np.abs(q_dep.astype(int) - q_pt.astype(int)))
        dep = T.evaluate(onnx_step, q_dep, splits[s], loop=recipe.loop)
        with torch.no_grad():
            pt = T.evaluate(step, codec.decode(torch.as_tensor(q_pt)).numpy(), splits[s], loop=recipe.loop)
        res[s] = {"deployed_success": dep["success_rate"], "pytorch_success": pt["success_rate"],
                  "deployed_cost_ratio": dep["cost_ratio"], "pytorch_cost_ratio": pt["cost_ratio"],
                  "problems": dep["problems"]}
        log(f"{s}: deployed success {dep['success_rate']:.4f} (robot int8 TFLite -> bytes -> server ONNX), "
            f"PyTorch {pt['success_rate']:.4f}")
    diff = np.concatenate([a.ravel() for a in agree])
    report = {"recipe": recipe.name, "run": str(run_dir), "z": z, "scheme": m["scheme"], "cut": "embedding",
              "robot_tflite": robot_path.name, "robot_tflite_sha256": sha256_file(robot_path),
              "server_onnx": server_path.name, "server_onnx_sha256": sha256_file(server_path),
              "server_inputs": ["message (int8, from the robot)", "current (server side input)",
                                "goal (server side input)"],
              "edgetpu_emulated": {k: rep[k] for k in ("emulated", "verdict", "ops_total", "ops_on_edgetpu",
                                                       "ops_on_cpu", "param_bytes", "on_chip_param_bytes",
                                                       "cpu_ops")},
              "message_agreement": {"exact_fraction": float((diff == 0).mean()), "mean_abs_steps": float(diff.mean()),
                                    "max_abs_steps": int(diff.max())},
              "planning": res, "loop": recipe.loop_kwargs, "plan_dropout": recipe.plan_dropout,
              "export_seconds": export_seconds}
    write_json(out_dir / "export.json", report)
    log(f"robot {robot_path} ({rep['ops_on_edgetpu']}/{rep['ops_total']} ops mapped, emulated Edge TPU check, "
        f"verdict {rep['verdict']}), server {server_path}; bytes equal to PyTorch "
        f"{100 * report['message_agreement']['exact_fraction']:.2f}%")
    return report
