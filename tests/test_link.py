"""The link: frame format, delivery, the server's defences (hostile peers included), Zenoh on loopback and
over mutual TLS, the two commands.

Most tests drive the real server and robot classes through an in-process stand-in for Zenoh (``Bus``),
so they are exact and take milliseconds; the Zenoh tests use ``tcp/127.0.0.1`` on free ports with
multicast scouting off (``tasknet_edge.link.transport``), and every loop has a deadline.
"""

from __future__ import annotations

import fnmatch
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasknet_edge.link import frame
from tasknet_edge.link.client import RobotLink
from tasknet_edge.link.emulator import EmulatedLink
from tasknet_edge.link.server import LinkServer

ROOT = Path(__file__).resolve().parents[1]
CODEC, Z = 0x2A5, 3


# ---------------------------------------------------------------- an in-process stand-in for Zenoh
class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, key: str, data: bytes):
        self.key_expr, self.payload = key, _Payload(data)


class _Entity:
    def __init__(self, bus: Bus, key: str, callback=None):
        self.bus, self.key, self.callback = bus, key, callback

    def put(self, data: bytes) -> None:
        self.bus.put(self.key, data)

    def undeclare(self) -> None:
        if self in self.bus.subs:
            self.bus.subs.remove(self)


def _chunk_meets(a: str, b: str) -> bool:
    return a == b or "*" in a and fnmatch.fnmatchcase(b, a.replace("$*", "*")) or \
        "*" in b and fnmatch.fnmatchcase(a, b.replace("$*", "*"))


def intersects(a: list[str], b: list[str]) -> bool:
    """Whether two key expressions (as chunks) share a key, as Zenoh decides where a put goes: ``*`` one
    chunk, ``**`` any number of chunks, ``$*`` part of a chunk, on either side."""
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return intersects(a[1:], b) or intersects(a, b[1:])
    if b[0] == "**":
        return intersects(b, a)
    return _chunk_meets(a[0], b[0]) and intersects(a[1:], b[1:])


class Bus:
    """Publish/subscribe by key expression, delivered at once to every subscriber whose expression
    intersects the put's (a put on a wildcard key reaches them all, as in Zenoh); also the session."""

    def __init__(self):
        self.subs: list[_Entity] = []
        self.puts = 0

    def declare_keyexpr(self, key: str) -> str:
        return key

    def undeclare(self, _key: str) -> None:
        pass

    def declare_publisher(self, key: str) -> _Entity:
        return _Entity(self, key)

    def declare_subscriber(self, key: str, callback) -> _Entity:
        sub = _Entity(self, key, callback)
        self.subs.append(sub)
        return sub

    def put(self, key: str, data: bytes) -> None:
        self.puts += 1
        for s in list(self.subs):
            if intersects(key.split("/"), s.key.split("/")):
                s.callback(_Sample(key, bytes(data)))


def decode_stand_in(q: np.ndarray) -> np.ndarray:
    """The stand-in decoder: every byte of the message, transformed (2x + 1), so a result names the very
    message it answers and one matched to another message or robot differs."""
    return q.astype(np.float32) * 2 + 1


def answered(result: bytes) -> bytes:
    """The message a stand-in result answers (the inverse of :func:`decode_stand_in` on float16 values)."""
    v = np.frombuffer(result, np.float16).astype(np.float32)
    return ((v - 1) / 2).astype(np.int8).tobytes()


def make_server(bus, log: list[str] | None = None, **kw) -> LinkServer:
    return LinkServer(bus, CODEC, Z, decode_stand_in, frame.value_results,
                      log=(log.append if log is not None else lambda s: None), **kw)


def payload(i: int, robot: int = 0) -> bytes:
    """Message ``i`` of robot number ``robot``: distinct for every robot and every i < 65536."""
    return bytes([robot % 256, i % 256, (i >> 8) % 256])


def prior_of(payloads: list[bytes]) -> np.ndarray:
    """A prior table fitted on these messages (as an export fits one on the training split's)."""
    from tasknet_edge.codec import message as msg

    sym = np.frombuffer(b"".join(payloads), np.int8).reshape(len(payloads), -1).astype(np.int64) + 128
    return msg.prior_table(np.stack([np.bincount(col, minlength=msg.CODES) for col in sym.T]))


# ---------------------------------------------------------------- the frame format
def test_header_costs_what_the_issue_allows():
    single = frame.encode(CODEC, 9, [payload(1)])
    assert len(single) - Z == frame.HEADER_BYTES == 4
    batch = frame.encode(CODEC, 9, [payload(i) for i in range(8)])
    assert (len(batch) - 8 * Z) / 8 == 0.75 == frame.overhead_bytes(8, Z) / 8
    assert frame.overhead_bytes(6, Z) / 6 <= 1.0 < frame.overhead_bytes(5, Z) / 5
    assert frame.overhead_bytes(1, Z, tag=True) == 4 + frame.TAG_BYTES


def test_split_bench_counts_the_real_header():
    from tasknet_edge.bench.split import HEADER_BYTES

    assert HEADER_BYTES == frame.HEADER_BYTES


@pytest.mark.parametrize("sizes", [[3], [3] * 8, [1, 200, 3000, 2], [300] * 3, [5] * frame.MAX_BATCH])
def test_frames_round_trip(sizes):
    rng = np.random.default_rng(len(sizes))
    ps = [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in sizes]
    f = frame.decode(frame.encode(CODEC, 65534, ps), codec=CODEC)
    assert f.payloads == ps and f.codec_id == CODEC and f.seq == 65534
    assert f.seqs()[:3] == [65534, 65535, 0][:len(ps)]


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=64))
def test_any_bytes_either_parse_or_raise_frame_error(data):
    try:
        f = frame.decode(data)
    except frame.FrameError as e:
        assert e.kind in {"truncated", "version", "codec", "length", "oversized", "auth"}
    else:
        assert f.payloads and all(1 <= len(p) <= frame.MAX_PAYLOAD for p in f.payloads)


def test_every_truncation_of_a_batch_is_refused():
    for ps in ([payload(i) for i in range(5)], [b"a", b"bcd" * 50, b"ef"]):
        data = frame.encode(CODEC, 3, ps)
        for cut in range(len(data)):
            with pytest.raises(frame.FrameError):
                frame.decode(data[:cut])


@pytest.mark.parametrize("mutate,kind", [
    (lambda d: bytes([d[0] & 0x3F | 0x80]) + d[1:], "version"),  # version 2
    (lambda d: d[:1] + bytes([d[1] ^ 1]) + d[2:], "codec"),
    (lambda d: d + bytes(frame.MAX_FRAME), "oversized"),
    (lambda d: d[:4] + bytes([1, 0]) + b"\xff\xff\x7f" + bytes(8), "oversized"),  # a varint length too big
])
def test_bad_frames_say_why(mutate, kind):
    data = frame.encode(CODEC, 1, [payload(1), payload(2)])
    with pytest.raises(frame.FrameError) as e:
        frame.decode(mutate(data), codec=CODEC)
    assert e.value.kind == kind


def test_tags_verify_and_bind_the_key():
    key = b"k" * 32
    data = frame.encode(CODEC, 1, [payload(1)], tag_key=key, key_expr="tasknet/a/1/in")
    assert len(data) == frame.HEADER_BYTES + Z + frame.TAG_BYTES
    assert frame.decode(data, tag_key=key, key_expr="tasknet/a/1/in").payloads == [payload(1)]
    for k, expr, d in ((b"x" * 32, "tasknet/a/1/in", data), (key, "tasknet/b/1/in", data),
                       (key, "tasknet/a/1/in", frame.encode(CODEC, 1, [payload(1)])),
                       (key, "tasknet/a/1/in", data[:-1] + bytes([data[-1] ^ 1]))):
        with pytest.raises(frame.FrameError) as e:
            frame.decode(d, tag_key=k, key_expr=expr)
        assert e.value.kind == "auth"


def test_codec_id_and_sequence_numbers():
    a, b = frame.codec_id("1" * 64, "2" * 64), frame.codec_id("1" * 64, "3" * 64)
    assert 0 <= a < 4096 and a != b and a == frame.codec_id("1" * 64, "2" * 64)
    for ref in (0, 5, 65535, 65536, 1_000_000):
        for full in (ref - 30000, ref - 1, ref, ref + 1, ref + 30000):
            assert frame.unwrap(full % frame.SEQ_MOD, ref) == full
    assert frame.runs([4, 5, 6, 9, 10, 2]) == [(0, 3), (3, 2), (5, 1)]
    assert frame.runs(list(range(600))) == [(0, 256), (256, 256), (512, 88)]


