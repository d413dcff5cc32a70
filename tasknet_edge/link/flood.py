"""Hostile peers against a real server, on loopback only: does a legitimate robot keep its service?

One ``python -m tasknet_edge.link.server`` process (default limits) on ``tcp/127.0.0.1:<free port>``; one
legitimate robot (a :class:`~tasknet_edge.link.bench.SimRobot` in its own process, replaying the run's
real messages and checking every answer against the class the server model gives those bytes offline);
one attacker process with its own Zenoh session.  Each scenario runs the robot for ``duration_s`` while
the attacker, started half a second in, sends at most ``frames`` frames (and stops at the phase's end):

- ``none``: no attacker (the robot's own rate and latency, measured in the same run).
- ``fresh-epochs``: valid frames of the deployment's codec, each on a new epoch of one robot id
  (``tasknet/flood/<n>/in``): once 8,155 "robots" that filled the server's queue.
- ``fresh-robots``: as above, each on a new robot id.
- ``wildcard``: valid frames on ``tasknet/*/*/in`` for every sequence number (once answered on the
  wildcard out key, reaching every robot), and forged results on ``tasknet/*/*/out``.

Figures per scenario: the robot's answered messages/s, p50/p99 latency, answers unlike the offline class
(``mismatched``) and results it refused (``suspect``), the attacker's frames and rate, the server's drops
by kind.  Bounded: every process has a deadline; nothing listens beyond 127.0.0.1.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.errors import UserError
from tasknet_edge.link import frame

SCENARIOS = ("none", "fresh-epochs", "fresh-robots", "wildcard")


def _attacker(conn: Any, spec: dict[str, Any]) -> None:
    """The attacker process: open a session, report ready, wait for go, send, report what it sent."""
    from tasknet_edge.link.transport import open_session

    session = open_session(connect=(spec["endpoint"],))
    codec, z, kind, limit = spec["codec"], spec["z"], spec["scenario"], spec["frames"]
    rng = np.random.default_rng(0)
    bodies = [rng.integers(-128, 128, z, dtype=np.int8).tobytes() for _ in range(256)]
    forged = frame.class_results(np.eye(10)[[9]])[0]
    sent, t0 = 0, None
    try:
        conn.send("ready")
        if conn.poll(120) and conn.recv() == "go":
            t0 = time.perf_counter()
            end = t0 + spec["max_s"]
            put = session.put
            while sent < limit and (sent % 512 or time.perf_counter() < end):
                k = sent
                if kind == "fresh-epochs":
                    put(f"tasknet/flood/{k:08x}/in", frame.encode(codec, k, [bodies[k % 256]]))
                elif kind == "fresh-robots":
                    put(f"tasknet/f{k:07x}/{k:08x}/in", frame.encode(codec, k, [bodies[k % 256]]))
                else:  # wildcard: a frame for every sequence number, and forged answers to them
                    put("tasknet/*/*/in", frame.encode(codec, k, [bodies[k % 256]]))
                    put("tasknet/*/*/out", frame.encode(codec, k, [forged]))
                sent += 1
        seconds = time.perf_counter() - t0 if t0 is not None else 0.0
        conn.send({"frames": sent * (2 if kind == "wildcard" else 1), "seconds": seconds})
    finally:
        session.close()


class Attacker:
    """An attacker process started ahead of its scenario (spawned, so its imports do not delay the attack)."""

    def __init__(self, endpoint: str, codec: int, z: int, scenario: str, frames: int, max_s: float):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # never fork a process that has Zenoh's threads
        self.conn, there = ctx.Pipe()
        spec = {"endpoint": endpoint, "codec": codec, "z": z, "scenario": scenario, "frames": frames, "max_s": max_s}
        self.proc = ctx.Process(target=_attacker, args=(there, spec), daemon=True)
        self.proc.start()
        if not self.conn.poll(120) or self.conn.recv() != "ready":
            self.stop()
            raise UserError(f"the attacker process did not start (exit code {self.proc.exitcode})")

    def go(self) -> None:
        self.conn.send("go")

    def result(self, timeout_s: float) -> dict[str, Any]:
        try:
            got = self.conn.recv() if self.conn.poll(timeout_s) else {}
        finally:
            self.stop()
        return got

    def stop(self) -> None:
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


def _drops(before: dict[str, Any], after: dict[str, Any]) -> dict[str, int]:
    b, a = before.get("errors", {}), after.get("errors", {})
    return {k: int(v) - int(b.get(k, 0)) for k, v in a.items() if int(v) - int(b.get(k, 0))}


def bench_flood(export_dir: Path, payloads: list[bytes], expected: np.ndarray, codec: int, *,
                scenarios: tuple[str, ...] = SCENARIOS, frames: int = 300_000, duration_s: float = 10.0,
                window: int = 8, rate_hz: float | None = None, server_args: tuple[str, ...] = (),
                say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``scenarios`` (see the module docstring) against one fresh server; returns the results."""
    import tempfile

    from tasknet_edge.link.bench import ServerProcess, _phase, free_port

    unknown = sorted(set(scenarios) - set(SCENARIOS))
    if unknown or not scenarios:
        raise UserError(f"unknown scenario(s) {', '.join(unknown) or '(none given)'}; valid: {', '.join(SCENARIOS)}")
    if not 1 <= frames <= 10_000_000 or not 2 <= duration_s <= 120 or not 1 <= window <= 4096:
        raise UserError("need 1..10,000,000 attack frames, 2..120 s per scenario and a window of 1..4096")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    z = len(payloads[0])
    results: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tasknet-bench-flood-") as tmp:
        server = ServerProcess(export_dir, endpoint, Path(tmp) / "stats.json", server_args,
                               lifetime_s=len(scenarios) * (duration_s + 60) + 120)
        server.start()
        say(f"server pid {server.proc.pid} on {endpoint}")  # type: ignore[union-attr]
        try:
            for name in scenarios:
                attacker = None if name == "none" else Attacker(endpoint, codec, z, name, frames, duration_s - 0.5)
                before = server.stats()
                events = {0.5: attacker.go} if attacker else {}
                res = _phase(f"flood:{name}", endpoint, codec, payloads, expected, 1, duration_s, window=window,
                             procs=1, rate_hz=rate_hz, server_events=events, drain_s=3.0, say=say)
                sent = attacker.result(60) if attacker else {}
                time.sleep(0.6)  # the server rewrites its stats twice a second
                after = server.stats()
                robot = {k: res[k] for k in ("messages_per_s", "latency_ms_p50", "latency_ms_p99", "answered",
                                             "submitted", "mismatched", "duplicated", "resent", "lost")}
                results.append({"scenario": name, "robot": robot, "attack_frames": sent.get("frames", 0),
                                "attack_seconds": sent.get("seconds", 0.0),
                                "attack_frames_per_s": (sent["frames"] / sent["seconds"]
                                                        if sent.get("seconds") else 0.0),
                                "server_drops": _drops(before, after),
                                "server_high_water": after.get("high_water", {})})
                say(f"  {name}: robot {robot['messages_per_s']:.0f} msg/s, p99 {robot['latency_ms_p99'] or 0:.1f} ms, "
                    f"{robot['mismatched']} mismatched; attacker {sent.get('frames', 0)} frames")
        finally:
            totals = server.stop()
    base = next((r for r in results if r["scenario"] == "none"), None)
    for r in results:
        if base and base["robot"]["messages_per_s"]:
            r["rate_vs_no_attack"] = r["robot"]["messages_per_s"] / base["robot"]["messages_per_s"]
    return {"export_dir": str(export_dir), "codec_id": f"{codec:03x}", "payload_bytes": z, "endpoint": endpoint,
            "robot_window": window, "robot_rate_hz": rate_hz, "scenario_seconds": duration_s,
            "attack_frames_asked": frames, "scenarios": results, "server": totals, "cpu_count": os.cpu_count(),
            "load_average_at_end": os.getloadavg(), "elapsed_s": time.perf_counter() - t_start,
            "note": "loopback only; one robot process, one attacker process and the server share this machine"}
