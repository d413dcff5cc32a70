"""The server's end of the link: receive frames from many robots, decode them in batches, answer each.

Intake (Zenoh's callback thread) checks every frame before it is queued: version, codec id, tag,
lengths, payload size = the codec's Z.  A frame that fails is dropped with one log line (rate-limited:
at most ``LOG_LINES_PER_S`` lines a second, the rest counted) and counted by kind; so is a message
beyond the per-robot share of the queue (a flood) or beyond the whole queue's bound, so memory stays
at most ``queue_limit`` x Z payload bytes whatever robots send.  The worker takes up to ``max_batch``
messages, waiting at most ``max_wait_s`` after the first for more (dynamic batching with a bounded
wait), runs the decoder and suffix (one call), and answers on each robot's ``out`` key with result frames carrying the
same sequence numbers (one frame per run of consecutive numbers).

A server decodes one payload kind.  ``--payload int8`` (default): every payload is one message's Z bytes,
and entropy-coded block frames are dropped as ``length``.  ``--payload entropy``: every frame's payload
is one range-coded block of its messages under the export's ``prior.json`` (verified against the export
manifest), a damaged block is dropped as ``coding``, and the frames carry the codec id of the models and
that prior, so int8 frames (and an int8 server's view of entropy frames) are refused as ``codec``.

Run it with ``tasknet serve RUN_DIR`` or ``python -m tasknet_edge.link.server RUN_DIR`` (no click).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.codec import message as msg
from tasknet_edge.errors import UserError
from tasknet_edge.link import ArgParser, frame
from tasknet_edge.link.transport import (
    DEFAULT_ENDPOINT,
    SERVER_KEYS,
    check_endpoint,
    is_loopback,
    open_session,
    reply_key,
    robot_of,
)
from tasknet_edge.store.artifacts import write_json

LOG_LINES_PER_S = 10
PUBLISHERS_KEPT = 1024


class RateLimitedLog:
    """One line per event, at most ``per_s`` a second; the next line printed says how many were skipped."""

    def __init__(self, write: Callable[[str], None], per_s: int = LOG_LINES_PER_S):
        self.write, self.per_s = write, per_s
        self._second, self._lines, self.suppressed = 0, 0, 0
        self._lock = threading.Lock()

    def __call__(self, line: str) -> None:
        with self._lock:
            sec = int(time.monotonic())
            if sec != self._second:
                self._second, self._lines = sec, 0
            if self._lines >= self.per_s:
                self.suppressed += 1
                return
            self._lines += 1
            skipped, self.suppressed = self.suppressed, 0
        self.write(line + (f" ({skipped} earlier lines suppressed)" if skipped else ""))


class LinkServer:
    """Batching server for one codec (see the module docstring).  ``decode`` maps int8 [N, Z] to task
    outputs [N, ...]; ``results`` maps those outputs to one result payload per message."""

    def __init__(self, session: Any, codec: int, z: int, decode: Callable[[np.ndarray], np.ndarray],
                 results: Callable[[np.ndarray], list[bytes]], *, max_batch: int = 256, max_wait_s: float = 0.002,
                 queue_limit: int = 8192, per_robot_limit: int = 512, tag_key: bytes | None = None,
                 prior: np.ndarray | None = None,
                 log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)):
        if max_batch < 1 or queue_limit < max_batch or per_robot_limit < 1:
            raise UserError(f"need max batch >= 1, queue limit >= max batch and per-robot limit >= 1 "
                            f"(got {max_batch}, {queue_limit}, {per_robot_limit})")
        if not 0 <= max_wait_s <= 1:
            raise UserError(f"max wait {max_wait_s} s must be in 0..1 s")
        self.session, self.codec, self.z = session, codec, z
        self.decode, self.results = decode, results
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self.queue_limit, self.per_robot_limit, self.tag_key = queue_limit, per_robot_limit, tag_key
        self.prior = prior  # entropy-coded payloads: every frame's payload is one block under this table
        self.log = RateLimitedLog(log)
        self._queue: collections.deque[tuple[str, int, bytes, int, float]] = collections.deque()
        self._queued = 0  # messages in the queue
        self._per_robot: dict[str, int] = {}
        self._cond = threading.Condition()
        self.stats: collections.Counter[str] = collections.Counter()
        self.errors: collections.Counter[str] = collections.Counter()
        self.high_water = {"queued_messages": 0, "robots_queued": 0}
        self._pubs: collections.OrderedDict[str, tuple[Any, Any]] = collections.OrderedDict()  # key -> (pub, ke)
        self._sub = session.declare_subscriber(SERVER_KEYS, self._intake)

    def _drop(self, kind: str, key: str, why: str) -> None:
        with self._cond:
            self.errors[kind] += 1
        self.log(f"dropped frame from {robot_of(key)}: {kind}: {why}")

    def _intake(self, sample: Any) -> None:
        """Zenoh's callback (from any of its threads): check one frame and queue its messages, or drop it."""
        key = str(sample.key_expr)
        try:
            data = sample.payload.to_bytes()
            with self._cond:
                self.stats["frames_in"] += 1
                self.stats["bytes_in"] += len(data)
            f = frame.decode(data, codec=self.codec, tag_key=self.tag_key, key_expr=key)
        except frame.FrameError as e:
            return self._drop(e.kind, key, str(e))
        except Exception as e:  # anything else about a stranger's sample is still only a dropped input
            return self._drop("invalid", key, f"{type(e).__name__}: {str(e)[:100]}")
        n = f.count
        if self.prior is not None:
            try:
                f = f._replace(payloads=[msg.to_bytes(msg.decode_block(f.payloads[0], n, self.prior))], block=0) \
                    if len(f.payloads) == 1 else None
            except ValueError as e:
                return self._drop("coding", key, str(e)[:100])
            if f is None:
                return self._drop("length", key, "separate payloads where this codec sends entropy-coded blocks")
        elif f.block:
            return self._drop("length", key, "an entropy-coded block where this codec sends int8 payloads")
        if any(len(p) != self.z for p in f.payloads) and self.prior is None:
            return self._drop("length", key, f"payload sizes {sorted({len(p) for p in f.payloads})} B, "
                                             f"this codec's messages are {self.z} B")
        robot = robot_of(key)
        with self._cond:
            mine = self._per_robot.get(robot, 0)
            if mine + n > self.per_robot_limit:
                kind = "flood"
            elif self._queued + n > self.queue_limit:
                kind = "overload"
            else:
                self._queue.append((key, f.seq, b"".join(f.payloads), n, time.perf_counter()))
                self._queued += n
                self._per_robot[robot] = mine + n
                self.high_water["queued_messages"] = max(self.high_water["queued_messages"], self._queued)
                self.high_water["robots_queued"] = max(self.high_water["robots_queued"], len(self._per_robot))
                self._cond.notify()
                return
        self._drop(kind, key, f"{n} message(s) over the {'per-robot' if kind == 'flood' else 'queue'} limit")

    def _take(self, deadline: float) -> list[tuple[str, int, bytes, int, float]]:
        """Up to ``max_batch`` messages: wait for the first (until ``deadline``), then at most
        ``max_wait_s`` for the batch to fill."""
        with self._cond:
            while not self._queue:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return []
                self._cond.wait(min(left, 0.1))
            close = self._queue[0][4] + self.max_wait_s
            while self._queued < self.max_batch and (left := close - time.perf_counter()) > 0:
                self._cond.wait(left)
            items, count = [], 0
            while self._queue and (not items or count + self._queue[0][3] <= self.max_batch):
                item = self._queue.popleft()
                items.append(item)
                count += item[3]
                robot = robot_of(item[0])
                left_robot = self._per_robot[robot] - item[3]
                if left_robot:
                    self._per_robot[robot] = left_robot
                else:
                    del self._per_robot[robot]
            self._queued -= count
            return items

    def step(self, deadline: float) -> int:
        """Answer one batch (waiting until ``deadline`` for work); returns the messages answered."""
        items = self._take(deadline)
        if not items:
            return 0
        q = np.frombuffer(b"".join(it[2] for it in items), dtype=np.int8).reshape(-1, self.z)
        payloads = self.results(self.decode(q))
        groups: dict[str, tuple[list[int], list[bytes]]] = {}  # one robot's answers share frames
        at = 0
        for key, seq, _, n, _ in items:
            seqs, res = groups.setdefault(key, ([], []))
            seqs.extend(range(seq, seq + n))
            res.extend(payloads[at:at + n])
            at += n
        sent = collections.Counter()
        for key, (seqs, res) in groups.items():
            for start, m in frame.runs(seqs):
                rkey = reply_key(key)
                out = frame.encode(self.codec, seqs[start], res[start:start + m], tag_key=self.tag_key, key_expr=rkey)
                try:
                    self._publisher(rkey).put(out)
                except Exception as e:  # the session is closing, or the key went away: the robot resends
                    self._drop("reply", rkey, f"could not answer: {type(e).__name__}")
                    continue
                sent["frames_out"] += 1
                sent["bytes_out"] += len(out)
        with self._cond:
            self.stats.update(sent + collections.Counter(batches=1, messages=len(q)))
        return len(q)

    def _publisher(self, key: str) -> Any:
        """A publisher per robot key on a declared key expression (Zenoh resolves the route once, and frames
        carry a numeric id instead of the key), the ``PUBLISHERS_KEPT`` most recent kept."""
        entry = self._pubs.pop(key, None)
        if entry is None:
            ke = self.session.declare_keyexpr(key)
            entry = (self.session.declare_publisher(ke), ke)
            if len(self._pubs) >= PUBLISHERS_KEPT:
                self._undeclare(self._pubs.popitem(last=False)[1])
        self._pubs[key] = entry
        return entry[0]

    def _undeclare(self, entry: tuple[Any, Any]) -> None:
        try:
            entry[0].undeclare()
            self.session.undeclare(entry[1])
        except Exception:  # the session may be closed already
            pass

    def snapshot(self) -> dict[str, Any]:
        """Counts so far (JSON-ready)."""
        with self._cond:
            s, errors, high, queued = dict(self.stats), dict(self.errors), dict(self.high_water), self._queued
        return {**s, "errors": errors, "log_lines_suppressed": self.log.suppressed,
                "mean_batch": s.get("messages", 0) / s["batches"] if s.get("batches") else 0.0,
                "high_water": high, "queued_now": queued}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may be closed already
            pass
        for entry in self._pubs.values():
            self._undeclare(entry)
        self._pubs.clear()