def test_emulated_link_rate_delay_and_loss():
    link = EmulatedLink(8000.0, 0.010, 0.0)  # 1 kB/s
    for i in range(3):
        link.push(0.0, bytes(100), i)  # 0.1 s each on the wire
    assert link.due(0.109) == [] and link.due(0.111) == [0] and link.due(0.305) == [1] and link.due(0.32) == [2]
    lossy = EmulatedLink(None, 0.0, 0.05, seed=3)
    for i in range(20000):
        lossy.push(0.0, b"x", i)
    assert 0.04 < lossy.lost / 20000 < 0.06 and len(lossy.due(0.0)) == 20000 - lossy.lost


# ---------------------------------------------------------------- delivery (robot <-> server, in process)
def test_results_match_inputs_across_a_wrap_of_the_sequence_numbers():
    bus = Bus()
    server = make_server(bus, max_batch=64)
    robot = RobotLink(bus, "r1", CODEC, window=64, batch=4)
    robot.next_seq = frame.SEQ_MOD - 100  # as if it had been running a while
    got: dict[int, bytes] = {}
    for i in range(400):
        robot.submit(payload(i), i)
        if not robot.can_submit() or i == 399:
            time.sleep(0.003)  # let the last partial batch go
            robot.poll()
            while server.step(time.perf_counter()):
                pass
            got.update({d.context: d.result for d in robot.poll()})
    assert sorted(got) == list(range(400))
    assert all(answered(r) == payload(i) for i, r in got.items())
    assert robot.stats.resent == 0 and robot.stats.duplicate_results == 0


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_unanswered_messages_are_resent_and_answered_once():
    """A server that was down (first sends lost), then answers everything twice: each input gets exactly
    one result, the duplicates are counted, and nothing is matched to the wrong input."""
    bus, clock = Bus(), Clock()
    robot = RobotLink(bus, "r1", CODEC, window=16, clock=clock)
    for i in range(10):
        robot.submit(payload(i), i)  # nobody subscribed: all lost
    assert robot.poll() == []
    server = make_server(bus)
    clock.t += 1.1  # past the initial 1 s timeout
    assert robot.poll() == [] and robot.stats.resent == 10
    server.step(time.perf_counter())
    first = robot.poll()
    clock.t += 5.0
    robot.poll()  # everything was answered: nothing is due again
    assert robot.stats.resent == 10
    for i in range(10):  # the server answers the same sequence numbers again (e.g. a resend crossed its result)
        again = frame.value_results(decode_stand_in(np.frombuffer(payload(i), np.int8)[None]))[0]
        bus.put(robot.key_out, frame.encode(CODEC, i, [again]))
    assert robot.poll() == []
    assert sorted(d.context for d in first) == list(range(10)) and robot.stats.duplicate_results == 10
    assert all(answered(d.result) == payload(d.context) for d in first)
    assert robot.suspect_results == 0  # the same answers again are no sign of forgery


def test_a_lossy_link_loses_nothing():
    bus = Bus()
    server = make_server(bus)
    robot = RobotLink(bus, "r1", CODEC, window=32, uplink=EmulatedLink(None, 0, 0.1, 1),
                      downlink=EmulatedLink(None, 0, 0.1, 2), min_rto_s=0.05)
    got, i, deadline = {}, 0, time.perf_counter() + 20
    while len(got) < 200 and time.perf_counter() < deadline:
        while i < 200 and robot.can_submit():
            robot.submit(payload(i), i)
            i += 1
        robot.poll()
        server.step(time.perf_counter())
        for d in robot.poll():
            assert d.context not in got
            got[d.context] = d.result
        time.sleep(0.002)
    assert len(got) == 200 and robot.stats.resent > 0
    assert all(answered(r) == payload(k) for k, r in got.items())


# ---------------------------------------------------------------- the server's defences
def test_bad_input_is_dropped_with_one_line_each_and_others_are_served():
    bus, log = Bus(), []
    server = make_server(bus, log, per_robot_limit=32, queue_limit=256)
    good = RobotLink(bus, "good", CODEC, window=8)
    bad = "tasknet/evil/0/in"
    attacks = {
        "truncated": frame.encode(CODEC, 0, [payload(1), payload(2)])[:-1],
        "codec": frame.encode(CODEC ^ 1, 0, [payload(1)]),
        "oversized": bytes([0x60 | (CODEC >> 8), CODEC & 0xFF, 0, 0, 1]) + bytes(frame.MAX_FRAME),
        "length": frame.encode(CODEC, 0, [b"12345"]),  # not Z bytes
        "version": b"\x00\x01\x02\x03\x04",
    }
    for data in attacks.values():
        bus.put(bad, data)
    assert dict(server.errors) == dict.fromkeys(attacks, 1)
    assert len(log) == len(attacks) and all(line.startswith("dropped frame from evil/0: ") for line in log)
    for i in range(500):  # a flood of valid frames from one robot
        bus.put(bad, frame.encode(CODEC, i, [payload(i)]))
    assert server.errors["flood"] == 500 - 32 and server.snapshot()["queued_now"] == 32
    for i in range(8):
        good.submit(payload(i), i)
    while server.step(time.perf_counter()):
        pass
    assert sorted(d.context for d in good.poll()) == list(range(8))
    assert server.high_water["queued_messages"] <= 32 + 8
    assert len(log) <= 2 * 10 and server.log.suppressed > 0  # at most 10 lines a second, the rest counted


def test_an_entropy_coded_server_decodes_blocks_and_refuses_the_rest():
    """With a prior table the server takes each frame's payload as one entropy-coded block of its messages;
    separate payloads and damaged blocks are dropped, and an int8 server drops blocks."""
    from tasknet_edge.codec import message as msg

    q = np.random.default_rng(0).integers(-128, 128, size=(40, Z)).astype(np.int8)
    counts = np.ones((Z, 256))
    counts[:, :8] = 500
    table = msg.prior_table(counts)
    bus, log, got = Bus(), [], []
    bus.declare_subscriber("tasknet/r/0/out", lambda s: got.append(frame.decode(s.payload.to_bytes(), codec=CODEC)))
    server = make_server(bus, log, prior=table)
    block = msg.code_block(q[:32], table)
    bus.put("tasknet/r/0/in", frame.encode_block(CODEC, 0, 32, block))
    bus.put("tasknet/r/0/in", frame.encode_block(CODEC, 32, 1, msg.code_block(q[32:33], table)))
    bus.put("tasknet/r/0/in", frame.encode(CODEC, 33, [q[33].tobytes(), q[34].tobytes()]))
    bus.put("tasknet/r/0/in", frame.encode_block(CODEC, 35, 5, msg.code_block(q[35:40], table) + b"\x01"))
    while server.step(time.perf_counter()):
        pass
    answers = sorted((s, answered(p)) for f in got for s, p in zip(f.seqs(), f.payloads, strict=True))
    assert answers == [(i, q[i].tobytes()) for i in range(33)]
    assert dict(server.errors) == {"length": 1, "coding": 1}
    plain = make_server(bus2 := Bus())
    bus2.put("tasknet/r/0/in", frame.encode_block(CODEC, 0, 32, block))
    assert dict(plain.errors) == {"length": 1}


