"""``tasknet bench link``: many simulated robots against one ``tasknet serve`` process, on loopback only.

The server is a real ``python -m tasknet_edge.link.server`` subprocess on ``tcp/127.0.0.1:<free port>``;
the robots are :class:`~tasknet_edge.link.client.RobotLink` instances spread over a few processes
(``procs``, like robots they do not share an interpreter), each with its own Zenoh session (its own TCP
connection), replaying the run's real messages (robot.tflite on the data split, encoded once).  Phases,
each bounded by ``duration_s``:

- ``saturate``: as fast as each robot's window allows, one message per frame: sustained messages/s.
- ``half``: every robot paced so the total is half the saturated rate: p50/p99 latency under load.
- ``batched``: as ``saturate`` with up to ``batch`` messages per frame: amortised framing bytes.
- ``faults``: half rate, 5% EMULATED loss each way, the server killed (SIGKILL) and restarted, a quarter
  of the robots restarted (new session and epoch; the application resubmits what was unanswered); then
  the robots drain.  Counts lost, duplicated and mismatched results (each result is compared with the
  class the server model gives the same bytes offline).
- ``link``: one robot over an EMULATED link (``link_bps``, ``delay_ms``), unbatched and batched: measured
  messages/s beside the rate the frame format allows on paper, and how busy the emulated link was.
- ``wire``: one robot through a loopback relay that counts TCP stream bytes: Zenoh's framing around ours.
- ``tagged``: as ``saturate`` against a server that requires the shared-key tag (8 B per frame).
"""

from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.errors import UserError
from tasknet_edge.link import frame
from tasknet_edge.link.client import MAX_RTO, RobotLink
from tasknet_edge.link.deploy import read_json, read_tag_key
from tasknet_edge.link.emulator import EmulatedLink
from tasknet_edge.link.transport import open_session
from tasknet_edge.link.wire import wire_phase