def serve(run_dir: str, *, listen: str = DEFAULT_ENDPOINT, max_batch: int = 256, max_wait_ms: float = 2.0,
          queue_limit: int = 8192, per_robot_limit: int = 512, tag_key_file: str | None = None,
          duration_s: float | None = None, stats_file: str | None = None, threads: int = 1, payload: str = "int8",
          say: Callable[[str], None] = lambda s: print(s, flush=True)) -> dict[str, Any]:
    """Serve the export of ``run_dir`` on ``listen`` until SIGINT/SIGTERM or ``duration_s``; returns the counts.
    ``payload``: "int8" or "entropy" (see the module docstring)."""
    from tasknet_edge.export.runtime import ServerDecoder
    from tasknet_edge.link.deploy import SERVER_FILE, load_deployment, read_tag_key

    if duration_s is not None and not duration_s > 0:
        raise UserError(f"--duration {duration_s} must be > 0 seconds")
    check_endpoint(listen)
    dep = load_deployment(run_dir, verify=(SERVER_FILE,), payload=payload)
    tag_key = read_tag_key(tag_key_file)
    decoder = ServerDecoder(dep.server_model, threads=threads)
    if decoder.message_size != dep.message_bytes:
        raise UserError(f"{SERVER_FILE} takes {decoder.message_size} B messages, export.json says {dep.message_bytes}")
    results = frame.class_results if dep.task == "classification" else frame.value_results
    decoder.decode_many(np.zeros((1, dep.message_bytes), np.int8))  # warm up before robots are timed
    session = open_session(listen=(listen,))
    server = LinkServer(session, dep.codec_id, dep.message_bytes, decoder.decode_many, results,
                        max_batch=max_batch, max_wait_s=max_wait_ms / 1e3, queue_limit=queue_limit,
                        per_robot_limit=per_robot_limit, tag_key=tag_key, prior=dep.prior)
    stop = threading.Event()
    main_thread = threading.current_thread() is threading.main_thread()  # only it may set signal handlers
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}
    t0 = time.perf_counter()
    end = t0 + duration_s if duration_s else float("inf")
    if not is_loopback(listen):
        say(f"note: {listen} is not a loopback endpoint: robots beyond this machine can reach this server"
            f"{'' if tag_key else ' (consider --tag-key-file)'}")
    say(f"serving {dep.export_dir} (codec {dep.codec_id:03x}, Z={dep.message_bytes} B, "
        f"{'entropy-coded' if dep.prior is not None else 'int8'} payloads, {dep.task}) on {listen}; "
        f"batches <= {max_batch}, wait <= {max_wait_ms:g} ms{', tags required' if tag_key else ''}")
    stats_path = Path(stats_file) if stats_file else None
    next_stats = t0
    try:
        while not stop.is_set() and (now := time.perf_counter()) < end:
            if stats_path is not None and now >= next_stats:
                write_json(stats_path, {**server.snapshot(), "uptime_s": now - t0, "pid": os.getpid()})
                next_stats = now + 0.5
            server.step(min(end, now + 0.1))
    finally:
        server.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    snap = {**server.snapshot(), "uptime_s": time.perf_counter() - t0, "pid": os.getpid()}
    if stats_path is not None:
        write_json(stats_path, snap)
    say(f"served {snap.get('messages', 0)} messages in {snap.get('batches', 0)} batches "
        f"(mean {snap['mean_batch']:.1f}); dropped: {json.dumps(snap['errors'])}")
    return snap


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The server's options (shared by ``python -m`` and ``tasknet serve``'s help text)."""
    p.add_argument("run_dir", help="a trained run with an export, or an export directory")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--max-batch", type=int, default=256, help="messages per decoder call (default 256)")
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait for a batch to fill (default 2 ms)")
    p.add_argument("--queue-limit", type=int, default=8192, help="messages queued at most (default 8192)")
    p.add_argument("--per-robot-limit", type=int, default=512, help="messages queued per robot at most (default 512)")
    p.add_argument("--tag-key-file", default=None, help="require frames tagged with this shared key (16-64 B file)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: on SIGINT)")
    p.add_argument("--stats-file", default=None, help="keep the counts in this JSON file (rewritten twice a second)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    p.add_argument("--payload", default="int8", choices=msg.PAYLOADS,
                   help="int8: payloads of Z bytes per message (default); entropy: each frame's payload is one "
                        "range-coded block of its messages under the export's prior.json. One kind per server: "
                        "robots must send the same --payload (the other kind's frames carry another codec id "
                        "and are dropped as 'codec')")


def main(argv: list[str] | None = None) -> int:
    p = ArgParser(prog="tasknet serve", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        serve(a.run_dir, listen=a.listen, max_batch=a.max_batch, max_wait_ms=a.max_wait_ms,
              queue_limit=a.queue_limit, per_robot_limit=a.per_robot_limit, tag_key_file=a.tag_key_file,
              duration_s=a.duration, stats_file=a.stats_file, threads=a.threads, payload=a.payload)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