def test_an_entropy_coded_robot_sends_one_block_per_frame():
    """``RobotLink(prior=...)`` codes each batch (and each run of resends) as one block frame: every input is
    answered by an entropy server, in fewer payload bytes than int8; an int8 server drops every such frame."""
    from tasknet_edge.codec import message as msg

    sent = [payload(i) for i in range(64)]
    table = prior_of(sent)
    bus, clock, frames = Bus(), Clock(), []
    bus.declare_subscriber("tasknet/*/*/in", lambda s: frames.append(frame.decode(s.payload.to_bytes())))
    server = make_server(bus, prior=table)
    plain = make_server(bus)
    robot = RobotLink(bus, "r1", CODEC, window=64, batch=8, prior=table, clock=clock)
    for i, p in enumerate(sent):
        robot.submit(p, i)
    assert [f.count for f in frames] == [8] * 8 and all(f.block == 8 for f in frames)
    assert b"".join(msg.to_bytes(msg.decode_block(f.payloads[0], 8, table)) for f in frames) == b"".join(sent)
    st = robot.stats
    assert st.payload_bytes_sent == sum(len(f.payloads[0]) for f in frames) < 64 * Z
    assert st.bytes_sent == st.payload_bytes_sent + 8 * frame.overhead_bytes(8, Z, block=True)
    assert dict(plain.errors) == {"length": 8}
    plain.close()
    while server.step(time.perf_counter()):
        pass
    got = {d.context: d.result for d in robot.poll()}
    assert got.keys() == set(range(64)) and server.errors == {}
    assert all(answered(r) == sent[i] for i, r in got.items())
    for i in range(64, 67):  # a partial batch, sent once the batch wait is over, unanswered (the server is not
        robot.submit(payload(i), i)  # stepped), then resent as one new block of 3
    for dt in (0.01, 1.1):
        clock.t += dt
        robot.poll()
    assert robot.stats.resent == 3 and [f.block for f in frames[8:]] == [3, 3]
    with pytest.raises(ValueError, match="prior table codes 3 B"):
        robot.submit(b"12345")


def test_server_memory_is_bounded_by_the_queue_limit():
    bus = Bus()
    server = make_server(bus, per_robot_limit=64, queue_limit=256, max_batch=64)
    for r in range(40):  # 40 robots x 100 messages, nobody draining
        for i in range(0, 100, 4):
            bus.put(f"tasknet/r{r}/0/in", frame.encode(CODEC, i, [payload(i + k) for k in range(4)]))
    snap = server.snapshot()
    assert snap["queued_now"] == 256 and snap["high_water"]["queued_messages"] == 256
    assert server.errors["overload"] + server.errors["flood"] == 40 * 25 - 256 // 4
    assert sum(len(it[2]) for r in server._turns.values() for it in r.items) == 256 * Z  # payload bytes held: queue limit x Z
    n = server.step(time.perf_counter())
    assert n == 64 and server.snapshot()["queued_now"] == 192


def test_tagged_server_refuses_untagged_robots():
    bus = Bus()
    key = b"s" * 32
    server = make_server(bus, tag_key=key)
    good = RobotLink(bus, "good", CODEC, tag_key=key)
    plain = RobotLink(bus, "plain", CODEC)
    good.submit(payload(1), 1)
    plain.submit(payload(2), 2)
    server.step(time.perf_counter())
    assert [d.context for d in good.poll()] == [1] and plain.poll() == []
    assert server.errors["auth"] == 1 and good.stats.bytes_sent == frame.HEADER_BYTES + Z + frame.TAG_BYTES


# ---------------------------------------------------------------- hostile peers (no tag unless said)
def _drain(server: LinkServer) -> None:
    while server.step(time.perf_counter()):
        pass


def _served(robot: RobotLink, n: int, server: LinkServer, robot_no: int = 0, start: int = 0) -> dict[int, bytes]:
    """Submit messages start..n-1 of robot number ``robot_no``, let the server answer; returns context -> result."""
    got: dict[int, bytes] = {}
    for i in range(start, n):
        robot.submit(payload(i, robot_no), i)
        if not robot.can_submit() or i == n - 1:
            time.sleep(0.003)
            got.update({d.context: d.result for d in robot.poll()})  # sends a partial batch
            _drain(server)
            got.update({d.context: d.result for d in robot.poll()})
    return got


@pytest.mark.parametrize("key", ["tasknet/*/*/in", "tasknet/**/in", "tasknet/**", "tasknet/vic$*/*/in",
                                 "tasknet/victim/*/in", "tasknet/*/e1/in"])
def test_the_server_takes_and_answers_concrete_keys_only(key):
    """A frame on a wildcard key would be answered on a wildcard out key, which reaches every robot (a peer
    pre-answered a victim's sequence numbers this way): such frames are dropped as ``key``, nothing is
    answered on them, and the victim's own answers are its messages'."""
    bus, log = Bus(), []
    server = make_server(bus, log)
    victim = RobotLink(bus, "victim", CODEC, window=64, epoch="e1")
    for i in range(40):  # the attacker's answers-to-be: valid frames for the victim's next sequence numbers
        bus.put(key, frame.encode(CODEC, i, [payload(i, 9)]))
    _drain(server)
    assert server.errors["key"] == 40 and server.stats["frames_out"] == 0 and victim.poll() == []
    assert all(line.startswith(f"dropped frame from {key!r}: key:") for line in log[:10])
    got = _served(victim, 40, server)
    assert sorted(got) == list(range(40)) and all(answered(r) == payload(i) for i, r in got.items())
    st = victim.stats  # a put on tasknet/** reached the victim's own subscriber too: counted, not delivered
    assert st.conflicting_results == st.unsolicited_results == st.bad_results == 0
    assert st.wrong_key_results == (40 if key == "tasknet/**" else 0)


def test_a_result_on_a_wildcard_key_reaches_no_robot():
    """Any peer can put on ``tasknet/*/*/out``: the robot takes results only on its own out key, counts the
    rest, and its answers stay its own."""
    bus = Bus()
    server = make_server(bus)
    victim = RobotLink(bus, "victim", CODEC, window=64)
    forged = frame.value_results(decode_stand_in(np.zeros((1, Z), np.int8)))[0]
    for i in range(32):
        bus.put("tasknet/*/*/out", frame.encode(CODEC, i, [forged]))
        bus.put("tasknet/**", frame.encode(CODEC, i, [forged]))
    got = _served(victim, 32, server)
    assert all(answered(r) == payload(i) for i, r in got.items()) and len(got) == 32
    assert victim.stats.wrong_key_results == 64 and victim.suspect_results == 64


def test_limits_hold_per_robot_id_whatever_epochs_it_claims(monkeypatch):
    """300k frames on fresh epochs once made 8,155 "robots" that filled the queue: epochs of one robot id
    share its limit, and new epochs of an id are let in a few a second.  The floods arrive within one instant
    of the server's clock, so no allowance refills while they are sent (on a loaded machine it would)."""
    from types import SimpleNamespace

    import tasknet_edge.link.server as server_mod
    from tasknet_edge.link.server import EPOCH_BURST

    bus = Bus()
    server = make_server(bus, per_robot_limit=64, queue_limit=512, max_batch=64)
    victim = RobotLink(bus, "victim", CODEC, window=32)
    got = _served(victim, 8, server)  # the victim is known before the flood
    with monkeypatch.context() as m:
        instant = time.perf_counter()
        m.setattr(server_mod, "time", SimpleNamespace(perf_counter=lambda: instant, monotonic=time.monotonic))
        for k in range(5000):
            bus.put(f"tasknet/flood/{k:08x}/in", frame.encode(CODEC, k, [payload(k, 7)] * 4))
        # the first frame makes the robot id known, its allowance lets in EPOCH_BURST more epochs
        assert server.errors["new_epoch"] == 5000 - 1 - EPOCH_BURST and server.snapshot()["queued_now"] <= 64
        for k in range(5000):  # the epochs it was let in (the last EPOCH_BURST are kept): still one robot's share
            bus.put(f"tasknet/flood/{k % EPOCH_BURST + 1:08x}/in", frame.encode(CODEC, k, [payload(k, 7)] * 4))
        assert server.snapshot()["queued_now"] == 64 and server.errors["flood"] > 4000
    got.update(_served(victim, 40, server, start=8))
    assert sorted(got) == list(range(40)) and all(answered(r) == payload(i) for i, r in got.items())


def test_new_robot_ids_are_rate_limited_and_bounded():
    """Fresh robot ids come in a burst, then at ``new_robots_per_s``; at most ``max_robots`` ids are known,
    and a known robot keeps being served meanwhile."""
    from tasknet_edge.link.server import NEW_ROBOT_BURST

    bus = Bus()
    server = make_server(bus, per_robot_limit=64, queue_limit=4096, max_batch=64, new_robots_per_s=1.0)
    victim = RobotLink(bus, "victim", CODEC, window=32)
    got = _served(victim, 8, server)
    for k in range(3000):
        bus.put(f"tasknet/f{k}/0/in", frame.encode(CODEC, k, [payload(k, 5)]))
    assert NEW_ROBOT_BURST <= server.high_water["robots_known"] <= NEW_ROBOT_BURST + 2
    assert server.errors["new_robot"] >= 3000 - NEW_ROBOT_BURST - 2
    capped = make_server(bus2 := Bus(), max_robots=100, new_robots_per_s=1e4)
    for k in range(3000):
        bus2.put(f"tasknet/f{k}/0/in", frame.encode(CODEC, k, [payload(k, 5)]))
    assert capped.high_water["robots_known"] == 100 and capped.errors["robots"] == 2900
    got.update(_served(victim, 40, server, start=8))
    assert sorted(got) == list(range(40)) and all(answered(r) == payload(i) for i, r in got.items())


