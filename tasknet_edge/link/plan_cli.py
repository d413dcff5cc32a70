"""``tasknet serve RUN`` and ``tasknet robot RUN`` for a planning run (mpnet2d): the deployed pair over the link.

* ``tasknet serve RUN``: the run's exported server half (``server.onnx``: the codec's decoder and MPNet's
  planner, its dropout sampled in the graph) answers every robot's obstacle message and (current, goal)
  step requests with proposed waypoints (:class:`~tasknet_edge.link.plan_service.PlanServer`).
* ``tasknet robot RUN --split unseen --limit N``: for each environment of the split's first N problems the
  robot computes its obstacle message with the exported robot half (``robot_int8.tflite``), sends it once,
  and runs the recipe's planning loop itself (collision checks, contraction, replanning, shortcut, best
  of K), asking the server for every proposed waypoint; it prints success, cost relative to the exact
  expert and bytes each way (``--json``: the report as JSON).  The split's obstacles are the robot's own.

Both ends find the export in ``RUN/export_edgetpu/`` (``tasknet export RUN``), check its files' SHA-256
against its ``export.json`` and derive the frame's codec id from the run's task model and codec hashes.
Planning runs on loopback only (tcp/127.0.0.1); every wait is bounded (``--timeout`` per request, at
most 1 + 2 sends).  Bad input: one error line, exit code 2; a server that does not answer: exit code 1.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.errors import UserError
from tasknet_edge.link import ArgParser, frame
from tasknet_edge.link.transport import DEFAULT_ENDPOINT, check_endpoint, check_robot_id, is_loopback
from tasknet_edge.store.artifacts import read_json, sha256_file

EXPORT_DIR = "export_edgetpu"
SPLITS = ("valid", "seen", "unseen", "ood")


def is_planning_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds a point of a planning recipe (its metrics name planning success)."""
    try:
        return json.loads((Path(run_dir) / "metrics.json").read_text()).get("task_metric") == "planning_success"
    except (OSError, ValueError, AttributeError):
        return False  # the classifier link reports what is wrong with the run


def planning_run_arg(args: list[str]) -> bool:
    """Whether the command line's run argument (its first non-option word) is a planning run."""
    return any(is_planning_run(a) for a in args[:1] if not a.startswith("-"))


def load_export(run_dir: str, files: tuple[str, ...]) -> tuple[dict[str, Any], dict[str, Any], Path, int]:
    """A planning run's metrics, its export report, the export folder and the codec id; ``files``
    (keys of the report: ``robot_tflite``, ``server_onnx``) checked against their recorded SHA-256."""
    run = Path(run_dir)
    m = read_json(run / "metrics.json", "run metrics")
    if m.get("z") is None or not m.get("codec_sha256"):
        raise UserError(f"{run_dir} is an uncompressed planning point: it has no codec to send over the link")
    out = run / EXPORT_DIR
    if not (out / "export.json").is_file():
        raise UserError(f"{run_dir} has no {EXPORT_DIR}/export.json: run 'tasknet export {run_dir}' first")
    rep = read_json(out / "export.json", "export report")
    for key in files:
        name = rep.get(key)
        if not isinstance(name, str) or "/" in name or not (out / name).is_file():
            raise UserError(f"{out}/export.json names no {key} file in {out}")
        if sha256_file(out / name) != rep.get(f"{key}_sha256"):
            raise UserError(f"{out / name} does not match the SHA-256 in {out}/export.json; export the run again")
    return m, rep, out, frame.codec_id(m["task_model"], m["codec_sha256"])


def _check_loopback(endpoint: str) -> str:
    check_endpoint(endpoint)
    if not endpoint.startswith("tcp/") or not is_loopback(endpoint):
        raise UserError(f"planning runs on loopback only: {endpoint!r} is not tcp/127.0.0.1:PORT")
    return endpoint


