"""The link's frame format byte for byte: pinned frames of every form, each refusal's kind at its boundary,
the framing cost, sequence numbers and result payloads (a robot and a server of different builds must
agree on every byte)."""

from __future__ import annotations

import numpy as np
import pytest

from tasknet_edge.link import frame as f

KEY = f.mac_key(b"secret")


@pytest.mark.parametrize("codec, seq, payloads, block, hexed", [
    (0xABC, 0x1234, [b"\x01\x02"], 0, "4abc34120102"),  # single: version 1, codec, seq little-endian
    (0x001, 65537, [b"ab", b"cd", b"ef"], 0, "600101000202616263646566"),  # fixed-length batch, seq mod 2**16
    (0x7FF, 5, [b"a", b"bcd"], 0, "67ff05000100016103626364"),  # lengths differ: varint lengths
    (0x2AB, 9, [b"\xaa\xbb"], 3, "62ab0900020000aabb"),  # one block for three messages
])
def test_frames_are_pinned_byte_for_byte(codec, seq, payloads, block, hexed):
    data = f.encode_block(codec, seq, block, payloads[0]) if block else f.encode(codec, seq, payloads)
    assert data.hex() == hexed
    got = f.decode(data, codec=codec)
    assert got == f.Frame(codec, seq % f.SEQ_MOD, payloads, block)
    assert got.count == (block or len(payloads))


def test_a_tagged_frame_is_pinned_and_bound_to_its_key():
    assert f.mac_key(b"secret").hex() == "f35f3fab69439a307ffc58b34d1efc48896a88a4c0d2fae805dcfa4892a583d0"
    data = f.encode(0x10, 1, [b"\x05"], tag_key=KEY, key_expr="tasknet/r1/0/in")
    assert data.hex() == "5010010005a4a2fc017cfd812a" and len(data) == 5 + f.TAG_BYTES
    assert f.decode(data, tag_key=KEY, key_expr="tasknet/r1/0/in") == f.Frame(0x10, 1, [b"\x05"])
    assert f.decode(data) == f.Frame(0x10, 1, [b"\x05"])  # no key here: the tag is stripped, not checked
    for kw in ({"key_expr": "tasknet/r2/0/in"}, {"key_expr": "tasknet/r1/0/in", "tag_key": f.mac_key(b"other")}):
        with pytest.raises(f.FrameError, match="^tag does not verify$"):
            f.decode(data, **{"tag_key": KEY, **kw})
    batch = f.encode(0x10, 1, [b"ab", b"cd"], tag_key=KEY, key_expr="k")
    assert batch[0] == 0x70 and f.decode(batch, tag_key=KEY, key_expr="k").payloads == [b"ab", b"cd"]
    coded = f.encode_block(0x10, 1, 2, b"xyz", tag_key=KEY, key_expr="k")
    assert coded[0] == 0x70 and f.decode(coded, tag_key=KEY, key_expr="k") == f.Frame(0x10, 1, [b"xyz"], 2)
    with pytest.raises(f.FrameError, match="^untagged frame where a tag is required$"):
        f.decode(f.encode(0x10, 1, [b"\x05"]), tag_key=KEY)


def test_the_limits_of_what_a_frame_carries():
    assert len(f.encode(1, 0, [b"\x00"] * f.MAX_BATCH)) == f.BATCH_HEADER_BYTES + f.MAX_BATCH
    assert f.decode(f.encode(1, 0, [b"\x00"] * f.MAX_BATCH)).count == f.MAX_BATCH
    assert f.decode(f.encode(1, 0, [b"x" * f.MAX_PAYLOAD])).payloads == [b"x" * f.MAX_PAYLOAD]
    assert f.encode(1, 0, [b"x" * 255] * 2)[5] == 255  # up to 255 B: the fixed length in byte 5
    big = f.encode(1, 0, [b"x" * 256] * 2)
    assert big[5] == 0 and big[6:8] == b"\x80\x02" and len(big) == 6 + 2 * (2 + 256)  # 256 as a varint
    assert f.decode(big).payloads == [b"x" * 256] * 2
    assert f.decode(f.encode(f.MAX_BATCH - 1, 0, [b"ab"])).codec_id == f.MAX_BATCH - 1
    assert f.decode(f.encode(4095, 0, [b"ab"])).codec_id == 4095
    for payloads in ([], [b"\x00"] * (f.MAX_BATCH + 1)):
        with pytest.raises(ValueError, match="carries 1..256 messages"):
            f.encode(1, 0, payloads)
    for payloads in ([b""], [b"x" * (f.MAX_PAYLOAD + 1)], [b"a", b""], [b"a", b"x" * (f.MAX_PAYLOAD + 1)]):
        with pytest.raises(ValueError, match="payloads must be 1..4096 bytes"):
            f.encode(1, 0, payloads)
    for codec in (-1, 4096):
        with pytest.raises(ValueError, match="does not fit 12 bits"):
            f.encode(codec, 0, [b"a"])
        with pytest.raises(ValueError, match="does not fit 12 bits"):
            f.encode_block(codec, 0, 2, b"a")
    for count in (0, f.MAX_BATCH + 1):
        with pytest.raises(ValueError, match="carries 1..256 messages"):
            f.encode_block(1, 0, count, b"a")
    assert f.encode_block(1, 0, f.MAX_BATCH, b"a")[4] == 255
    assert f.encode_block(3, 7, 1, b"ab") == f.encode(3, 7, [b"ab"])  # one message: a single frame
    for block in (b"", b"x" * (f.MAX_BATCH * f.MAX_PAYLOAD + 1)):
        with pytest.raises(ValueError, match="a block must be"):
            f.encode_block(1, 0, 2, block)


