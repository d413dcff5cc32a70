"""The robot's end of the link: numbers each message, frames and sends it, resends what the server has
not answered, and hands each result to the application once, matched to its input.

Delivery: every message keeps its full sequence number until a result for it arrives; a message
unanswered after the retransmission timeout is sent again, so a server restart or a dropped link costs
time, not results.  The timeout is TCP's: smoothed round trip + 4 x its mean deviation (1-4 s),
doubled after each timeout until a fresh round trip is measured (Karn), so a queue that builds up at
the server is not mistaken for loss.  A result is delivered only if its message is still pending, so
late or repeated answers (a resend that crossed its own result) are counted and dropped.  The window
bounds the messages in flight (and the robot's memory).

Results are trusted only as far as the link allows: one on another key than this robot's own ``out`` key
(a wildcard put reaches every robot), one that fails its codec or tag check (with a tag key, results are
tagged like requests), one for a sequence number never sent, and a second result that disagrees with
the one delivered (``same_result``; without a tag a peer can answer before the server) are each counted
(:class:`LinkStats`); :attr:`RobotLink.suspect_results` sums them.

Entropy-coded payloads (``prior`` given): each frame's messages (a batch, or a run of resends) go as one
range-coded block under the prior table (:func:`tasknet_edge.codec.message.code_block`, in a block frame,
:func:`tasknet_edge.link.frame.encode_block`); the messages are kept as int8 bytes, so a resend is coded
afresh with whatever else goes in its frame.

Standard library (numpy only through :mod:`tasknet_edge.codec.message` for entropy-coded blocks); driven by
:meth:`RobotLink.poll` from one thread (Zenoh's callback only appends to a deque).
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tasknet_edge.codec import message as msg
from tasknet_edge.link import frame
from tasknet_edge.link.emulator import EmulatedLink
from tasknet_edge.link.transport import robot_key

MIN_RTO, MAX_RTO, INITIAL_RTO = 1.0, 4.0, 1.0  # RFC 6298: never under 1 s


@dataclass(slots=True)
class LinkStats:
    """What one link has sent and received (plain counters: they are updated per message)."""

    frames_sent: int = 0
    messages_sent: int = 0
    bytes_sent: int = 0
    payload_bytes_sent: int = 0  # as sent: the coded blocks' bytes for entropy-coded payloads
    resent: int = 0
    results: int = 0
    duplicate_results: int = 0
    bad_results: int = 0  # failed the codec, format or tag check
    wrong_key_results: int = 0  # arrived on a key other than this robot's out key (e.g. a wildcard)
    unsolicited_results: int = 0  # for a sequence number this robot never sent
    conflicting_results: int = 0  # a second result for a message, unlike the one delivered
    result_bytes_received: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


@dataclass(slots=True)
class Pending:
    payload: bytes
    context: Any
    submitted: float
    sent: float = -1.0  # -1: waiting for a batch to fill
    tries: int = 0


@dataclass(frozen=True)
class Delivered:
    """One answered message: its sequence number, the caller's context, the result payload, latency."""

    seq: int
    context: Any
    result: bytes
    latency_s: float


