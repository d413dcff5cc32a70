"""Planning over the link (mpnet2d): the robot keeps its obstacles and runs the planning loop, the server
proposes waypoints from the robot's obstacle message.

* :class:`PlanClient` (robot): sends its obstacle message once (:func:`.frame.plan_obstacle`, Z bytes),
  then for every step of its planning loop the (current, goal) pairs still open
  (:func:`.frame.plan_steps`, at most ``MAX_PLAN_PAIRS`` a frame) and waits for the proposals.  The
  collision checks, contraction and replanning stay on the robot (it has the obstacles); only the
  Z-byte message and the side inputs cross the link.  :meth:`PlanClient.step` is a step function of
  :func:`tasknet_edge.planning.planner.plan_batch`.
* :class:`PlanServer`: per robot key the last obstacle message (at most ``max_robots`` kept, least
  recently used dropped), and for each STEPS payload the planner's proposals from that message,
  answered on the robot's ``out`` key with the request's sequence number.  Every frame is checked
  (concrete key, version, codec id, tag, the planning payload's kind, count, length and values) before
  it is queued; the queue holds at most ``queue_limit`` requests, and a defect or an overflow is
  dropped with a rate-limited log line and counted by kind.

Every wait is bounded: a request is sent at most ``1 + retries`` times, each waiting ``timeout_s``.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tasknet_edge.link import frame
from tasknet_edge.link.server import RateLimitedLog
from tasknet_edge.link.transport import SERVER_KEYS, parse_in_key, reply_key, robot_key

# (messages (n, Z) int8, current (n, 2), goal (n, 2)) -> next waypoints (n, 2)
ServerStep = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class PlanServer:
    """The server's end (see the module docstring).  ``reseed`` (optional) is called whenever an obstacle
    message is stored, so that a robot's plan samples the planner's dropout from a known state."""

    def __init__(self, session: Any, codec: int, z: int, step: ServerStep, *, max_robots: int = 256,
                 queue_limit: int = 64, tag_key: bytes | None = None, reseed: Callable[[], None] | None = None,
                 log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)):
        if max_robots < 1 or queue_limit < 1:
            raise ValueError("max_robots and queue_limit must be at least 1")
        self.session, self.codec, self.z, self.plan_step = session, codec, z, step
        self.max_robots, self.queue_limit, self.tag_key, self.reseed = max_robots, queue_limit, tag_key, reseed
        self.log = RateLimitedLog(log)
        self._codes: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()  # in key -> message
        self._queue: collections.deque[tuple[str, int, int, Any]] = collections.deque()
        self._cond = threading.Condition()
        self.stats: collections.Counter[str] = collections.Counter()
        self.errors: collections.Counter[str] = collections.Counter()
        self._sub = session.declare_subscriber(SERVER_KEYS, self._intake)

    def _drop(self, kind: str, key: str, why: str) -> None:
        with self._cond:
            self.errors[kind] += 1
        self.log(lambda: f"plan server: dropped a frame on {key[:80]!r} ({kind}): {why}")

    def _intake(self, sample: Any) -> None:
        """Zenoh's callback: check one frame and queue its request, or drop it."""
        key = str(sample.key_expr)
        if parse_in_key(key) is None:
            return self._drop("key", key, "not a concrete tasknet/<robot>/<epoch>/in key")
        try:
            f = frame.decode(sample.payload.to_bytes(), codec=self.codec, tag_key=self.tag_key, key_expr=key)
            if f.count != 1 or f.block:
                raise frame.FrameError("length", "a planning request is one payload per frame")
            kind, content = frame.read_plan(f.payloads[0], self.z)
        except frame.FrameError as e:
            return self._drop(e.kind, key, str(e))
        with self._cond:
            if len(self._queue) >= self.queue_limit:
                overflow = True
            else:
                overflow = False
                self._queue.append((key, f.seq, kind, content))
                self._cond.notify()
        if overflow:
            self._drop("overload", key, f"{self.queue_limit} requests queued already")

    def step(self, deadline: float) -> int:
        """Answer one request (waiting until ``deadline`` for one); returns the requests answered (0 or 1)."""
        with self._cond:
            while not self._queue:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return 0
                self._cond.wait(left)
            key, seq, kind, content = self._queue.popleft()
        if kind == frame.PLAN_OBSTACLE:
            self._codes.pop(key, None)
            self._codes[key] = np.frombuffer(content, dtype=np.int8).copy()
            if len(self._codes) > self.max_robots:
                self._codes.popitem(last=False)
            if self.reseed is not None:
                self.reseed()
            answer = frame.PLAN_ACK
        else:
            code = self._codes.get(key)
            if code is None:
                self._drop("order", key, "steps before any obstacle message on this key")
                return 0
            self._codes.move_to_end(key)
            cur, goal = content
            answer = frame.plan_answer(self.plan_step(np.repeat(code[None], len(cur), 0), cur, goal))
        rkey = reply_key(key)
        out = frame.encode(self.codec, seq, [answer], tag_key=self.tag_key, key_expr=rkey)
        self.session.put(rkey, out)
        with self._cond:
            self.stats.update({"answered": 1, "bytes_out": len(out), f"kind_{kind}": 1})
        return 1

    def serve(self, stop: threading.Event, poll_s: float = 0.05) -> None:
        """Answer requests until ``stop`` is set (checked every ``poll_s``)."""
        while not stop.is_set():
            self.step(time.perf_counter() + poll_s)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may be closed already
            pass