def _kind(data: bytes, **kw) -> str:
    with pytest.raises(f.FrameError) as e:
        f.decode(data, **kw)
    return e.value.kind


def test_each_refusal_names_its_kind_at_the_boundary():
    head = bytes.fromhex("4abc3412")
    assert _kind(b"") == "truncated" and _kind(head) == "truncated"
    assert f.decode(head + b"\x01").payloads == [b"\x01"]  # a header and one byte: the shortest frame
    assert _kind(bytes([0x8A]) + head[1:] + b"\x01") == "version" and _kind(bytes([0x0A]) + head[1:] + b"\x01") == "version"
    assert _kind(head + b"\x01", codec=0xABD) == "codec"
    assert _kind(head + b"x" * (f.MAX_PAYLOAD + 1)) == "oversized"
    assert _kind(b"\x40" * (f.MAX_FRAME + 1)) == "oversized"
    assert f.decode(head + b"x" * f.MAX_PAYLOAD).payloads[0] == b"x" * f.MAX_PAYLOAD
    assert _kind(bytes([0x5A]) + head[1:] + b"\x01" * (f.TAG_BYTES - 1) + b"\x01") == "truncated"  # tag flag, 8 B
    batch = bytes.fromhex("6abc3412")
    assert _kind(batch + b"\x01") == "truncated"  # a batch header needs count and length
    assert _kind(batch + bytes([0, 1]) + b"a") == "length"  # a batch of one
    assert _kind(batch + bytes([1, 2]) + b"abc") == "truncated" and _kind(batch + bytes([1, 2]) + b"abcde") == "length"
    assert f.decode(batch + bytes([1, 2]) + b"abcd").payloads == [b"ab", b"cd"]
    assert _kind(batch + bytes([1, 0, 0])) == "truncated"  # a block with no payload
    assert f.decode(batch + bytes([1, 0, 0, 7])) == f.Frame(0xABC, 0x1234, [b"\x07"], 2)
    var = batch + bytes([1, 0])
    assert f.decode(var + b"\x01a\x02bc").payloads == [b"a", b"bc"]
    assert _kind(var + b"\x01a") == "truncated"  # the second length field is missing
    assert _kind(var + b"\x01a\x80") == "truncated"  # a varint that runs off the end
    assert _kind(var + b"\x01a\x80\x80\x80\x01") == "oversized"  # more than 3 varint bytes
    assert _kind(var + b"\x01a\x81\x80\x01" + b"x" * 10) == "oversized"  # 16,385 > 4,096
    assert _kind(var + b"\x01a\x81\x20" + b"x" * 4097) == "oversized"  # 4,097
    assert f.decode(var + b"\x01a\x80\x20" + b"x" * 4096).payloads[1] == b"x" * 4096
    assert _kind(var + b"\x01a\x03bc") == "truncated"  # runs past the end
    assert _kind(var + b"\x01a\x02bcd") == "length"  # a byte after the last payload
    assert _kind(var + b"\x01a\x80\x00") == "length"  # a zero length (as a two-byte varint)


def test_framing_costs_what_the_format_says():
    assert f.overhead_bytes(1, 8) == 4 and f.overhead_bytes(1, 8, tag=True) == 12
    assert f.overhead_bytes(1, 8, block=True) == 4  # one message: a single frame
    assert f.overhead_bytes(10, 8) == 6 and f.overhead_bytes(10, 255) == 6 and f.overhead_bytes(2, 1) == 6
    assert f.overhead_bytes(10, 256) == 26 and f.overhead_bytes(3, 4096) == 12 and f.overhead_bytes(3, 300, tag=True) == 20
    assert f.overhead_bytes(10, 8, block=True) == 7 and f.overhead_bytes(2, 8, block=True, tag=True) == 15
    for n, size in ((1, 9), (7, 3), (3, 256), (2, 4096)):
        assert len(f.encode(5, 0, [b"x" * size] * n)) == n * size + f.overhead_bytes(n, size)