class RobotLink:
    """One robot's sender/receiver over a Zenoh session (see the module docstring).

    ``batch`` > 1 packs up to that many queued messages into one frame, waiting at most ``batch_wait_s``
    for the batch to fill.  ``min_rto_s`` lowers the 1 s floor of the resend timeout where round trips
    are known to be short and steady.  ``uplink``/``downlink`` put an :class:`EmulatedLink` in each direction.
    ``prior`` (a prior table [Z, 256]) sends each frame's messages, all Z bytes, as one entropy-coded block.
    """

    def __init__(self, session: Any, robot_id: str, codec: int, *, window: int = 64, batch: int = 1,
                 batch_wait_s: float = 0.002, tag_key: bytes | None = None, epoch: str | None = None,
                 uplink: EmulatedLink | None = None, downlink: EmulatedLink | None = None,
                 min_rto_s: float = MIN_RTO, prior: Any = None, clock: Callable[[], float] = time.perf_counter,
                 same_result: Callable[[bytes, bytes], bool] = bytes.__eq__):
        if not 1 <= batch <= frame.MAX_BATCH:
            raise ValueError(f"batch must be 1..{frame.MAX_BATCH}, got {batch}")
        if not 1 <= window <= frame.SEQ_MOD // 4:
            raise ValueError(f"window must be 1..{frame.SEQ_MOD // 4}, got {window}")
        self.codec, self.window, self.batch, self.batch_wait_s = codec, window, batch, batch_wait_s
        self.tag_key, self.clock, self.min_rto = tag_key, clock, min_rto_s
        self.epoch = epoch or os.urandom(4).hex()
        self.key_in = robot_key(robot_id, self.epoch, "in")
        self.key_out = robot_key(robot_id, self.epoch, "out")
        self.uplink, self.downlink = uplink, downlink
        self.prior = None if prior is None else msg.check_prior(prior)
        self.next_seq = 0
        self.pending: collections.OrderedDict[int, Pending] = collections.OrderedDict()  # oldest send first
        self._unsent: list[int] = []
        self._inbox: collections.deque[tuple[str, bytes]] = collections.deque()
        self.same_result = same_result
        self._answered: collections.OrderedDict[int, bytes] = collections.OrderedDict()  # recent results, to compare
        self._answered_kept = max(1024, 4 * window)
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.backoff = 1  # doubles on each timeout until a fresh round trip is measured (Karn)
        self.stats = LinkStats()
        self._session = session
        self._key = session.declare_keyexpr(self.key_in)  # frames then carry a numeric id, not the key (~25 B)
        self._pub = session.declare_publisher(self._key)
        self._sub = session.declare_subscriber(
            self.key_out, lambda s: self._inbox.append((str(s.key_expr), s.payload.to_bytes())))

    @property
    def suspect_results(self) -> int:
        """Results that were rejected or disagreed with the one delivered: a sign that someone else answers."""
        st = self.stats
        return st.bad_results + st.wrong_key_results + st.unsolicited_results + st.conflicting_results

    @property
    def rto(self) -> float:
        base = max(self.min_rto, INITIAL_RTO if self.srtt is None else self.srtt + 4 * self.rttvar)
        return min(MAX_RTO, base * self.backoff)

    def can_submit(self) -> bool:
        return len(self.pending) < self.window

    def submit(self, payload: bytes, context: Any = None) -> int:
        """Queue one message; returns its sequence number.  Call only when :meth:`can_submit`."""
        if not self.can_submit():
            raise RuntimeError("window full: poll() until can_submit()")
        if self.prior is not None and len(payload) != len(self.prior):
            raise ValueError(f"a message of {len(payload)} B where the prior table codes {len(self.prior)} B")
        seq = self.next_seq
        self.next_seq += 1
        self.pending[seq] = Pending(bytes(payload), context, self.clock())
        self._unsent.append(seq)
        if len(self._unsent) >= self.batch:
            self._send(self._unsent)
            self._unsent = []
        return seq

    def _send(self, seqs: list[int]) -> None:
        now, st, pending = self.clock(), self.stats, self.pending
        emulate = self.uplink is not None and self.uplink.active
        for start, n in frame.runs(seqs) if len(seqs) > 1 else ((0, 1),):
            part = seqs[start:start + n]
            entries = [pending[s] for s in part]
            if self.prior is None:
                data = frame.encode(self.codec, part[0], [p.payload for p in entries], tag_key=self.tag_key,
                                    key_expr=self.key_in)
                st.payload_bytes_sent += sum(len(p.payload) for p in entries)
            else:
                block = msg.code_block(msg.from_bytes(b"".join(p.payload for p in entries), len(self.prior)),
                                       self.prior)
                data = frame.encode_block(self.codec, part[0], n, block, tag_key=self.tag_key, key_expr=self.key_in)
                st.payload_bytes_sent += len(block)
            st.frames_sent += 1
            st.bytes_sent += len(data)
            st.messages_sent += n
            for s, p in zip(part, entries, strict=True):
                st.resent += p.tries > 0
                p.tries += 1
                p.sent = now
                pending.move_to_end(s)
            if emulate:
                self.uplink.push(now, data, data)  # type: ignore[union-attr]
            else:
                self._pub.put(data)

    def poll(self) -> list[Delivered]:
        """Send what is due, take in results; returns the newly answered messages."""
        now = self.clock()
        if self._unsent and now - self.pending[self._unsent[0]].submitted >= self.batch_wait_s:
            self._send(self._unsent)
            self._unsent = []
        if self.uplink is not None:
            for data in self.uplink.due(now):
                self._pub.put(data)
        out: list[Delivered] = []
        while self._inbox:
            key, data = self._inbox.popleft()
            if self.downlink is not None and self.downlink.active:
                self.downlink.push(now, data, (key, data))
            else:
                out += self._receive(key, data, now)
        if self.downlink is not None:
            for key, data in self.downlink.due(now):
                out += self._receive(key, data, now)
        overdue, rto = [], self.rto
        for seq, p in self.pending.items():  # ordered by last send: stop at the first not yet due
            if p.sent < 0:
                continue
            if now - p.sent < rto:
                break
            overdue.append(seq)
        if overdue:
            self.backoff = min(self.backoff * 2, 64)
            self._send(sorted(overdue))
        return out

    def _receive(self, key: str, data: bytes, now: float) -> list[Delivered]:
        st = self.stats
        st.result_bytes_received += len(data)
        if key != self.key_out:
            st.wrong_key_results += 1
            return []
        try:
            f = frame.decode(data, codec=self.codec, tag_key=self.tag_key, key_expr=self.key_out)
        except frame.FrameError:
            st.bad_results += 1
            return []
        out = []
        for i, result in enumerate(f.payloads):
            seq = frame.unwrap((f.seq + i) % frame.SEQ_MOD, self.next_seq - 1)
            p = self.pending.pop(seq, None)
            if p is None:
                if not 0 <= seq < self.next_seq:
                    st.unsolicited_results += 1
                elif seq in self._answered and not self.same_result(self._answered[seq], result):
                    st.conflicting_results += 1
                else:
                    st.duplicate_results += 1
                continue
            self._answered[seq] = result
            if len(self._answered) > self._answered_kept:
                self._answered.popitem(last=False)
            if p.tries == 1:  # Karn: only unambiguous round trips update the estimate
                rtt = now - p.sent
                self.backoff = 1
                if self.srtt is None:
                    self.srtt, self.rttvar = rtt, rtt / 2
                else:
                    self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
                    self.srtt = 0.875 * self.srtt + 0.125 * rtt
            st.results += 1
            out.append(Delivered(seq, p.context, result, now - p.submitted))
        return out

    def close(self) -> None:
        """Stop receiving (pending messages are abandoned: a restarted robot resubmits its own)."""
        for undeclare in (self._sub.undeclare, self._pub.undeclare, lambda: self._session.undeclare(self._key)):
            try:
                undeclare()
            except Exception:  # the session may already be closed
                pass