WARMUP_S = 0.5  # the first part of a phase is not counted (sessions settle, batches form)
# The faults phase's drain: a message unanswered while no answer at all arrives for this long (several of the
# link's longest resend timeouts, MAX_RTO) is lost; the drain never takes longer than DRAIN_MAX_S
DRAIN_STALL_S, DRAIN_MAX_S = 8 * MAX_RTO, 120.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """``python -m tasknet_edge.link.server`` as a child process, started and killed on demand."""

    def __init__(self, export_dir: Path, endpoint: str, stats_file: Path, extra: tuple[str, ...] = (),
                 lifetime_s: float = 600.0):
        self.cmd = [sys.executable, "-m", "tasknet_edge.link.server", str(export_dir), "--listen", endpoint,
                    "--stats-file", str(stats_file), "--duration", f"{lifetime_s:g}", *extra]
        self.endpoint, self.stats_file = endpoint, stats_file
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.totals: dict[str, Any] = {}

    def start(self, timeout_s: float = 90.0) -> None:
        self.stats_file.unlink(missing_ok=True)
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        ready = threading.Event()
        lines: collections.deque[str] = collections.deque(maxlen=200)  # the server's last log lines

        def read() -> None:
            for line in self.proc.stdout:  # type: ignore[union-attr]
                lines.append(line.rstrip())
                if line.startswith("serving "):
                    ready.set()

        threading.Thread(target=read, daemon=True).start()
        t0 = time.perf_counter()
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.perf_counter() - t0 > timeout_s:
                self.stop()
                raise UserError(f"the server did not start: {' | '.join(list(lines)[-3:]) or 'no output'}")
        self.lines = lines

    def stats(self) -> dict[str, Any]:
        """The running server's latest counts (written twice a second)."""
        try:
            return read_json(self.stats_file, "server stats")
        except UserError:
            return {}

    def _bank(self) -> None:
        s = self.stats()
        for k in ("messages", "frames_in", "bytes_in", "bytes_out", "batches"):
            self.totals[k] = self.totals.get(k, 0) + s.get(k, 0)
        errs = self.totals.setdefault("errors", {})
        for k, v in s.get("errors", {}).items():
            errs[k] = errs.get(k, 0) + v

    def kill(self) -> None:
        """SIGKILL: the server loses everything it had queued."""
        if self.proc is not None and self.proc.poll() is None:
            self._bank()
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)
        self.restarts += 1

    def stop(self) -> dict[str, Any]:
        """SIGTERM and wait; returns the totals over every incarnation."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self._bank()
        self.proc = None
        return self.totals


class SimRobot:
    """One simulated robot: an application that submits messages in order, maybe paced, and checks every
    answer against the expected class; its link can be restarted (the application's state survives)."""

    def __init__(self, name: str, endpoint: str, codec: int, payloads: list[bytes], expected: np.ndarray, *,
                 window: int, batch: int, rate_hz: float | None, loss: float, seed: int,
                 tag_key: bytes | None = None):
        self.name, self.endpoint, self.codec = name, endpoint, codec
        self.payloads, self.expected = payloads, expected
        self.window, self.batch, self.rate_hz, self.loss, self.seed = window, batch, rate_hz, loss, seed
        self.tag_key = tag_key
        self.session = open_session(connect=(endpoint,))
        self.link = self._new_link()
        self.offset = seed * 7919 % len(payloads)  # robots start at different inputs
        self.submitted = 0
        self.outstanding: dict[int, int] = {}  # app id -> input index
        self.redo: list[int] = []  # app ids to resubmit after a restart
        self.delivered: set[int] = set()
        self.latencies: list[tuple[float, float]] = []  # (time answered, latency)
        self.duplicates = self.mismatched = self.restarts = 0
        self.next_at = time.perf_counter()
        self.retired: list[RobotLink] = []

    def _new_link(self) -> RobotLink:
        links = [EmulatedLink(None, 0.0, self.loss, self.seed * 2 + k) for k in (0, 1)]
        return RobotLink(self.session, self.name, self.codec, window=self.window, batch=self.batch,
                         tag_key=self.tag_key, uplink=links[0], downlink=links[1])

    def restart(self) -> None:
        """The robot process dies and comes back: new session, new epoch, unanswered work resubmitted."""
        self.link.close()
        self.retired.append(self.link)
        self.session.close()
        self.session = open_session(connect=(self.endpoint,))
        self.link = self._new_link()
        self.redo = sorted(self.outstanding)
        self.restarts += 1

    def step(self, now: float, submitting: bool) -> bool:
        busy = False
        # what a restart left unanswered is resubmitted first, during the drain too (else it is counted lost)
        while self.link.can_submit() and (self.redo or (submitting and (self.rate_hz is None or now >= self.next_at))):
            if self.redo:
                app = self.redo.pop(0)
            else:
                app = self.submitted
                self.submitted += 1
                self.outstanding[app] = (self.offset + app) % len(self.payloads)
            self.link.submit(self.payloads[self.outstanding[app]], app)
            busy = True
            if self.rate_hz is not None:
                self.next_at = max(self.next_at + 1 / self.rate_hz, now - 0.05)
        for d in self.link.poll():
            busy = True
            app = d.context
            if app in self.delivered:
                self.duplicates += 1
                continue
            idx = self.outstanding.pop(app, None)
            if idx is None or frame.read_class_result(d.result)[0] != self.expected[idx]:
                self.mismatched += 1
            self.delivered.add(app)
            self.latencies.append((now, d.latency_s))
        return busy

    def close(self) -> None:
        self.link.close()
        self.session.close()

    def record(self, t0: float, t1: float) -> dict[str, Any]:
        """What the phase summary needs from this robot (latencies answered within [t0, t1])."""
        return {"latencies": [lat for t, lat in self.latencies if t0 <= t <= t1], "delivered": len(self.delivered),
                "submitted": self.submitted, "outstanding": len(self.outstanding), "duplicates": self.duplicates,
                "mismatched": self.mismatched, "restarts": self.restarts, "stats": self.link_stats()}

    def link_stats(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for link in (*self.retired, self.link):
            for k, v in link.stats.as_dict().items():
                total[k] = total.get(k, 0) + v
        total["emulated_lost"] = sum(lk.uplink.lost + lk.downlink.lost for lk in (*self.retired, self.link))
        return total


def _drive(robots: list[SimRobot], duration_s: float, events: dict[float, Callable[[], None]] | None = None,
           drain_s: float = 0.0) -> tuple[float, float, float]:
    """Run every robot for ``duration_s`` (firing ``events`` at their offsets), then drain (:func:`_drain`)
    with ``drain_s`` as its stall limit; returns the phase's (start, end of submitting, seconds drained)."""
    t0 = time.perf_counter()
    end = t0 + duration_s
    todo = sorted((events or {}).items())
    while (now := time.perf_counter()) < end:
        while todo and now - t0 >= todo[0][0]:
            todo.pop(0)[1]()
            end += time.perf_counter() - now  # robots stood still meanwhile: they get that time back
            now = time.perf_counter()
        busy = False
        for r in robots:
            busy |= r.step(now, True)
        if not busy:
            time.sleep(0.0002)
    stop = time.perf_counter()
    return t0, stop, _drain(robots, drain_s) if drain_s else 0.0


def _drain(robots: list[SimRobot], stall_s: float, max_s: float = DRAIN_MAX_S) -> float:
    """Step the robots, submitting nothing new, until none has a message outstanding, or no answer at all
    has arrived for ``stall_s`` (what is still outstanding then counts as lost), or ``max_s`` have passed.
    Waiting on answers, not a fixed time: under load a restarted server takes seconds to serve again and
    each resend waits out its backed-off timeout.  Returns the seconds drained."""
    t0 = last = time.perf_counter()
    answered = sum(len(r.delivered) for r in robots)
    while any(r.outstanding for r in robots) and (now := time.perf_counter()) - last < stall_s and now - t0 < max_s:
        for r in robots:
            r.step(now, False)
        if (n := sum(len(r.delivered) for r in robots)) > answered:
            answered, last = n, time.perf_counter()
        time.sleep(0.0005)
    return time.perf_counter() - t0


def _summary(records: list[dict[str, Any]], seconds: float, z: int, drained: bool) -> dict[str, Any]:
    """One phase's figures from every robot's record (:meth:`SimRobot.record`)."""
    lat = [v for r in records for v in r["latencies"]]

    def tot(k: str) -> int:
        return sum(r["stats"].get(k, 0) for r in records)

    a = 1e3 * np.asarray(lat) if lat else np.zeros(0)
    sent = tot("messages_sent")
    return {
        "robots": len(records),
        "seconds_counted": seconds,
        "messages_per_s": len(lat) / seconds,
        "latency_ms_p50": float(np.percentile(a, 50)) if len(a) else None,
        "latency_ms_p99": float(np.percentile(a, 99)) if len(a) else None,
        "answered": sum(r["delivered"] for r in records),
        "submitted": sum(r["submitted"] for r in records),
        "frames_sent": tot("frames_sent"),
        "bytes_sent": tot("bytes_sent"),
        "overhead_bytes_per_message": (tot("bytes_sent") - tot("payload_bytes_sent")) / sent if sent else None,
        "payload_bytes": z,
        "resent": tot("resent"),
        "duplicate_results_dropped_by_link": tot("duplicate_results"),
        "emulated_frames_lost": tot("emulated_lost"),
        "lost": sum(r["outstanding"] for r in records) if drained else None,  # only after a drain
        "drain_seconds": max(r["drain_s"] for r in records) if drained else None,
        "duplicated": sum(r["duplicates"] for r in records),
        "mismatched": sum(r["mismatched"] for r in records),
        "robot_restarts": sum(r["restarts"] for r in records),
    }


def _worker(conn: Any, spec: dict[str, Any]) -> None:
    """A process of simulated robots: open their sessions, report ready, start at the agreed wall-clock
    time, run the phase, send back each robot's record."""
    robots = [SimRobot(f"sim{k:03d}", spec["endpoint"], spec["codec"], spec["payloads"], spec["expected"],
                       window=spec["window"], batch=spec["batch"], rate_hz=spec["rate_hz"], loss=spec["loss"],
                       seed=k + 1, tag_key=spec["tag_key"]) for k in spec["ids"]]
    try:
        conn.send("ready")
        start = conn.recv()
        time.sleep(max(0.0, start - time.time()))
        events = {}
        if spec["robot_restart_at"] is not None:
            events[spec["robot_restart_at"]] = lambda: [r.restart() for k, r in zip(spec["ids"], robots, strict=True)
                                                        if k % 4 == 0]
        t0, t1, drained = _drive(robots, spec["duration_s"], events, spec["drain_s"])
        conn.send([{**r.record(t0 + WARMUP_S, t1), "drain_s": drained} for r in robots])
    finally:
        for r in robots:
            r.close()


def _phase(name: str, endpoint: str, codec: int, payloads: list[bytes], expected: np.ndarray, n: int,
           duration_s: float, *, window: int, procs: int, batch: int = 1, rate_hz: float | None = None,
           loss: float = 0.0, server_events: dict[float, Callable[[], None]] | None = None,
           robot_restart_at: float | None = None, drain_s: float = 0.0, tag_key: bytes | None = None,
           say: Callable[[str], None]) -> dict[str, Any]:
    """``n`` simulated robots in ``procs`` processes; ``server_events`` run here at their offsets, every
    fourth robot restarts at ``robot_restart_at``."""
    import multiprocessing as mp

    say(f"phase {name}: {n} robots in {procs} process(es), {duration_s:g} s, window {window}, batch {batch}"
        f"{f', {rate_hz:.0f} msg/s each' if rate_hz else ''}{f', EMULATED loss {loss:g}' if loss else ''}")
    ctx = mp.get_context("spawn")  # never fork a process that has Zenoh's threads
    spec = {"endpoint": endpoint, "codec": codec, "payloads": payloads, "expected": expected, "window": window,
            "batch": batch, "rate_hz": rate_hz, "loss": loss, "duration_s": duration_s, "drain_s": drain_s,
            "robot_restart_at": robot_restart_at, "tag_key": tag_key}
    workers = []
    try:
        for w in range(procs):
            here, there = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(there, {**spec, "ids": list(range(w, n, procs))}), daemon=True)
            proc.start()
            workers.append((proc, here))
        for proc, conn in workers:
            if not conn.poll(120) or conn.recv() != "ready":
                raise UserError(f"a robot process did not start (exit code {proc.exitcode})")
        start = time.time() + 0.2
        for _, conn in workers:
            conn.send(start)
        time.sleep(max(0.0, start - time.time()))
        t0 = time.perf_counter()
        for at, fire in sorted((server_events or {}).items()):
            time.sleep(max(0.0, t0 + at - time.perf_counter()))
            fire()
        records = []
        for proc, conn in workers:
            try:
                if not conn.poll(duration_s + (DRAIN_MAX_S if drain_s else 0.0) + 120):
                    raise TimeoutError("no answer")
                records += conn.recv()
            except (EOFError, OSError, TimeoutError) as e:
                raise RuntimeError(f"a robot process failed in the {name} phase (exit code {proc.exitcode}, "
                                   f"{type(e).__name__}); its traceback is above") from None
        return {"phase": name, "processes": procs,
                **_summary(records, duration_s - WARMUP_S, len(payloads[0]), drain_s > 0)}
    finally:
        for proc, _ in workers:
            proc.join(10)
            if proc.is_alive():
                proc.kill()


def _link_phase(endpoint: str, codec: int, payloads: list[bytes], link_bps: float, delay_ms: float,
                batch: int, duration_s: float, say: Callable[[str], None]) -> dict[str, Any]:
    """One robot over an EMULATED link, window large enough that the link, not the window, limits."""
    z = len(payloads[0])
    per_msg = frame.overhead_bytes(batch, z) / batch + z
    paper = link_bps / (8 * per_msg)
    # enough in flight to fill the emulated link, but within the server's per-robot queue share (512 by default)
    window = int(min(256, max(64, paper * (2 * delay_ms / 1e3 + 0.05) * 2)))
    say(f"phase link: 1 robot, EMULATED {link_bps:g} bit/s, {delay_ms:g} ms each way, batch {batch}, window {window}")
    session = open_session(connect=(endpoint,))
    up, down = EmulatedLink(link_bps, delay_ms / 1e3, 0.0, 1), EmulatedLink(link_bps, delay_ms / 1e3, 0.0, 2)
    rl = RobotLink(session, "simlink", codec, window=window, batch=batch, uplink=up, downlink=down)
    answered: list[tuple[float, float]] = []
    k = 0
    try:
        t0 = time.perf_counter()
        while (now := time.perf_counter()) < t0 + duration_s:
            busy = False
            # keep at most ~20 ms of frames queued on the emulated link, as a radio's send buffer would
            while rl.can_submit() and up.backlog_s(now) < 0.02:
                rl.submit(payloads[k % len(payloads)], k)
                k += 1
                busy = True
            for d in rl.poll():
                answered.append((now, d.latency_s))
                busy = True
            if not busy:
                time.sleep(0.0002)
    finally:
        rl.close()
        session.close()
    counted = [lat for t, lat in answered if t >= t0 + WARMUP_S]
    secs = duration_s - WARMUP_S
    busy = 8 * rl.stats.bytes_sent / link_bps / duration_s  # < 1: this process, not the link, was the limit
    return {"phase": f"link-batch{batch}", "emulated": True, "link_bps": link_bps, "delay_ms": delay_ms,
            "batch": batch, "bytes_per_message": per_msg, "messages_per_s_on_paper": paper,
            "messages_per_s": len(counted) / secs, "uplink_utilisation": busy,
            "latency_ms_p50": float(np.percentile(1e3 * np.asarray(counted), 50)) if counted else None,
            "latency_ms_p99": float(np.percentile(1e3 * np.asarray(counted), 99)) if counted else None}


def tag_cost(z: int, n: int = 20000) -> dict[str, Any]:
    """Bytes and CPU time the shared-key tag adds to one single-message frame."""
    key, payload = b"k" * 32, bytes(z)
    t = time.perf_counter()
    for i in range(n):
        frame.decode(frame.encode(1, i, [payload]), codec=1)
    plain = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for i in range(n):
        frame.decode(frame.encode(1, i, [payload], tag_key=key, key_expr="tasknet/r/e/in"), codec=1, tag_key=key,
                     key_expr="tasknet/r/e/in")
    tagged = (time.perf_counter() - t) / n
    return {"tag_bytes_per_frame": frame.TAG_BYTES, "frame_bytes_plain": frame.HEADER_BYTES + z,
            "frame_bytes_tagged": frame.HEADER_BYTES + z + frame.TAG_BYTES,
            "encode_decode_us_plain": 1e6 * plain, "encode_decode_us_tagged": 1e6 * tagged}


def model_ceiling(server_model: Path, z: int, batch: int = 256, repeats: int = 5, threads: int = 1) -> float:
    """Messages/s the server's decoder + suffix alone manage (onnxruntime, ``threads`` intra-op threads, full
    batches): with every core, the most any link can get answered by this server on this machine."""
    from tasknet_edge.export.runtime import ServerDecoder

    dec = ServerDecoder(server_model, threads=threads)
    q = np.random.default_rng(0).integers(-128, 128, (batch, z)).astype(np.int8)
    dec.decode_many(q)
    t = time.perf_counter()
    for _ in range(repeats):
        dec.decode_many(q)
    return batch * repeats / (time.perf_counter() - t)


def prepare(run_dir: str, data: str | None = None, limit: int = 1000) -> dict[str, Any]:
    """The run's real messages: ``limit`` inputs through robot.tflite, and the class server.onnx gives each."""
    from tasknet_edge.export.runtime import RobotEncoder, ServerDecoder
    from tasknet_edge.link.deploy import ROBOT_FILE, SERVER_FILE, load_deployment
    from tasknet_edge.link.robot import load_inputs

    dep = load_deployment(run_dir, verify=(ROBOT_FILE, SERVER_FILE))
    if dep.task != "classification":
        raise UserError(f"bench link checks answers by class; this export's task is {dep.task}")
    x, y = load_inputs(data, "test", run_dir, limit)
    enc = RobotEncoder(dep.robot_model, message=dep.message)
    payloads = [enc.encode(f) for f in x]
    out = ServerDecoder(dep.server_model).decode_many(np.frombuffer(b"".join(payloads), np.int8).reshape(len(x), -1))
    expected = np.array([frame.read_class_result(r)[0] for r in frame.class_results(out)])
    return {"deployment": dep, "payloads": payloads, "expected": expected,
            "server_model_messages_per_s": model_ceiling(dep.server_model, dep.message_bytes),
            "server_model_messages_per_s_all_cores": model_ceiling(dep.server_model, dep.message_bytes,
                                                                   threads=os.cpu_count() or 1),
            "offline_accuracy": float(np.mean(expected == y)) if y is not None else None}


PHASES = ("saturate", "half", "batched", "faults", "link", "wire", "tagged")


def check_phases(phases: tuple[str, ...]) -> tuple[str, ...]:
    """``phases`` when each is known and there is one at least; else a UserError listing the valid ones."""
    unknown = sorted(set(phases) - set(PHASES))
    if unknown or not phases:
        raise UserError(f"unknown phase(s) {', '.join(unknown) or '(none given)'}; valid: {', '.join(PHASES)}")
    return phases


def bench_link(export_dir: Path, payloads: list[bytes], expected: np.ndarray, codec: int, *, robots: int = 64,
               duration_s: float = 5.0, window: int = 8, batch: int = 8, loss: float = 0.05,
               link_bps: float = 0.5e6, delay_ms: float = 10.0, phases: tuple[str, ...] = PHASES, procs: int = 2,
               server_args: tuple[str, ...] = (), say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``phases`` (see the module docstring) against a fresh server; returns the results (JSON-ready)."""
    import tempfile

    check_phases(phases)
    if not 1 <= robots <= 256 or not 1 <= duration_s <= 60 or not 1 <= window <= 4096 or not 1 <= procs <= robots:
        raise UserError("need 1..256 robots in 1..robots processes, 1..60 s per phase and a window of 1..4096")
    if not 2 <= batch <= frame.MAX_BATCH or not 0 <= loss < 0.5:
        raise UserError(f"need a batch of 2..{frame.MAX_BATCH} and a loss in [0, 0.5)")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t_start = time.perf_counter()
    results: list[dict[str, Any]] = []
    wire: list[dict[str, Any]] = []
    z = len(payloads[0])
    with tempfile.TemporaryDirectory(prefix="tasknet-bench-link-") as tmp:
        server = ServerProcess(export_dir, endpoint, Path(tmp) / "stats.json", server_args,
                               lifetime_s=len(PHASES) * (duration_s + 30) + 120)
        server.start()
        say(f"server pid {server.proc.pid} on {endpoint}")  # type: ignore[union-attr]
        common = {"say": say, "window": window, "procs": procs}
        try:
            sat = None
            if "saturate" in phases:
                sat = _phase("saturate", endpoint, codec, payloads, expected, robots, duration_s, **common)
                results.append(sat)
            half_total = 0.5 * sat["messages_per_s"] if sat else 5000.0
            if "half" in phases:
                results.append(_phase("half", endpoint, codec, payloads, expected, robots, duration_s,
                                      rate_hz=half_total / robots, **common))
            if "batched" in phases:
                results.append(_phase("batched", endpoint, codec, payloads, expected, robots, duration_s,
                                      batch=batch, **common))
            if "faults" in phases:
                def restart_server() -> None:
                    server.kill()
                    server.start()

                results.append(_phase("faults", endpoint, codec, payloads, expected, robots, duration_s,
                                      rate_hz=half_total / robots, loss=loss, drain_s=DRAIN_STALL_S,
                                      server_events={duration_s / 3: restart_server},
                                      robot_restart_at=2 * duration_s / 3, **common))
                results[-1]["server_restarts"] = server.restarts
            if "link" in phases:
                for b in (1, batch):
                    results.append(_link_phase(endpoint, codec, payloads, link_bps, delay_ms, b, duration_s, say))
            if "wire" in phases:
                say(f"phase wire: 1 robot through a byte-counting loopback relay, batch 1 and {batch}")
                wire = wire_phase(endpoint, codec, payloads, batch)
        finally:
            totals = server.stop()
        if "tagged" in phases:  # a server that requires the shared-key tag, same load as 'saturate'
            key_file = Path(tmp) / "tag.key"
            key_file.write_bytes(os.urandom(32).hex().encode())
            tagged = ServerProcess(export_dir, endpoint, Path(tmp) / "stats-tagged.json",
                                   (*server_args, "--tag-key-file", str(key_file)), lifetime_s=duration_s + 150)
            tagged.start()
            try:
                res = _phase("tagged", endpoint, codec, payloads, expected, robots, duration_s,
                             tag_key=read_tag_key(str(key_file)), **common)
            finally:
                auth = tagged.stop().get("errors", {}).get("auth", 0)
            results.append({**res, "server_auth_errors": auth})
    return {"export_dir": str(export_dir), "codec_id": f"{codec:03x}", "payload_bytes": z, "endpoint": endpoint,
            "robots": robots, "robot_processes": procs, "phase_seconds": duration_s, "window": window, "batch": batch, "loss": loss,
            "header_bytes": frame.HEADER_BYTES, "batch_header_bytes": frame.BATCH_HEADER_BYTES,
            "header_layout": frame.HEADER_LAYOUT, "tag": tag_cost(z), "server": totals, "phases": results,
            "wire": wire,
            "cpu_count": os.cpu_count(), "load_average_at_end": os.getloadavg(), "elapsed_s": time.perf_counter() - t_start,
            "note": "loopback only; loss and link rates are EMULATED in the robot process, not radio"}


def format_table(result: dict[str, Any]) -> str:
    """One line per phase."""
    head = ("phase", "robots", "msg/s", "p50 ms", "p99 ms", "B/msg framing", "resent", "lost", "dup", "mismatch")
    rows = []
    for p in result["phases"]:
        def f(v: Any, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        rows.append((p["phase"] + (" (EMULATED)" if p.get("emulated") or p["phase"] == "faults" else ""),
                     str(p.get("robots", 1)),
                     f(p["messages_per_s"], ".0f") + (f" of {p['messages_per_s_on_paper']:.0f}, link {p['uplink_utilisation']:.0%} busy"
                                                       if "messages_per_s_on_paper" in p else ""),
                     f(p["latency_ms_p50"], ".2f"), f(p["latency_ms_p99"], ".2f"),
                     f(p.get("overhead_bytes_per_message"), ".2f"), f(p.get("resent"), "d"), f(p.get("lost"), "d"),
                     f(p.get("duplicated"), "d"), f(p.get("mismatched"), "d")))
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" if i == 0 else f"{{:>{w}}}" for i, w in enumerate(widths))
    return "\n".join([fmt.format(*head), fmt.format(*("-" * w for w in widths))] + [fmt.format(*r) for r in rows])