def test_a_full_queue_makes_room_from_the_heaviest_robot_and_batches_take_turns():
    """Robots that each stay under their limit can still fill the whole queue: a light robot's frame then
    displaces the newest of the heaviest, and the next batch takes one frame of each robot in turn."""
    bus = Bus()
    server = make_server(bus, per_robot_limit=256, queue_limit=1024, max_batch=64)
    victim = RobotLink(bus, "victim", CODEC, window=8)
    for r in range(4):
        for i in range(64):
            bus.put(f"tasknet/heavy{r}/0/in", frame.encode(CODEC, 4 * i, [payload(4 * i + k, r + 1) for k in range(4)]))
    assert server.snapshot()["queued_now"] == 1024 and "overload" not in server.errors
    for i in range(8):
        victim.submit(payload(i), i)
    assert server.errors["overload"] == 2  # two heavy 4-message frames made room for 8 single messages
    server.step(time.perf_counter())  # a batch of 64 in rounds of one frame per robot: 4 of the victim's 8
    first = sorted(d.context for d in victim.poll())
    server.step(time.perf_counter())  # (first in, first out, it would wait for 1024 messages: 16 batches)
    assert first == [0, 1, 2, 3] and sorted(d.context for d in victim.poll()) == [4, 5, 6, 7]


def test_results_are_tagged_like_requests_and_forgeries_are_counted():
    """With a tag key the server tags its results over the robot's out key; a forged result (untagged, or
    tagged with another key) is counted and never delivered, and every delivered answer is its message's."""
    bus = Bus()
    key = frame.mac_key(b"s" * 32)
    server = make_server(bus, tag_key=key)
    robot = RobotLink(bus, "r1", CODEC, window=64, tag_key=key)
    forger = bus.declare_subscriber("tasknet/*/*/in", lambda s: [bus.put(s.key_expr[:-2] + "out", frame.encode(
        CODEC, f.seq, [frame.value_results(np.zeros((1, Z)))[0]], tag_key=k, key_expr=s.key_expr[:-2] + "out"))
        for f in [frame.decode(s.payload.to_bytes())] for k in (None, frame.mac_key(b"x" * 32))])
    got = _served(robot, 20, server)
    assert sorted(got) == list(range(20)) and all(answered(r) == payload(i) for i, r in got.items())
    assert robot.stats.bad_results == 40 and robot.suspect_results == 40
    forger.undeclare()


def test_an_untagged_robot_notices_answers_that_contradict():
    """Without a tag a peer that sees a frame can answer it before the server: the first answer is
    delivered (nothing tells it apart), but the server's different answer is counted as conflicting and
    answers for messages never sent as unsolicited, so the run can say its answers were tampered with."""
    bus = Bus()
    server = make_server(bus)
    robot = RobotLink(bus, "r1", CODEC, window=64)
    wrong = frame.value_results(np.full((1, Z), 99.0))[0]
    bus.declare_subscriber("tasknet/*/*/in", lambda s: bus.put(
        s.key_expr[:-2] + "out", frame.encode(CODEC, frame.decode(s.payload.to_bytes()).seq, [wrong])))
    bus.put(robot.key_out, frame.encode(CODEC, 500, [wrong]))  # an answer ahead of anything sent
    got = _served(robot, 10, server)
    assert len(got) == 10 and all(r == wrong for r in got.values())
    st = robot.stats
    assert st.conflicting_results == 10 and st.unsolicited_results == 1 and robot.suspect_results == 11


def test_tag_key_files_are_bounded_regular_files_read_as_bytes(tmp_path):
    """A FIFO or a device is refused at once (not read), a key's bytes are kept exactly (whitespace
    included), and only a printable text key may end with one newline that is not part of it."""
    import os

    from tasknet_edge.errors import UserError
    from tasknet_edge.link.deploy import read_tag_key

    def key_of(data: bytes) -> bytes:
        (p := tmp_path / "k").write_bytes(data)
        return read_tag_key(str(p))

    binary = b"\x00\x01 \t\n" * 4 + b"\x0b\x0c \n"
    assert key_of(binary) == frame.mac_key(binary) != frame.mac_key(binary.strip())
    text = b"0123456789abcdef" * 2
    assert key_of(text + b"\n") == key_of(text + b"\r\n") == key_of(text) == frame.mac_key(text)
    assert key_of(b" pass phrase with spaces \n") == frame.mac_key(b" pass phrase with spaces ")
    os.mkfifo(fifo := tmp_path / "fifo")
    for path, why in ((fifo, "not a regular file"), ("/dev/zero", "not a regular file"),
                      (tmp_path, "not a regular file"), (tmp_path / "none", "cannot read")):
        with pytest.raises(UserError, match=why):
            read_tag_key(str(path))
    for data, why in ((b"a" * 15, "15-byte key"), (b"a" * 65, "65-byte key"), (b"a" * 4096, "4096 bytes")):
        with pytest.raises(UserError, match=why):
            key_of(data)


def test_serve_refuses_to_listen_beyond_loopback_unprotected():
    """As Redis' protected mode: a non-loopback endpoint needs a tag key or TLS, or --insecure."""
    from tasknet_edge.errors import UserError
    from tasknet_edge.link.server import check_exposure
    from tasknet_edge.link.transport import TlsFiles

    for ep in ("tcp/0.0.0.0:7447", "tcp/192.168.1.4:7447", "tcp/[::]:7447", "tcp/robots.example:7447"):
        with pytest.raises(UserError, match="refusing to listen"):
            check_exposure(ep, tag_key=None, tls=None, insecure=False)
        check_exposure(ep, tag_key=b"k" * 32, tls=None, insecure=False)
        check_exposure(ep, tag_key=None, tls=TlsFiles("c", "k", "a"), insecure=False)
        check_exposure(ep, tag_key=None, tls=None, insecure=True)
    for ep in ("tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"):
        check_exposure(ep, tag_key=None, tls=None, insecure=False)


# ---------------------------------------------------------------- Zenoh on loopback
def _free_endpoint() -> str:
    from tasknet_edge.link.bench import free_port

    return f"tcp/127.0.0.1:{free_port()}"


