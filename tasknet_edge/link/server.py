"""The server's end of the link: receive frames from many robots, decode them in batches, answer each.

Intake (Zenoh's callback thread) checks every frame before it is queued: a concrete key (no wildcard:
an answer on one would reach every robot), the robot id's limits (:class:`LinkServer`), version, codec
id, tag, lengths, payload size = the codec's Z.  A frame that fails is dropped with one log line (rate-limited:
at most ``LOG_LINES_PER_S`` lines a second, the rest counted) and counted by kind; so is a message
beyond the per-robot share of the queue (a flood) or beyond the whole queue's bound, so memory stays
at most ``queue_limit`` x Z payload bytes whatever robots send.  The worker takes up to ``max_batch``
messages, waiting at most ``max_wait_s`` after the first for more (dynamic batching with a bounded
wait), runs the decoder and suffix (one call), and answers on each frame's exact ``out`` key with result
frames carrying the same sequence numbers (one frame per run of consecutive numbers), tagged when a tag
key is set.  ``tasknet serve`` listens beyond loopback only with a tag key or mutual TLS (or
``--insecure``).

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
    TlsFiles,
    add_tls_arguments,
    check_endpoint,
    is_loopback,
    open_session,
    parse_in_key,
    reply_key,
    robot_of,
)
from tasknet_edge.store.artifacts import write_json

LOG_LINES_PER_S = 10
PUBLISHERS_KEPT = 1024
EPOCHS_PER_S, EPOCH_BURST = 0.5, 4  # per robot id: a robot restarts now and then, not every frame
NEW_ROBOT_BURST = 256  # robot ids that may appear at once (a fleet starting together)
ROBOT_IDLE_S = 30.0  # a known robot id this long silent, with nothing queued, may give its place to a new one
SWITCH_INTERVAL_S = 0.00025


def check_limits(*, max_batch: int, max_wait_s: float, queue_limit: int, per_robot_limit: int, max_robots: int,
                 new_robots_per_s: float, threads: int = 1) -> None:
    """A UserError naming the first server limit out of range (checked before anything is opened)."""
    if not 1 <= max_batch <= 4096:
        raise UserError(f"--max-batch {max_batch} must be in 1..4096")
    if not 0 <= max_wait_s <= 1:
        raise UserError(f"--max-wait-ms {1e3 * max_wait_s:g} must be in 0..1000 ms")
    if not max_batch <= queue_limit <= 1 << 20:
        raise UserError(f"--queue-limit {queue_limit} must be in {max_batch} (--max-batch)..{1 << 20}")
    if not 1 <= per_robot_limit <= queue_limit:
        raise UserError(f"--per-robot-limit {per_robot_limit} must be in 1..{queue_limit} (--queue-limit)")
    if not 1 <= max_robots <= 1 << 16:
        raise UserError(f"--max-robots {max_robots} must be in 1..{1 << 16}")
    if not 0 < new_robots_per_s <= 1e5:
        raise UserError(f"--new-robots-per-s {new_robots_per_s:g} must be in (0, 100000]")
    if not 1 <= threads <= 256:
        raise UserError(f"--threads {threads} must be in 1..256 (onnxruntime intra-op threads)")


class RateLimitedLog:
    """One line per event, at most ``per_s`` a second; the next line printed says how many were skipped."""

    def __init__(self, write: Callable[[str], None], per_s: int = LOG_LINES_PER_S):
        self.write, self.per_s = write, per_s
        self._second, self._lines, self.suppressed = 0, 0, 0
        self._lock = threading.Lock()

    def __call__(self, line: str | Callable[[], str]) -> None:
        """Log ``line`` (a callable: formatted only if the line is printed, so a flood costs little)."""
        with self._lock:
            sec = int(time.monotonic())
            if sec != self._second:
                self._second, self._lines = sec, 0
            if self._lines >= self.per_s:
                self.suppressed += 1
                return
            self._lines += 1
            skipped, self.suppressed = self.suppressed, 0
        text = line() if callable(line) else line
        self.write(text + (f" ({skipped} earlier lines suppressed)" if skipped else ""))


class TokenBucket:
    """``rate`` events a second on average, ``burst`` at once (a robot that restarts, robots that all start)."""

    __slots__ = ("rate", "burst", "tokens", "at")

    def __init__(self, rate: float, burst: float, now: float):
        self.rate, self.burst, self.tokens, self.at = rate, burst, burst, now

    def ready(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        return self.tokens >= 1

    def take(self, now: float) -> bool:
        if not self.ready(now):
            return False
        self.tokens -= 1
        return True


class _Robot:
    """One robot id's share of the server: its epochs (most recent last), its queued frames, its queued
    message count, its new-epoch allowance."""

    __slots__ = ("epochs", "items", "queued", "new_epochs", "seen")

    def __init__(self, now: float):
        self.epochs: collections.OrderedDict[str, None] = collections.OrderedDict()
        self.items: collections.deque[tuple[str, int, bytes, int, float]] = collections.deque()
        self.queued = 0
        self.new_epochs = TokenBucket(EPOCHS_PER_S, EPOCH_BURST, now)
        self.seen = now


class LinkServer:
    """Batching server for one codec (see the module docstring).  ``decode`` maps int8 [N, Z] to task
    outputs [N, ...]; ``results`` maps those outputs to one result payload per message.

    Limits are per robot *id* (the key's first chunk), whatever epochs it claims: ``per_robot_limit``
    messages queued; a new epoch at most ``EPOCHS_PER_S`` a second (``EPOCH_BURST`` at once); at most
    ``max_robots`` ids known at a time (an id idle for ``ROBOT_IDLE_S`` makes room), new ids at most
    ``new_robots_per_s`` a second.  A full queue drops the newest frame of the robot with the most queued,
    and batches take the robots' frames in turn, so a heavy sender delays the others by one frame."""

    def __init__(self, session: Any, codec: int, z: int, decode: Callable[[np.ndarray], np.ndarray],
                 results: Callable[[np.ndarray], list[bytes]], *, max_batch: int = 256, max_wait_s: float = 0.002,
                 queue_limit: int = 8192, per_robot_limit: int = 512, max_robots: int = 1024,
                 new_robots_per_s: float = 100.0, tag_key: bytes | None = None, prior: np.ndarray | None = None,
                 log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)):
        check_limits(max_batch=max_batch, max_wait_s=max_wait_s, queue_limit=queue_limit,
                     per_robot_limit=per_robot_limit, max_robots=max_robots, new_robots_per_s=new_robots_per_s)
        self.session, self.codec, self.z = session, codec, z
        self.decode, self.results = decode, results
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self.queue_limit, self.per_robot_limit, self.tag_key = queue_limit, per_robot_limit, tag_key
        self.max_robots = max_robots
        self.prior = prior  # entropy-coded payloads: every frame's payload is one block under this table
        self.log = RateLimitedLog(log)
        self._robots: collections.OrderedDict[str, _Robot] = collections.OrderedDict()  # least recently seen first
        self._turns: collections.OrderedDict[str, _Robot] = collections.OrderedDict()  # robots with frames queued
        self._new_robots = TokenBucket(new_robots_per_s, max(NEW_ROBOT_BURST, new_robots_per_s), time.perf_counter())
        self._queued = 0  # messages in the queue
        self._cond = threading.Condition()
        self.stats: collections.Counter[str] = collections.Counter()
        self.errors: collections.Counter[str] = collections.Counter()
        self.high_water = {"queued_messages": 0, "robots_queued": 0, "robots_known": 0}
        self._pubs: collections.OrderedDict[str, tuple[Any, Any]] = collections.OrderedDict()  # key -> (pub, ke)
        self._sub = session.declare_subscriber(SERVER_KEYS, self._intake)

    def _drop(self, kind: str, key: str, why: str, count: int = 1) -> None:
        if count:
            with self._cond:
                self.errors[kind] += count

        def line() -> str:
            who = robot_of(key) if parse_in_key(key) else repr(key[:80])  # a stranger's key: quoted, bounded
            return f"dropped frame from {who}: {kind}: {why}"

        self.log(line)

    def _refusal(self, robot: str, epoch: str, now: float, admit: bool) -> tuple[str, str] | None:
        """Why a frame from ``robot``/``epoch`` is not let in (kind, reason), or None; ``admit``: also take
        the new id's or new epoch's allowance.  Call holding the lock."""
        r = self._robots.get(robot)
        if r is None:
            if len(self._robots) >= self.max_robots:
                oldest = next(iter(self._robots.values()))
                if oldest.queued or now - oldest.seen < ROBOT_IDLE_S:
                    return "robots", f"{self.max_robots} robot ids are active; a new one waits for one to go idle"
            if not (self._new_robots.take(now) if admit else self._new_robots.ready(now)):
                return "new_robot", "too many new robot ids this second"
            if admit:
                if len(self._robots) >= self.max_robots:
                    self._robots.popitem(last=False)
                r = self._robots[robot] = _Robot(now)
                self.high_water["robots_known"] = max(self.high_water["robots_known"], len(self._robots))
        elif epoch not in r.epochs and not (r.new_epochs.take(now) if admit else r.new_epochs.ready(now)):
            return "new_epoch", "too many new epochs of this robot id this second"
        if admit:
            r.epochs[epoch] = None
            r.epochs.move_to_end(epoch)
            if len(r.epochs) > EPOCH_BURST:
                r.epochs.popitem(last=False)
            r.seen = now
            self._robots.move_to_end(robot)
        return None

    def _intake(self, sample: Any) -> None:
        """Zenoh's callback (from any of its threads): check one frame and queue its messages, or drop it."""
        key = str(sample.key_expr)
        ids = parse_in_key(key)
        if ids is None:  # a wildcard would make the answer reach every robot it matches
            return self._drop("key", key, "not a concrete tasknet/<robot>/<epoch>/in key")
        now = time.perf_counter()
        with self._cond:
            refused = self._refusal(*ids, now, admit=False)  # cheap, before decoding: a flood costs little
            if refused:
                self.errors[refused[0]] += 1
        if refused:
            return self._drop(refused[0], key, refused[1], count=0)
        decoded = self._decode(sample, key)
        if decoded is None:
            return None
        f, n = decoded
        robot = ids[0]
        evicted = 0
        with self._cond:
            # admitted only now, so frames that fail their checks (a forged tag) spend no robot's allowance
            refused = self._refusal(*ids, now, admit=True)
            r = self._robots.get(robot)
            if refused is None and r is not None:
                if r.queued + n > self.per_robot_limit:
                    refused = "flood", f"{n} message(s) over the per-robot limit"
                else:
                    fits, evicted = self._make_room(r, n)
                    if not fits:
                        refused = "overload", f"{n} message(s) over the queue limit"
            if refused is None and r is not None:
                r.items.append((key, f.seq, b"".join(f.payloads), n, now))
                r.queued += n
                self._queued += n
                if robot not in self._turns:
                    self._turns[robot] = r
                self.high_water["queued_messages"] = max(self.high_water["queued_messages"], self._queued)
                self.high_water["robots_queued"] = max(self.high_water["robots_queued"], len(self._turns))
                self._cond.notify()
        if evicted:
            self._drop("overload", key, f"{evicted} message(s) of the robot with the most queued made room",
                       count=0)
        if refused:
            self._drop(*refused, key)

    def _decode(self, sample: Any, key: str) -> tuple[Any, int] | None:
        """The frame of one admitted sample (an entropy-coded block decoded to its messages' bytes) and its
        message count, or None (dropped)."""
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
        return f, n

    def _make_room(self, r: _Robot, n: int) -> tuple[bool, int]:
        """Room in the queue for ``n`` messages of ``r``: drop the newest frames of whoever has the most
        queued while that is more than ``r`` would have.  Returns (whether ``r``'s frame fits now, messages
        dropped).  Call holding the lock."""
        dropped = 0
        while self._queued + n > self.queue_limit:
            heavy_id, heavy = max(self._turns.items(), key=lambda kv: kv[1].queued)
            if heavy is r or heavy.queued <= r.queued + n:
                return False, dropped  # r is (about) the heaviest: its own frame is the one to drop
            item = heavy.items.pop()
            heavy.queued -= item[3]
            self._queued -= item[3]
            self.errors["overload"] += 1  # counted per frame, as every drop
            dropped += item[3]
            if not heavy.items:
                del self._turns[heavy_id]
        return True, dropped

    def _take(self, deadline: float) -> list[tuple[str, int, bytes, int, float]]:
        """Up to ``max_batch`` messages, one frame per robot in turn: wait for the first (until
        ``deadline``), then at most ``max_wait_s`` for the batch to fill."""
        with self._cond:
            while not self._turns:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return []
                self._cond.wait(min(left, 0.1))
            close = min(r.items[0][4] for r in self._turns.values()) + self.max_wait_s
            while self._queued < self.max_batch and (left := close - time.perf_counter()) > 0:
                self._cond.wait(left)
            items, count, progress = [], 0, True
            while progress and count < self.max_batch and self._turns:
                progress = False
                for robot in list(self._turns):  # a round: the next frame of each robot that fits
                    r = self._turns[robot]
                    item = r.items[0]
                    if items and count + item[3] > self.max_batch:
                        continue
                    r.items.popleft()
                    r.queued -= item[3]
                    items.append(item)
                    count += item[3]
                    progress = True
                    del self._turns[robot]
                    if r.items:
                        self._turns[robot] = r  # to the back of the line
                    if count >= self.max_batch:
                        break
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
            errors = {k: v for k, v in errors.items() if v}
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