def onnx_step(path: Path, threads: int = 1) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The exported server half as a planning step: (messages (n, Z) int8, current, goal) -> next (n, 2)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def step(msg: np.ndarray, cur: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return sess.run(None, {"message": msg.astype(np.int8), "current": cur.astype(np.float32),
                               "goal": goal.astype(np.float32)})[0]
    return step


def serve_plans(run_dir: str, *, listen: str = DEFAULT_ENDPOINT, duration_s: float | None = None,
                max_robots: int = 256, queue_limit: int = 64, tag_key_file: str | None = None, threads: int = 1,
                say: Callable[[str], None] = lambda s: print(s, flush=True)) -> dict[str, Any]:
    """Serve a planning run's exported server half on ``listen`` until SIGINT/SIGTERM or ``duration_s``."""
    from tasknet_edge.link.deploy import read_tag_key
    from tasknet_edge.link.plan_service import PlanServer
    from tasknet_edge.link.server import serve_until_stopped
    from tasknet_edge.link.transport import open_session

    if duration_s is not None and not duration_s > 0:
        raise UserError(f"--duration {duration_s} must be > 0 seconds")
    if threads < 1:
        raise UserError(f"--threads {threads} must be >= 1")
    _check_loopback(listen)
    m, rep, out, cid = load_export(run_dir, ("server_onnx",))
    tag_key = read_tag_key(tag_key_file)
    step = onnx_step(out / rep["server_onnx"], threads)
    step(np.zeros((1, int(m["z"])), np.int8), np.zeros((1, 2)), np.zeros((1, 2)))  # warm up before robots are timed
    session = open_session(listen=(listen,))
    try:
        server = PlanServer(session, cid, int(m["z"]), step, max_robots=max_robots, queue_limit=queue_limit,
                            tag_key=tag_key)
    except ValueError as e:
        session.close()
        raise UserError(str(e)) from None
    say(f"serving planning run {run_dir} ({out / rep['server_onnx']}, codec {cid:03x}, Z={m['z']} B obstacle "
        f"messages) on {listen}{', tags required' if tag_key else ''}")
    t0 = serve_until_stopped(server, session, duration_s)
    snap = {**dict(server.stats), "errors": dict(server.errors), "uptime_s": time.perf_counter() - t0}
    say(f"answered {snap.get('answered', 0)} planning requests; dropped: {json.dumps(snap['errors'])}")
    return snap


def _split(run_dir: str, split: str, limit: int | None) -> tuple[Any, Any]:
    """The run's recipe and the split's first ``limit`` problems (the training environment's data)."""
    from tasknet_edge.recipes import get_recipe

    rec = get_recipe(read_json(Path(run_dir) / "manifest.json", "run manifest")["config"]["recipe"])
    sp = rec.planning_data(log=lambda _m: None)[0][split]
    return rec, sp.head(limit) if limit else sp


def run_plan_robot(run_dir: str, *, split: str = "unseen", limit: int | None = None, connect: str = DEFAULT_ENDPOINT,
                   robot_id: str | None = None, timeout_s: float = 10.0, tag_key_file: str | None = None,
                   say: Callable[[str], None] = print) -> dict[str, Any]:
    """Plan the split's first ``limit`` problems over the link (the module docstring); returns the report."""
    from tasknet_edge.link.deploy import read_tag_key
    from tasknet_edge.link.plan_service import PlanClient
    from tasknet_edge.link.transport import open_session
    from tasknet_edge.planning.export import tflite_messages
    from tasknet_edge.planning.planner import Loop, plan_batch

    if split not in SPLITS:
        raise UserError(f"--split {split!r}: a planning run's splits are {', '.join(SPLITS)}")
    if not timeout_s > 0:
        raise UserError(f"--timeout {timeout_s} must be > 0 seconds")
    _check_loopback(connect)
    robot_id = check_robot_id(robot_id or f"robot-{os.getpid()}")
    m, rep, out, cid = load_export(run_dir, ("robot_tflite",))
    tag_key = read_tag_key(tag_key_file)
    rec, sp = _split(run_dir, split, limit)
    envs = np.unique(sp.env)
    msgs = dict(zip(envs.tolist(), tflite_messages(out / rep["robot_tflite"], sp.clouds[envs]), strict=True))
    say(f"robot {robot_id}: {len(sp)} {split} problems in {len(envs)} environments -> {connect} "
        f"(codec {cid:03x}, Z={m['z']} B obstacle messages, K={rec.loop.samples} plans a problem)")
    session = open_session(connect=(connect,))
    client = PlanClient(session, robot_id, cid, timeout_s=timeout_s, tag_key=tag_key)
    ok, first, ratio = np.zeros(len(sp), bool), np.zeros(len(sp), bool), np.full(len(sp), np.nan)
    t0 = time.perf_counter()
    try:
        for e in envs:
            idx = np.nonzero(sp.env == e)[0]
            client.send_obstacle(msgs[int(e)].tobytes())
            r = plan_batch(client.step, np.zeros((len(idx), 1)), sp.start[idx], sp.goal[idx], sp.lo[sp.env[idx]],
                           sp.hi[sp.env[idx]], Loop(**{**rec.loop_kwargs, "seed": int(e)}))
            ok[idx], first[idx], ratio[idx] = r.success, r.first_success, r.cost / sp.cost[idx]
    finally:
        client.close()
        session.close()
    elapsed, st, n = time.perf_counter() - t0, client.stats, len(sp)
    return {"run": str(run_dir), "split": split, "problems": n, "environments": len(envs), "robot_id": robot_id,
            "connect": connect, "codec_id": f"{cid:03x}", "message_bytes": int(m["z"]),
            "robot_model": rep["robot_tflite"], "loop": rec.loop_kwargs, "plan_dropout": rec.plan_dropout,
            "success_rate": float(ok.mean()), "first_plan_success": float(first.mean()),
            "cost_ratio": float(np.nanmean(ratio[ok])) if ok.any() else None,
            "requests": st["frames_out"], "resends": st["resends"], "bytes_out": st["bytes_out"],
            "bytes_in": st["bytes_in"], "bytes_out_per_problem": st["bytes_out"] / n,
            "bytes_in_per_problem": st["bytes_in"] / n, "elapsed_s": elapsed, "tagged": tag_key is not None}


def format_plan_report(r: dict[str, Any]) -> str:
    """The report's headline figures as a few aligned lines."""
    cost = "-" if r["cost_ratio"] is None else f"{r['cost_ratio']:.3f} x the expert's (successful problems)"
    rows = [("success", f"{100 * r['success_rate']:.1f}% of {r['problems']} {r['split']} problems "
                        f"(first plans {100 * r['first_plan_success']:.1f}%)"),
            ("cost", cost),
            ("uplink", f"{r['bytes_out']} B in {r['requests']} requests ({r['bytes_out_per_problem']:.0f} B a problem; "
                       f"{r['environments']} x {r['message_bytes']} B obstacle messages; {r['resends']} resent)"),
            ("downlink", f"{r['bytes_in']} B ({r['bytes_in_per_problem']:.0f} B a problem)"),
            ("time", f"{r['elapsed_s']:.2f} s ({1000 * r['elapsed_s'] / r['problems']:.0f} ms a problem, loopback)")]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def serve_main(argv: list[str]) -> int:
    p = ArgParser(prog="tasknet serve", description="Serve a planning run's exported server half: proposed "
                  "waypoints for robots' obstacle messages and (current, goal) step requests.")
    p.add_argument("run_dir", help="a trained, exported planning run (e.g. an mpnet2d codec point)")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"loopback endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: on SIGINT)")
    p.add_argument("--max-robots", type=int, default=256, help="obstacle messages kept at most (default 256)")
    p.add_argument("--queue-limit", type=int, default=64, help="requests queued at most (default 64)")
    p.add_argument("--tag-key-file", default=None, help="require frames tagged with this shared key (16-64 bytes)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    a = p.parse_args(argv)
    try:
        serve_plans(a.run_dir, listen=a.listen, duration_s=a.duration, max_robots=a.max_robots,
                    queue_limit=a.queue_limit, tag_key_file=a.tag_key_file, threads=a.threads)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def robot_main(argv: list[str]) -> int:
    from tasknet_edge.link.plan_service import PlanTimeout

    p = ArgParser(prog="tasknet robot", description="Plan a split's problems over the link with a planning "
                  "run's exported robot half, the collision checks on the robot.",
                  epilog="exit codes: 0 planned; 1 the server did not answer; 2 bad input")
    p.add_argument("run_dir", help="a trained, exported planning run (e.g. an mpnet2d codec point)")
    p.add_argument("--split", default="unseen", choices=SPLITS, help="the run's problems to plan (default unseen)")
    p.add_argument("--limit", type=int, default=None, help="the split's first N problems only")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"server endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--robot-id", default=None, help="this robot's name in key expressions (default robot-<pid>)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each answer (default 10; "
                   "a request is sent at most 3 times)")
    p.add_argument("--tag-key-file", default=None, help="tag every frame with this shared key (16-64 bytes)")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of the table")
    a = p.parse_args(argv)
    try:
        if a.limit is not None and a.limit < 1:
            raise UserError(f"--limit {a.limit} must be >= 1")
        r = run_plan_robot(a.run_dir, split=a.split, limit=a.limit, connect=a.connect, robot_id=a.robot_id,
                           timeout_s=a.timeout, tag_key_file=a.tag_key_file,
                           say=(lambda s: print(s, file=sys.stderr)) if a.json else print)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except PlanTimeout as e:
        print(f"error: {e} (is 'tasknet serve {a.run_dir} --listen {a.connect}' running?)", file=sys.stderr)
        return 1
    print(json.dumps(r, indent=2) if a.json else format_plan_report(r))
    return 0