def test_sequence_numbers_widen_and_split_into_runs():
    assert f.unwrap(5, 65530) == 65541 and f.unwrap(65530, 65541) == 65530 and f.unwrap(7, 7) == 7
    assert f.unwrap(0x7FFF, 0) == 0x7FFF and f.unwrap(0x8000, 0) == -0x8000  # the half-way point goes back
    assert f.unwrap(3, 3 * f.SEQ_MOD + 1) == 3 * f.SEQ_MOD + 3
    assert f.Frame(1, 65535, [b"a", b"b", b"c"]).seqs() == [65535, 0, 1]
    assert f.Frame(1, 65534, [b"ab"], 3).seqs() == [65534, 65535, 0]
    assert f.runs([]) == [] and f.runs([4]) == [(0, 1)]
    assert f.runs([5, 6, 7, 9, 10, 3]) == [(0, 3), (3, 2), (5, 1)]
    assert f.runs(list(range(600))) == [(0, 256), (256, 256), (512, 88)]
    assert f.runs(list(range(256)) + [300]) == [(0, 256), (256, 1)]


def test_result_payloads():
    res = f.class_results(np.array([[0.0, 2.0, 1.0], [5.0, 5.0, 5.0], [-1e4, 1e4, 0.0]]))
    assert res == [bytes.fromhex("01004daa"), bytes.fromhex("00005555"), bytes.fromhex("0100ffff")]
    assert f.read_class_result(res[0]) == (1, 43597 / 65535) and f.read_class_result(res[2]) == (1, 1.0)
    assert f.class_results(np.array([[[1.0], [3.0]]]))[0][:2] == b"\x01\x00"  # [N, K, 1] is read as [N, K]
    assert f.value_results(np.array([[1.5, -2.0]])) == [bytes.fromhex("003e00c0")]
    assert f.value_results(np.zeros((2, 2, 2))) == [b"\x00" * 8] * 2
    for bad in (b"\x01\x00\x00", b"\x01\x00\x00\x00\x00"):
        with pytest.raises(f.FrameError, match="expected 4"):
            f.read_class_result(bad)


def test_codec_ids_are_pinned_and_payload_kinds_never_share_one():
    assert f.codec_id("a" * 64, "b" * 64) == 1236 and f.codec_id("a" * 64, "b" * 64, "c" * 64) == 506
    ids = [(f.codec_id(f"{i:064x}", "b" * 64), f.codec_id(f"{i:064x}", "b" * 64, "c" * 64)) for i in range(3000)]
    assert all(0 <= a < 4096 and 0 <= b < 4096 and a != b for a, b in ids)
    assert len({a for a, _ in ids}) > 2000  # 12 bits of a hash: spread, not a handful of values
    # robot 1480's two hashes collide (3621): the entropy-coded id moves to the next value
    assert (f.codec_id(f"{1480:064x}", "b" * 64), f.codec_id(f"{1480:064x}", "b" * 64, "c" * 64)) == (3621, 3622)


def test_refusals_say_what_is_wrong():
    head, batch = bytes.fromhex("4abc3412"), bytes.fromhex("6abc3412")
    cases = [
        (bytes([0x8A]) + head[1:] + b"\x01", "frame version 2, this end speaks 1"),
        (head + b"x" * (f.MAX_PAYLOAD + 1), "payload of 4097 B exceeds 4096 B"),
        (head, "frame of 4 B is shorter than a header and one byte"),
        (bytes.fromhex("5abc3412") + b"\x01", "tagged frame too short for its tag"),
        (batch + bytes([1, 2]) + b"a", "batch of 2 x 2 B has 1 B of payload"),
        (batch + b"\x01", "batch frame shorter than its header"),
        (batch + bytes([1, 0, 0]), "block frame has no payload"),
        (batch + bytes([1, 0]) + b"\x01a\x80", "bad payload length field"),
        (batch + bytes([1, 0]) + b"\x01a\x03bc", "payload of 3 B runs past the frame's end"),
        (batch + bytes([1, 0]) + b"\x01a\x02bcde", "2 B after the last payload"),
        (batch + bytes([1, 0]) + b"\x01a\x80\x00", "payload length 0 out of 1..4096"),
    ]
    for data, why in cases:
        with pytest.raises(f.FrameError, match=f"^{why}$"):
            f.decode(data)
    with pytest.raises(f.FrameError, match="^codec id abc, this server decodes abd$"):
        f.decode(head + b"\x01", codec=0xABD)
    with pytest.raises(ValueError, match="^a frame carries 1..256 messages, not 0$"):
        f.encode(1, 0, [])