def check_exposure(listen: str, *, tag_key: bytes | None, tls: TlsFiles | None, insecure: bool) -> None:
    """Refuse (UserError) to listen beyond this machine with neither a tag key nor TLS, unless ``insecure``:
    anyone who reaches the port could then send frames and forge answers (as Redis' protected mode)."""
    if is_loopback(listen) or tag_key is not None or tls is not None or insecure:
        return
    raise UserError(f"refusing to listen on {listen}, which is not a loopback endpoint, without --tag-key-file "
                    f"or --tls-cert/--tls-key/--tls-ca: any peer that reaches it could send frames and forge "
                    f"results (--insecure listens anyway)")


def check_stats_file(stats_file: str | None) -> Path | None:
    """``--stats-file`` as a path whose folder exists (it is never created), else a UserError."""
    if stats_file is None:
        return None
    path = Path(stats_file)
    if not path.parent.is_dir():
        raise UserError(f"--stats-file {stats_file!r}: folder {str(path.parent)!r} does not exist (it is not created)")
    if path.exists() and not path.is_file():
        raise UserError(f"--stats-file {stats_file!r} exists and is not a regular file")
    return path


def serve(run_dir: str, *, listen: str = DEFAULT_ENDPOINT, max_batch: int = 256, max_wait_ms: float = 2.0,
          queue_limit: int = 8192, per_robot_limit: int = 512, max_robots: int = 1024, new_robots_per_s: float = 100.0,
          tag_key_file: str | None = None, tls: TlsFiles | None = None, insecure: bool = False,
          duration_s: float | None = None, stats_file: str | None = None, threads: int = 1, payload: str = "int8",
          say: Callable[[str], None] = lambda s: print(s, flush=True)) -> dict[str, Any]:
    """Serve the export of ``run_dir`` on ``listen`` until SIGINT/SIGTERM or ``duration_s``; returns the counts.
    ``payload``: "int8" or "entropy" (see the module docstring)."""
    from tasknet_edge.export.runtime import ServerDecoder
    from tasknet_edge.link.deploy import SERVER_FILE, load_deployment, read_tag_key

    if duration_s is not None and not duration_s > 0:
        raise UserError(f"--duration {duration_s} must be > 0 seconds")
    check_limits(max_batch=max_batch, max_wait_s=max_wait_ms / 1e3, queue_limit=queue_limit,
                 per_robot_limit=per_robot_limit, max_robots=max_robots, new_robots_per_s=new_robots_per_s,
                 threads=threads)
    check_endpoint(listen, tls is not None)
    stats_path = check_stats_file(stats_file)
    tag_key = read_tag_key(tag_key_file)
    check_exposure(listen, tag_key=tag_key, tls=tls, insecure=insecure)
    dep = load_deployment(run_dir, verify=(SERVER_FILE,), payload=payload)
    decoder = ServerDecoder(dep.server_model, threads=threads)
    if decoder.message_size != dep.message_bytes:
        raise UserError(f"{SERVER_FILE} takes {decoder.message_size} B messages, export.json says {dep.message_bytes}")
    results = frame.class_results if dep.task == "classification" else frame.value_results
    decoder.decode_many(np.zeros((1, dep.message_bytes), np.int8))  # warm up before robots are timed
    # Zenoh's threads call into Python for every frame, a flood's too: hand the interpreter over often, so
    # the batching thread and other robots' frames wait for it 0.25 ms at most instead of 5 ms
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    session = open_session(listen=(listen,), tls=tls)
    server = LinkServer(session, dep.codec_id, dep.message_bytes, decoder.decode_many, results,
                        max_batch=max_batch, max_wait_s=max_wait_ms / 1e3, queue_limit=queue_limit,
                        per_robot_limit=per_robot_limit, max_robots=max_robots, new_robots_per_s=new_robots_per_s,
                        tag_key=tag_key, prior=dep.prior)
    if not is_loopback(listen):
        say(f"note: {listen} is not a loopback endpoint: robots beyond this machine can reach this server"
            f"{' (--insecure: neither tags nor TLS)' if tag_key is None and tls is None else ''}")
    say(f"serving {dep.export_dir} (codec {dep.codec_id:03x}, Z={dep.message_bytes} B, "
        f"{'entropy-coded' if dep.prior is not None else 'int8'} payloads, {dep.task}) on {listen}; "
        f"batches <= {max_batch}, wait <= {max_wait_ms:g} ms{', tags required' if tag_key else ''}"
        f"{', mutual TLS' if tls else ''}")
    next_stats = 0.0

    def write_stats(now: float, t0: float) -> None:
        nonlocal next_stats
        if stats_path is not None and now >= next_stats:
            write_json(stats_path, {**server.snapshot(), "uptime_s": now - t0, "pid": os.getpid()})
            next_stats = now + 0.5

    t0 = serve_until_stopped(server, session, duration_s, write_stats)
    snap = {**server.snapshot(), "uptime_s": time.perf_counter() - t0, "pid": os.getpid()}
    if stats_path is not None:
        write_json(stats_path, snap)
    say(f"served {snap.get('messages', 0)} messages in {snap.get('batches', 0)} batches "
        f"(mean {snap['mean_batch']:.1f}); dropped: {json.dumps(snap['errors'])}")
    return snap