class PlanTimeout(RuntimeError):
    """The server did not answer a planning request within its time and resends."""


class PlanClient:
    """The robot's end (see the module docstring).  Counts requests, resends and bytes in ``stats``."""

    def __init__(self, session: Any, robot_id: str, codec: int, *, timeout_s: float = 2.0, retries: int = 2,
                 tag_key: bytes | None = None, epoch: str | None = None):
        if timeout_s <= 0 or retries < 0:
            raise ValueError("timeout_s must be positive and retries at least 0")
        self.codec, self.timeout_s, self.retries, self.tag_key = codec, timeout_s, retries, tag_key
        self.epoch = epoch or os.urandom(4).hex()
        self.key_in = robot_key(robot_id, self.epoch, "in")
        self.key_out = robot_key(robot_id, self.epoch, "out")
        self.next_seq = 0
        self.stats: collections.Counter[str] = collections.Counter()
        self._answers: dict[int, bytes] = {}
        self._cond = threading.Condition()
        self._session = session
        self._pub = session.declare_publisher(self.key_in)
        self._sub = session.declare_subscriber(self.key_out, self._receive)

    def _receive(self, sample: Any) -> None:
        if str(sample.key_expr) != self.key_out:  # a put on a wildcard key reaches every robot
            return
        try:
            f = frame.decode(sample.payload.to_bytes(), codec=self.codec, tag_key=self.tag_key, key_expr=self.key_out)
        except frame.FrameError:
            with self._cond:
                self.stats["bad_answers"] += 1
            return
        with self._cond:
            if f.count == 1 and not f.block and f.seq == self.next_seq % frame.SEQ_MOD:
                self._answers[f.seq] = f.payloads[0]
                self._cond.notify_all()

    def _request(self, payload: bytes) -> bytes:
        seq = self.next_seq % frame.SEQ_MOD
        data = frame.encode(self.codec, seq, [payload], tag_key=self.tag_key, key_expr=self.key_in)
        for attempt in range(1 + self.retries):
            self._pub.put(data)
            self.stats.update({"frames_out": 1, "bytes_out": len(data), "resends": int(attempt > 0)})
            deadline = time.perf_counter() + self.timeout_s
            with self._cond:
                while seq not in self._answers and time.perf_counter() < deadline:
                    self._cond.wait(max(0.0, deadline - time.perf_counter()))
                answer = self._answers.pop(seq, None)
            if answer is not None:
                self.next_seq += 1
                self.stats.update({"answers": 1, "bytes_in": len(answer) + frame.HEADER_BYTES})
                return answer
        raise PlanTimeout(f"no answer from the plan server within {1 + self.retries} x {self.timeout_s:g} s")

    def send_obstacle(self, message: bytes) -> None:
        """Send the robot's obstacle message (its Z int8 bytes) and wait until the server has it."""
        if self._request(frame.plan_obstacle(message)) != frame.PLAN_ACK:
            raise frame.FrameError("kind", "the server's answer to an obstacle message is not an acknowledgement")

    def step(self, _z: Any, current: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The server's proposed next waypoints (n, 2) from ``current`` towards ``goal`` (n, 2 each), in
        requests of at most MAX_PLAN_PAIRS pairs; ``_z`` is ignored (the server holds the obstacle message)."""
        n, k = len(current), frame.MAX_PLAN_PAIRS
        parts = [frame.read_plan_answer(self._request(frame.plan_steps(current[i:i + k], goal[i:i + k])))
                 for i in range(0, n, k)]
        out = np.concatenate(parts) if parts else np.zeros((0, 2))
        if len(out) != n:
            raise frame.FrameError("length", f"{len(out)} waypoints answered for {n} asked")
        return out

    def close(self) -> None:
        for h in (self._sub, self._pub):
            try:
                h.undeclare()
            except Exception:  # the session may be closed already
                pass