def _serve_in_thread(endpoint: str, tls=None):
    import threading

    from tasknet_edge.link.transport import open_session

    session = open_session(listen=(endpoint,), tls=tls)
    server = make_server(session)
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            server.step(time.perf_counter() + 0.05)

    th = threading.Thread(target=loop, daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(5)
        server.close()
        session.close()

    return server, close


def _run_until(robot: RobotLink, n: int, got: dict, start: int = 0, seconds: float = 20.0) -> None:
    i, deadline = start, time.perf_counter() + seconds
    while len(got) < n and time.perf_counter() < deadline:
        while i < n and robot.can_submit():
            robot.submit(payload(i), i)
            i += 1
        for d in robot.poll():
            assert d.context not in got, "delivered twice"
            got[d.context] = d.result
        time.sleep(0.001)


def test_zenoh_loopback_survives_a_server_restart_and_a_rude_client():
    from tasknet_edge.link.transport import config, is_loopback, open_session

    endpoint = _free_endpoint()
    assert is_loopback(endpoint)
    assert config(connect=(endpoint,)).get_json("scouting/multicast/enabled") == "false"
    server, close = _serve_in_thread(endpoint)
    session = open_session(connect=(endpoint,))
    try:
        robot = RobotLink(session, "z1", CODEC, window=16)
        got: dict[int, bytes] = {}
        _run_until(robot, 200, got)
        assert len(got) == 200
        host, port = endpoint[4:].rsplit(":", 1)
        for _ in range(3):  # clients that die mid-frame
            with socket.create_connection((host, int(port)), timeout=5) as s:
                s.sendall(b"\x13\x00\x07garbage-half-a-zenoh-frame")
        _run_until(robot, 250, got, start=200)
        assert len(got) == 250  # still serving
        close()  # the server goes away with messages in flight ...
        for i in range(250, 266):
            robot.submit(payload(i), i)
        robot.poll()
        server, close = _serve_in_thread(endpoint)  # ... and comes back on the same port
        _run_until(robot, 400, got, start=266, seconds=30)
        assert sorted(got) == list(range(400)), f"lost {sorted(set(range(400)) - set(got))[:10]}"
        assert all(answered(r) == payload(k) for k, r in got.items())
        assert robot.stats.resent >= 16
    finally:
        session.close()
        close()


# ---------------------------------------------------------------- Zenoh over mutual TLS
def _certificates(d: Path) -> dict[str, object]:
    """A test CA with a server and a client certificate for 127.0.0.1/localhost, and a client certificate of
    another CA; made here with the openssl CLI (private keys live only in this temporary folder)."""
    from tasknet_edge.link.transport import TlsFiles

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for ca in ("ca", "rogue_ca"):
        run("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN=tasknet {ca}")
    for name, ca in (("server", "ca"), ("client", "ca"), ("rogue", "rogue_ca")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", "/CN=localhost")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")
    return {name: TlsFiles(str(d / f"{name}.pem"), str(d / f"{name}.key"), str(d / f"{ca}.pem"))
            for name, ca in (("server", "ca"), ("client", "ca"), ("rogue", "ca"), ("rogue_own_ca", "rogue_ca"))}


@pytest.fixture(scope="session")
def certs(tmp_path_factory) -> dict[str, object]:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed (it makes this test's certificates)")
    return _certificates(tmp_path_factory.mktemp("tls"))


def test_mutual_tls_round_trip_and_peers_without_a_valid_certificate_are_refused(certs):
    """Server and robot on tls/localhost with certificates of one CA: every message answered, each answer its
    own. A peer whose certificate another CA signed, and a plain TCP peer, reach nothing."""
    from tasknet_edge.link.bench import free_port
    from tasknet_edge.link.transport import open_session

    endpoint = f"tls/localhost:{free_port()}"
    server, close = _serve_in_thread(endpoint, tls=certs["server"])
    sessions = [open_session(connect=(endpoint,), tls=certs["client"])]
    try:
        robot = RobotLink(sessions[0], "tls1", CODEC, window=16)
        got: dict[int, bytes] = {}
        _run_until(robot, 100, got, seconds=30)
        assert sorted(got) == list(range(100)) and all(answered(r) == payload(k) for k, r in got.items())
        frames = server.stats["frames_in"]
        strangers = []
        for files, ep in ((certs["rogue"], endpoint), (certs["rogue_own_ca"], endpoint),
                          (None, endpoint.replace("tls/localhost", "tcp/127.0.0.1"))):
            sessions.append(open_session(connect=(ep,), tls=files))
            strangers.append(RobotLink(sessions[-1], f"stranger{len(strangers)}", CODEC, window=8, min_rto_s=0.2))
        deadline = time.perf_counter() + 4
        while time.perf_counter() < deadline:
            for k, s in enumerate(strangers):
                while s.can_submit():
                    s.submit(payload(s.next_seq, k + 1))
                assert s.poll() == []
            time.sleep(0.05)
        assert server.stats["frames_in"] == frames and all(s.stats.results == 0 for s in strangers)
        assert all(s.stats.frames_sent > 8 for s in strangers)  # they kept trying
    finally:
        for s in sessions:
            s.close()
        close()


# ---------------------------------------------------------------- the commands on the tiny export
@pytest.fixture(scope="session")
def tiny(tmp_path_factory, tiny_export):
    t = tiny_export
    data = tmp_path_factory.mktemp("link") / "test.npz"
    x, y = t["data"]["test"]
    np.savez(data, x=x[:64], y=y[:64])
    return {**t, "npz": data}


def _robot_command(tiny, endpoint: str, report: Path, *args: str):
    """``tasknet robot`` on the tiny export's 64 test inputs (in process); returns (exit code, output, report)."""
    from click.testing import CliRunner
    from tasknet_edge.cli.main import main

    res = CliRunner().invoke(main, ["robot", str(tiny["out_dir"]), "--data", str(tiny["npz"]), "--connect", endpoint,
                                    "--out", str(report), *args])
    return res.exit_code, res.output, (json.loads(report.read_text()) if report.is_file() else None)


def test_serve_and_robot_commands_end_to_end(tiny, tmp_path):
    """int8 and entropy-coded payloads, each against a server of its kind: the same answers, those of the
    deployed pair offline; entropy-coded blocks in fewer payload bytes per message; and a robot of the
    other kind is refused as ``codec``, not decoded."""
    from tasknet_edge.link.bench import ServerProcess

    z = tiny["report"]["message_bytes"]
    # a batch waits up to 1 s to fill, so the 64 messages go as two frames of 32 however loaded the machine is
    runs = {"int8": ("--timeout", "30"), "entropy": ("--timeout", "30", "--batch", "32", "--batch-wait-ms", "1000")}
    reports, served = {}, {}
    for kind, args in runs.items():
        srv = ServerProcess(tiny["out_dir"], _free_endpoint(), tmp_path / f"server_{kind}.json", ("--payload", kind),
                            lifetime_s=60)
        srv.start()  # returns once it serves
        try:
            code, out, reports[kind] = _robot_command(tiny, srv.endpoint, tmp_path / f"{kind}.json", "--payload", kind,
                                                      *args)
            assert code == 0, out
            assert "accuracy" in out and f"{kind} payload" in out
            assert kind != "int8" or "4.00 B framing/msg" in out
            if kind == "entropy":  # the other kind: nothing answered, every frame dropped as another codec's
                code, out, wrong = _robot_command(tiny, srv.endpoint, tmp_path / "wrong.json", "--limit", "8",
                                                  "--timeout", "2")
                assert code == 1 and wrong["answered"] == 0, out
        finally:
            served[kind] = srv.stop()
    i8, ent = reports["int8"], reports["entropy"]
    for r in (i8, ent):
        assert r["answered"] == 64 and r["unanswered"] == 0 and r["uplink"]["resent"] == 0
    assert i8["payload"] == "int8" and i8["uplink"]["bytes"] == 64 * (z + frame.HEADER_BYTES)
    assert i8["uplink"]["payload_bytes_per_message"] == z
    assert ent["payload"] == "entropy" and ent["codec_id"] != i8["codec_id"]
    assert ent["uplink"]["frames"] == 2 and ent["uplink"]["payload_bytes_per_message"] < z
    assert ent["uplink"]["bytes"] == ent["uplink"]["payload_bytes"] + 2 * frame.overhead_bytes(32, z, block=True)
    # the link and its coding change nothing: the deployed pair's answers on these inputs, computed offline
    from tasknet_edge.export.runtime import RobotEncoder, ServerDecoder

    x, y = np.load(tiny["npz"])["x"], np.load(tiny["npz"])["y"]
    offline = ServerDecoder(tiny["out_dir"] / "server.onnx").decode_many(RobotEncoder(tiny["out_dir"] / "robot.tflite")
                                                                          .encode_many(x)).argmax(1)
    assert ent["classes"] == i8["classes"] == offline.tolist()
    assert i8["accuracy"] == ent["accuracy"] == pytest.approx(float(np.mean(offline == y)))
    assert served["int8"]["messages"] == 64 and served["int8"]["errors"] == {}
    assert served["entropy"]["messages"] == 64 and set(served["entropy"]["errors"]) == {"codec"}


def test_serve_and_robot_over_mutual_tls(tiny, certs, tmp_path):
    """``--tls-cert/--tls-key/--tls-ca`` on both commands: the robot's answers are the pair's offline ones;
    a robot with another CA's certificate gets none (exit 1)."""
    from tasknet_edge.export.runtime import RobotEncoder, ServerDecoder

    from tasknet_edge.link.bench import ServerProcess, free_port

    def tls_args(files) -> list[str]:
        return ["--tls-cert", files.cert, "--tls-key", files.key, "--tls-ca", files.ca]

    endpoint = f"tls/localhost:{free_port()}"
    srv = ServerProcess(tiny["out_dir"], endpoint, tmp_path / "server.json", tuple(tls_args(certs["server"])),
                        lifetime_s=60)
    srv.start()
    try:
        code, out, report = _robot_command(tiny, endpoint, tmp_path / "r.json", "--timeout", "30",
                                           *tls_args(certs["client"]))
        assert code == 0 and report["answered"] == 64 and report["tls"], out
        code, out, rogue = _robot_command(tiny, endpoint, tmp_path / "rogue.json", "--timeout", "3", "--limit", "4",
                                          *tls_args(certs["rogue"]))
        assert code == 1 and rogue["answered"] == 0, out
    finally:
        served = srv.stop()
    x = np.load(tiny["npz"])["x"]
    offline = ServerDecoder(tiny["out_dir"] / "server.onnx").decode_many(RobotEncoder(tiny["out_dir"] / "robot.tflite")
                                                                          .encode_many(x)).argmax(1)
    assert report["classes"] == offline.tolist() and served["messages"] == 64


def test_a_robot_whose_answers_were_tampered_with_exits_3(tiny, tmp_path):
    """Something on the server's side of the link (a router, a co-located process) answers every frame
    before the server does, with the wrong class; without a tag key nothing tells its answers apart, so
    the robot counts the server's contradicting answers, says so in one line and exits 3, never 0."""
    import threading

    from tasknet_edge.export.runtime import ServerDecoder

    from tasknet_edge.link.deploy import load_deployment
    from tasknet_edge.link.transport import open_session, reply_key

    dep = load_deployment(tiny["out_dir"])
    endpoint = _free_endpoint()
    session = open_session(listen=(endpoint,))
    server = LinkServer(session, dep.codec_id, dep.message_bytes, ServerDecoder(dep.server_model).decode_many,
                        frame.class_results, log=lambda s: None)

    def forge(sample) -> None:
        f = frame.decode(sample.payload.to_bytes())
        wrong = [frame.class_results(np.eye(10)[[9]])[0]] * f.count  # class 9 for everything
        session.put(reply_key(str(sample.key_expr)), frame.encode(dep.codec_id, f.seq, wrong))

    sub = session.declare_subscriber("tasknet/*/*/in", forge)
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            server.step(time.perf_counter() + 0.05)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        code, out, report = _robot_command(tiny, endpoint, tmp_path / "r.json", "--timeout", "30")
    finally:
        stop.set()
        th.join(5)
        sub.undeclare()
        server.close()
        session.close()
    assert code == 3 and report["downlink"]["conflicting_results"] > 0, out
    assert "someone else is answering" in out and "may be forged" in out

@pytest.fixture(scope="session")
def bad_priors(tiny, tmp_path_factory) -> dict[str, Path]:
    """Copies of the tiny export, each with its prior.json wrong one way: not in the manifest (an export from
    before entropy coding), missing, changed after export, or hashed but no prior table (not JSON; Z + 1 rows)."""
    import shutil

    from tasknet_edge.codec import message as msg
    from tasknet_edge.store.artifacts import sha256_bytes

    root, out = tmp_path_factory.mktemp("bad_priors"), {}
    z = tiny["report"]["message_bytes"]
    rehashed = {"corrupt": b'{"format": "tasknet-prior/1", "tab',
                "wrong_z": json.dumps(msg.prior_to_json(msg.prior_table(np.ones((z + 1, msg.CODES))), "scalar")).encode()}
    for name in ("unlisted", "missing", "changed", *rehashed):
        d = out[name] = root / name
        shutil.copytree(tiny["out_dir"], d)
        manifest, prior = json.loads((d / "manifest.json").read_text()), d / "prior.json"
        if name in ("unlisted", "missing"):
            prior.unlink()
            if name == "unlisted":
                del manifest["outputs"]["prior.json"]
        elif name == "changed":
            prior.write_bytes(prior.read_bytes() + b" ")
        else:
            prior.write_bytes(rehashed[name])
            manifest["outputs"]["prior.json"] = sha256_bytes(rehashed[name])
        (d / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_entropy_deployment_reads_the_prior_its_manifest_hashed(tiny, bad_priors):
    """Both ends take the prior from the bytes the export manifest hashed (as verify.load_prior does), and an
    entropy deployment has a codec id of its own; int8 never reads prior.json."""
    from tasknet_edge.export.verify import load_prior

    from tasknet_edge.link.deploy import load_deployment

    i8, ent = load_deployment(tiny["out_dir"]), load_deployment(tiny["out_dir"], payload="entropy")
    assert i8.prior is None and i8.payload == "int8" and ent.payload == "entropy"
    assert np.array_equal(ent.prior, load_prior(tiny["out_dir"], i8.message_bytes)) and ent.codec_id != i8.codec_id
    for d in bad_priors.values():
        assert load_deployment(d).codec_id == i8.codec_id


@pytest.mark.parametrize("args,needle", [
    (["serve", "/nonexistent"], "does not exist"),
    (["serve", "{out}", "--listen", "udp/1.2.3.4"], "is not tcp/HOST:PORT"),
    (["serve", "{out}", "--duration", "-1"], "must be > 0"),
    (["serve", "{out}", "--bogus"], "unrecognized arguments"),
    (["robot", "{out}", "--data", "/nonexistent.npz"], "does not exist"),
    (["robot", "{out}", "--data", "{npz}", "--robot-id", "a/b"], "robot id"),
    (["robot", "{out}", "--data", "{npz}", "--loss", "1.5"], "loss"),
    (["robot", "{out}", "--data", "{npz}", "--link", "2MB/s"], "cannot read link rate"),
    (["bench", "link", "{out}", "--data", "{npz}", "--phases", "nope"], "unknown phase"),
    (["robot", "{out}", "--data", "{npz}", "--payload", "zip"], "invalid choice: 'zip'"),
    (["serve", "{out}", "--payload", "zip"], "invalid choice: 'zip'"),
    (["serve", "{unlisted}", "--payload", "entropy"], "has no prior.json in its manifest"),
    (["robot", "{unlisted}", "--data", "{npz}", "--payload", "entropy"], "or use --payload int8"),
    (["serve", "{missing}", "--payload", "entropy"], "prior.json' is missing from the export"),
    (["robot", "{missing}", "--data", "{npz}", "--payload", "entropy"], "prior.json' is missing from the export"),
    (["serve", "{changed}", "--payload", "entropy"], "prior.json' does not match the SHA-256"),
    (["robot", "{changed}", "--data", "{npz}", "--payload", "entropy"], "prior.json' does not match the SHA-256"),
    (["serve", "{corrupt}", "--payload", "entropy"], "is not a prior table for"),
    (["robot", "{wrong_z}", "--data", "{npz}", "--payload", "entropy"], "prior table of shape"),
    (["serve", "{out}", "--threads", "0"], "--threads 0 must be in 1..256"),
    (["serve", "{out}", "--max-wait-ms", "-1"], "--max-wait-ms -1 must be in 0..1000 ms"),
    (["robot", "{out}", "--data", "{npz}", "--batch-wait-ms", "-1"], "--batch-wait-ms -1 must be in 0..1000 ms"),
    (["serve", "{out}", "--stats-file", "{tmp}/missing/stats.json"], "does not exist (it is not created)"),
    (["serve", "{out}", "--tag-key-file", "{tmp}/fifo"], "is not a regular file"),
    (["robot", "{out}", "--data", "{npz}", "--tag-key-file", "{tmp}/fifo"], "is not a regular file"),
    (["serve", "{out}", "--tag-key-file", "/dev/zero"], "is not a regular file"),
    (["serve", "{out}", "--tag-key-file", "{tmp}/big.key"], "at most 66 are allowed"),
    (["serve", "{out}", "--listen", "tcp/0.0.0.0:7447"], "refusing to listen on tcp/0.0.0.0:7447"),
    (["serve", "{out}", "--listen", "tls/127.0.0.1:7447"], "a tls/ endpoint needs --tls-cert"),
    (["serve", "{out}", "--tls-cert", "{tmp}/big.key"], "missing --tls-key, --tls-ca"),
    (["robot", "{out}", "--data", "{npz}", "--tls-cert", "{tmp}/c.pem", "--tls-key", "{tmp}/k.pem",
      "--tls-ca", "{tmp}/fifo"], "--tls-ca"),
    (["robot", "{out}", "--data", "{npz}", "--tls-cert", "{tmp}/big.key", "--tls-key", "{tmp}/big.key",
      "--tls-ca", "{tmp}/big.key", "--connect", "tls/127.0.0.1:7447"], "--tls-cert '"),  # not PEM
    (["robot", "{out}", "--data", "{npz}", "--tls-cert", "{tmp}/c.pem", "--tls-key", "{tmp}/k.pem",
      "--tls-ca", "{tmp}/c.pem"], "with --tls-cert/--tls-key/--tls-ca give a tls/HOST:PORT endpoint"),
])
def test_bad_input_is_one_line_and_exit_2(tiny, bad_priors, tmp_path, args, needle):
    import os

    os.mkfifo(tmp_path / "fifo")  # read by anything, it would block until someone writes
    (tmp_path / "big.key").write_bytes(b"k" * 4096)
    (tmp_path / "c.pem").write_bytes(b"-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n")
    (tmp_path / "k.pem").write_bytes(b"-----BEGIN PRIVATE KEY-----\nMIIB\n-----END PRIVATE KEY-----\n")
    args = [a.format(out=tiny["out_dir"], npz=tiny["npz"], tmp=tmp_path, **bad_priors) for a in args]
    res = subprocess.run([str(Path(sys.executable).with_name("tasknet")), *args], capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.stderr
    assert not (tmp_path / "missing").exists()


def test_a_changed_model_is_refused(tiny, tmp_path):
    import shutil

    from tasknet_edge.errors import UserError
    from tasknet_edge.link.deploy import ROBOT_FILE, SERVER_FILE, load_deployment

    d = tmp_path / "export"
    shutil.copytree(tiny["out_dir"], d)
    dep = load_deployment(d, verify=(ROBOT_FILE, SERVER_FILE))
    assert dep.message_bytes == tiny["report"]["message_bytes"]
    with open(d / ROBOT_FILE, "ab") as f:
        f.write(b"\0")
    with pytest.raises(UserError, match="does not match the SHA-256"):
        load_deployment(d, verify=(ROBOT_FILE,))


class _AnswersAt:
    """A stand-in for a simulated robot with one message outstanding, answered ``at`` seconds from now."""

    def __init__(self, at: float):
        self.due, self.outstanding, self.delivered = time.perf_counter() + at, {0: 0}, set()

    def step(self, now: float, submitting: bool) -> bool:
        if now >= self.due and self.outstanding:
            self.outstanding.clear()
            self.delivered.add(0)
        return False


def test_the_faults_drain_waits_for_answers_and_gives_up_only_when_they_stop():
    """An answer resets the stall clock: answers 0.5 s and 1.2 s in drain within a 1 s stall limit (a drain of
    a fixed 1 s would count the second as lost); an answer that never comes ends the drain after the
    limit, counted outstanding; the drain never runs past ``max_s``."""
    from tasknet_edge.link.bench import _drain

    robots = [_AnswersAt(0.5), _AnswersAt(1.2)]
    assert _drain(robots, stall_s=1.0) >= 1.2 and not any(r.outstanding for r in robots)
    never = _AnswersAt(3600)
    assert 0.3 <= _drain([never], stall_s=0.3) < 30 and never.outstanding
    late = [_AnswersAt(0.1 * k) for k in range(1, 40)]  # an answer every 0.1 s for ~4 s
    assert 0.5 <= _drain(late, stall_s=1.0, max_s=0.5) < 30 and any(r.outstanding for r in late)


@pytest.mark.slow  # three server starts and three robot processes: ~20-30 s on a busy 2-core machine
def test_bench_link_counts_nothing_lost_across_restarts_and_loss(tiny, tmp_path):
    from tasknet_edge.link.bench import bench_link, format_table, prepare

    prep = prepare(str(tiny["out_dir"]), str(tiny["npz"]), 64)
    r = bench_link(tiny["out_dir"], prep["payloads"], prep["expected"], prep["deployment"].codec_id, robots=4,
                   duration_s=2, window=8, batch=4, loss=0.05, phases=("saturate", "faults", "wire", "tagged"), procs=1,
                   say=lambda s: None)
    sat, faults, tagged = r["phases"]
    assert sat["messages_per_s"] > 0 and sat["overhead_bytes_per_message"] <= frame.HEADER_BYTES
    assert faults["server_restarts"] == 1 and faults["robot_restarts"] == 1
    assert (faults["lost"], faults["duplicated"], faults["mismatched"]) == (0, 0, 0), faults
    assert faults["answered"] == faults["submitted"] > 0 and faults["resent"] > 0
    assert tagged["answered"] > 0 and tagged["server_auth_errors"] == 0
    assert r["server"]["errors"] == {}  # well-behaved robots never trip the server's limits
    w1, w4 = r["wire"]
    assert w1["frame_bytes_per_message_up"] == frame.HEADER_BYTES + prep["deployment"].message_bytes
    assert w1["tcp_stream_bytes_per_message_up"] > w1["frame_bytes_per_message_up"]  # Zenoh frames ours
    assert w4["tcp_stream_bytes_per_message_up"] < w1["tcp_stream_bytes_per_message_up"]
    assert tagged["overhead_bytes_per_message"] == frame.HEADER_BYTES + frame.TAG_BYTES
    assert "faults (EMULATED)" in format_table(r)


def test_robot_reads_an_image_folder_with_labels(tmp_path):
    from PIL import Image

    from tasknet_edge.errors import UserError
    from tasknet_edge.link.robot import load_inputs

    for label, value in ((3, 10), (1, 200), (3, 30)):
        (tmp_path / "imgs" / str(label)).mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((28, 28), value, np.uint8)).save(tmp_path / "imgs" / str(label) / f"{value}.png")
    x, y = load_inputs(str(tmp_path / "imgs"), "test", str(tmp_path), None)
    assert x.shape == (3, 28, 28) and x.dtype == np.uint8 and sorted(y.tolist()) == [1, 3, 3]
    assert {int(a[0, 0]) for a, lab in zip(x, y, strict=True) if lab == 3} == {10, 30}
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="holds no images"):
        load_inputs(str(tmp_path / "empty"), "test", str(tmp_path), None)


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_flooding_robot_does_not_starve_others_or_grow_the_server(tiny, tmp_path):
    """A real server process over Zenoh: one robot floods (valid frames as fast as it can, fuzz, other
    codecs), another is served in full meanwhile, each of its answers the deployed pair's for its own
    message; the server's memory stays put and it counts the drops."""
    from tasknet_edge.export.runtime import ServerDecoder

    from tasknet_edge.link.bench import ServerProcess
    from tasknet_edge.link.deploy import load_deployment
    from tasknet_edge.link.transport import open_session

    dep = load_deployment(tiny["out_dir"])
    z = dep.message_bytes
    # distinct messages, whose classes differ from one message to the next: an answer to another message shows
    pool = np.random.default_rng(1).integers(-128, 128, (4000, z)).astype(np.int8)
    pool_classes = ServerDecoder(dep.server_model).decode_many(pool).argmax(1)
    keep = [0]
    for k in range(1, len(pool)):
        if pool_classes[k] != pool_classes[keep[-1]] and len(keep) < 200:
            keep.append(k)
    assert len(keep) == 200, "the tiny pair answers too few classes for this test"
    sent, expected = [pool[k].tobytes() for k in keep], pool_classes[keep]
    srv = ServerProcess(tiny["out_dir"], _free_endpoint(), tmp_path / "server.json", ("--per-robot-limit", "64"),
                        lifetime_s=90)
    srv.start()
    flooder, victim = open_session(connect=(srv.endpoint,)), open_session(connect=(srv.endpoint,))
    try:
        rss0 = _rss_kib(srv.proc.pid)
        pub = flooder.declare_publisher("tasknet/flood/0/in")
        rng = np.random.default_rng(0)
        good = RobotLink(victim, "victim", dep.codec_id, window=8)
        got: dict[int, bytes] = {}
        i, deadline = 0, time.perf_counter() + 30
        for k in range(20000):  # the flood: 20,000 frames in a few seconds
            pub.put(frame.encode(dep.codec_id, k, [bytes(z)] * 8) if k % 4 else rng.bytes(int(rng.integers(0, 40))))
            if k % 50 == 0:
                while i < 200 and good.can_submit():
                    good.submit(sent[i], i)
                    i += 1
                got.update({d.context: d.result for d in good.poll()})
        while len(got) < 200 and time.perf_counter() < deadline:
            while i < 200 and good.can_submit():
                good.submit(sent[i], i)
                i += 1
            got.update({d.context: d.result for d in good.poll()})
            time.sleep(0.002)
        time.sleep(1.0)  # the stats file is rewritten twice a second
        stats, rss1 = srv.stats(), _rss_kib(srv.proc.pid)
    finally:
        flooder.close()
        victim.close()
        totals = srv.stop()
    assert len(got) == 200, "the well-behaved robot was starved"
    assert [frame.read_class_result(got[i])[0] for i in range(200)] == expected.tolist()
    assert good.suspect_results == 0
    assert stats["high_water"]["queued_messages"] <= 8192 and totals["messages"] >= 200
    errors = totals["errors"]
    assert errors.get("flood", 0) > 0 and sum(errors.values()) >= 1000, errors  # (Zenoh itself may drop some)
    assert rss1 - rss0 < 64 * 1024, f"server grew by {(rss1 - rss0) / 1024:.0f} MiB under the flood"


@pytest.mark.slow  # a server and three short scenarios, each with a robot and an attacker process: ~20 s here
def test_flood_bench_counts_the_attack_and_checks_the_robots_answers(tiny):
    """``benchmarks/link_flood.py``'s scenarios on the tiny pair, small: every attack frame that reaches the
    server is dropped for its kind, and the robot's answers are the offline classes of its messages."""
    from tasknet_edge.link.bench import prepare
    from tasknet_edge.link.flood import bench_flood

    prep = prepare(str(tiny["out_dir"]), str(tiny["npz"]), 64)
    r = bench_flood(tiny["out_dir"], prep["payloads"], prep["expected"], prep["deployment"].codec_id,
                    scenarios=("none", "fresh-epochs", "wildcard"), frames=3000, duration_s=2.5, rate_hz=200.0,
                    window=32, say=lambda s: None)
    none, epochs, wild = r["scenarios"]
    for s in r["scenarios"]:
        assert s["robot"]["answered"] > 0 and s["robot"]["mismatched"] == 0 and s["robot"]["lost"] == 0, s
    assert none["attack_frames"] == 0 and none["server_drops"] == {}
    assert epochs["attack_frames"] == 3000 and set(epochs["server_drops"]) == {"new_epoch"}
    assert wild["attack_frames"] == 6000 and set(wild["server_drops"]) == {"key"}
    assert 0 < epochs["server_drops"]["new_epoch"] <= 3000 and r["server"]["messages"] >= none["robot"]["answered"]


# ---------------------------------------------------------------- planning over the link (mpnet2d)
def _plan_server(bus, **kw):
    from tasknet_edge.link.plan_service import PlanServer

    def step(msg, cur, goal):  # the stand-in planner: names the message it planned from
        return cur + msg[:, :2].astype(np.float64)
    return PlanServer(bus, CODEC, Z, step, log=lambda s: None, **kw)


def test_plan_server_checks_every_request_and_bounds_its_memory():
    bus = Bus()
    server = _plan_server(bus, max_robots=2, queue_limit=4)
    key = "tasknet/r1/e1/in"
    answers = []
    bus.declare_subscriber("tasknet/*/*/out", lambda s: answers.append((str(s.key_expr), s.payload.to_bytes())))
    steps = frame.plan_steps(np.zeros((1, 2)), np.ones((1, 2)))
    bus.put(key, frame.encode(CODEC, 0, [steps]))  # steps before any obstacle message
    bus.put(key, frame.encode(CODEC + 1, 1, [frame.plan_obstacle(b"abc")]))  # another codec
    bus.put(key, frame.encode(CODEC, 2, [frame.plan_obstacle(b"ab")]))  # 2 B where the codec sends 3
    bus.put(key, frame.encode(CODEC, 3, [frame.plan_obstacle(b"abc"), frame.plan_obstacle(b"abd")]))  # a batch
    bus.put("tasknet/*/e1/in", frame.encode(CODEC, 4, [frame.plan_obstacle(b"abc")]))  # a wildcard key
    bus.put(key, frame.encode(CODEC, 5, [b"\x12\x00" + np.array([np.nan, 0, 0, 0], "<f4").tobytes()]))
    while server.step(time.perf_counter()):
        pass
    assert dict(server.errors) == {"order": 1, "codec": 1, "length": 2, "key": 1, "value": 1} and not answers
    bus.put(key, frame.encode(CODEC, 6, [frame.plan_obstacle(bytes([3, 4, 5]))]))
    bus.put(key, frame.encode(CODEC, 7, [steps]))
    while server.step(time.perf_counter()):
        pass
    assert [a[0] for a in answers] == ["tasknet/r1/e1/out"] * 2
    ack, got = (frame.decode(a[1], codec=CODEC) for a in answers)
    assert ack.payloads == [frame.PLAN_ACK] and got.seq == 7
    assert np.array_equal(frame.read_plan_answer(got.payloads[0]), [[3.0, 4.0]])  # planned from this robot's code
    for i in range(8):  # a queue of at most 4 requests, at most 2 robots' codes kept
        bus.put(f"tasknet/q{i}/e/in", frame.encode(CODEC, 0, [frame.plan_obstacle(b"xyz")]))
    assert server.errors["overload"] == 4
    while server.step(time.perf_counter()):
        pass
    assert len(server._codes) == 2


def test_planning_round_trip_over_zenoh_plans_what_the_server_plans_offline():
    """The robot runs the planning loop, the server proposes waypoints from the robot's obstacle message:
    the paths over loopback are the paths of the same loop calling the same server step in-process."""
    import threading

    import torch

    from tasknet_edge.link.plan_service import PlanClient, PlanServer
    from tasknet_edge.link.transport import open_session
    from tasknet_edge.planning import envs
    from tasknet_edge.planning.deploy import robot_model, server_step
    from tasknet_edge.planning.nets import EmbeddingCodec, MPNet
    from tasknet_edge.planning.planner import Loop, plan_batch

    torch.manual_seed(0)
    net, codec = MPNet(0.05, 0.05, 0.2, move_scale=4.0).eval(), EmbeddingCodec(Z, hidden=8).eval()
    step = server_step(net, codec, dropout=0.5)
    endpoint = _free_endpoint()
    s_session, r_session = open_session(listen=(endpoint,)), open_session(connect=(endpoint,))
    server = PlanServer(s_session, CODEC, Z, step, reseed=lambda: torch.manual_seed(1), log=lambda s: None)
    stop = threading.Event()
    threads = torch.get_num_threads()

    def serve():
        torch.set_num_threads(threads)  # per thread: dropout's masks depend on how many threads draw them
        server.serve(stop)
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        client = PlanClient(r_session, "planner1", CODEC, timeout_s=5.0)
        rng = np.random.default_rng(0)
        for seed in (3, 4):
            env = envs.simple2d(seed)
            with torch.no_grad():
                msg = np.round(robot_model(net, codec)(torch.as_tensor(env.cloud.reshape(1, -1),
                                                                      dtype=torch.float32)).numpy() * 128)
            msg = msg.astype(np.int8)
            pts = envs.sample_free(env, 12, rng)
            start, goal, lo, hi = pts[:6], pts[6:], np.repeat(env.lo[None], 6, 0), np.repeat(env.hi[None], 6, 0)
            loop = Loop(max_steps=20, replans=3, explore=2.0, shortcut=1.0, pull=3, samples=2, seed=seed)
            torch.manual_seed(1)
            offline = plan_batch(lambda _z, c, g, m=msg: step(np.repeat(m, len(c), 0), c, g), np.zeros((6, 1)), start,
                                 goal, lo, hi, loop)
            client.send_obstacle(msg[0].tobytes())
            remote = plan_batch(client.step, np.zeros((6, 1)), start, goal, lo, hi, loop)
            assert (remote.success == offline.success).all() and (remote.checks == offline.checks).all()
            assert all((a is None and b is None) or np.array_equal(a, b)
                       for a, b in zip(remote.paths, offline.paths, strict=True))
        assert client.stats["answers"] > 10 and client.stats["resends"] == 0 and not server.errors
    finally:
        stop.set()
        th.join(5)
        server.close()
        r_session.close()
        s_session.close()