def test_a_one_message_block_is_tagged_over_its_key():
    data = f.encode_block(0x10, 1, 1, b"\x05", tag_key=KEY, key_expr="tasknet/r1/0/in")
    assert data == f.encode(0x10, 1, [b"\x05"], tag_key=KEY, key_expr="tasknet/r1/0/in")
    assert f.decode(data, tag_key=KEY, key_expr="tasknet/r1/0/in").payloads == [b"\x05"]


def test_planning_payloads_are_pinned_and_round_trip():
    assert f.plan_obstacle(b"\x01\xff").hex() == "1101ff" and f.PLAN_ACK == b"\x11"
    cur, goal = np.array([[1.0, -2.0]]), np.array([[0.5, 20.0]])
    data = f.plan_steps(cur, goal)
    assert data.hex() == "12000000803f000000c00000003f0000a041"  # version 1, kind 2, n - 1, then float32 LE
    kind, (c, g) = f.read_plan(data, z=2)
    assert kind == f.PLAN_STEPS and np.array_equal(c, cur) and np.array_equal(g, goal)
    assert f.read_plan(f.plan_obstacle(b"\x01\xff"), z=2) == (f.PLAN_OBSTACLE, b"\x01\xff")
    many = np.arange(2 * f.MAX_PLAN_PAIRS, dtype=np.float64).reshape(-1, 2) / 8
    assert np.array_equal(f.read_plan_answer(f.plan_answer(many)), many)
    assert len(f.encode(1, 0, [f.plan_steps(many, many)])) <= f.HEADER_BYTES + f.MAX_PAYLOAD
    for bad in (np.zeros((0, 2)), np.zeros((f.MAX_PLAN_PAIRS + 1, 2)), np.array([[np.nan, 0.0]]),
                np.array([[2 * f.PLAN_BOUND, 0.0]])):
        with pytest.raises(ValueError):
            f.plan_answer(bad)


_STEPS = f.plan_steps(np.zeros((2, 2)), np.ones((2, 2)))


@pytest.mark.parametrize("payload, kind", [
    (b"", "truncated"),
    (b"\x21\x01\x02", "version"),  # planning format version 2
    (b"\x13\x00", "kind"),  # kind 3
    (b"\x11\x01", "length"),  # obstacle message of 1 B where the codec sends 2
    (b"\x11\x01\x02\x03", "length"),
    (b"\x12", "truncated"),  # no count
    (_STEPS[:-1], "truncated"),
    (_STEPS + b"\x00", "length"),
    (b"\x12\xff" + bytes(16), "truncated"),  # claims 256 pairs, carries one
    (b"\x12\x00" + np.array([np.inf, 0, 0, 0], "<f4").tobytes(), "value"),
    (b"\x12\x00" + np.array([np.nan, 0, 0, 0], "<f4").tobytes(), "value"),
    (b"\x12\x00" + np.array([0, 0, 0, 3e4], "<f4").tobytes(), "value"),
])
def test_hostile_planning_payloads_are_refused_by_kind(payload, kind):
    with pytest.raises(f.FrameError) as e:
        f.read_plan(payload, z=2)
    assert e.value.kind == kind


def test_planning_answers_are_checked():
    for bad in (b"", f.PLAN_ACK, b"\x12\x00" + bytes(7), b"\x12\x00" + np.array([np.nan, 0], "<f4").tobytes()):
        with pytest.raises(f.FrameError):
            f.read_plan_answer(bad)


def test_the_bounds_themselves_are_inside_codec_zero_the_largest_frame_and_a_short_message_named():
    """Each bound accepts its own edge: codec id 0, a frame of exactly MAX_FRAME bytes (256 messages of
    MAX_PAYLOAD bytes, tagged), and a wrong-sized obstacle message is refused naming its real size."""
    assert f.decode(f.encode(0, 5, [b"ab"])) == f.Frame(0, 5, [b"ab"])
    key = b"k" * 32
    payloads = [bytes([i]) * f.MAX_PAYLOAD for i in range(f.MAX_BATCH)]
    big = f.encode(3, 0, payloads, tag_key=key, key_expr="robots/r0")
    assert len(big) == f.MAX_FRAME
    assert f.decode(big, tag_key=key, key_expr="robots/r0").payloads == payloads
    with pytest.raises(f.FrameError, match=f"exceeds {f.MAX_FRAME} B") as e:
        f.decode(big + b"\0", tag_key=key, key_expr="robots/r0")
    assert e.value.kind == "oversized"
    with pytest.raises(f.FrameError, match=r"^obstacle message of 3 B, this codec sends 4 B$"):
        f.read_plan(f.plan_obstacle(b"abc"), 4)