def serve_until_stopped(server, session, duration_s: float | None,
                        tick: Callable[[float, float], None] | None = None) -> float:
    """Step ``server`` until SIGINT/SIGTERM (handled only on the main thread) or ``duration_s``, then close it
    and ``session`` and restore the signal handlers; ``tick(now, t0)`` runs before each step.  Returns t0."""
    stop = threading.Event()
    main_thread = threading.current_thread() is threading.main_thread()  # only it may set signal handlers
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}
    t0 = time.perf_counter()
    end = t0 + duration_s if duration_s else float("inf")
    try:
        while not stop.is_set() and (now := time.perf_counter()) < end:
            if tick is not None:
                tick(now, t0)
            server.step(min(end, now + 0.1))
    finally:
        server.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    return t0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The server's options (shared by ``python -m`` and ``tasknet serve``'s help text)."""
    p.add_argument("run_dir", help="a trained run with an export, or an export directory (a planning run: see tasknet serve RUN --help)")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--max-batch", type=int, default=256, help="messages per decoder call (default 256)")
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait for a batch to fill (default 2 ms)")
    p.add_argument("--queue-limit", type=int, default=8192, help="messages queued at most (default 8192)")
    p.add_argument("--per-robot-limit", type=int, default=512,
                   help="messages queued per robot id at most, over all its epochs (default 512)")
    p.add_argument("--max-robots", type=int, default=1024, help="robot ids known at once at most (default 1024)")
    p.add_argument("--new-robots-per-s", type=float, default=100.0,
                   help="new robot ids let in per second at most, after a burst of 256 (default 100)")
    p.add_argument("--tag-key-file", default=None,
                   help="require frames tagged with this shared key, and tag the results (a regular file of 16-64 "
                        "bytes; a printable-ASCII key may end with one newline, which is not part of the key)")
    add_tls_arguments(p)
    p.add_argument("--insecure", action="store_true",
                   help="listen on a non-loopback endpoint without a tag key or TLS (refused otherwise)")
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
              queue_limit=a.queue_limit, per_robot_limit=a.per_robot_limit, max_robots=a.max_robots,
              new_robots_per_s=a.new_robots_per_s, tag_key_file=a.tag_key_file,
              tls=TlsFiles.from_options(a.tls_cert, a.tls_key, a.tls_ca), insecure=a.insecure,
              duration_s=a.duration, stats_file=a.stats_file, threads=a.threads, payload=a.payload)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
