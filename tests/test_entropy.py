"""Entropy-coded payloads: the prior table, the range-coded blocks, their frames, and the rate term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasknet_edge.codec import message as msg
from tasknet_edge.link import frame


def _skewed(z: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A prior table fitted on skewed messages, and fresh messages from the same source (some bytes unseen)."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(msg.CODES, 0.05), size=z)
    train = np.stack([rng.choice(msg.CODES, 2000, p=row) for row in p], 1)
    counts = np.stack([np.bincount(train[:, j], minlength=msg.CODES) for j in range(z)])
    fresh = np.stack([rng.choice(msg.CODES, 600, p=row) for row in p], 1)
    fresh[::50] = rng.integers(0, msg.CODES, size=(len(fresh[::50]), z))  # bytes the table never saw
    return msg.prior_table(counts), (fresh - 128).astype(np.int8)


def test_prior_table_is_a_valid_integer_table():
    table, _ = _skewed(3)
    assert table.dtype == np.int64 and table.shape == (3, msg.CODES)
    assert np.all(table >= 1) and np.all(table.sum(1) == msg.PRIOR_TOTAL)
    assert np.array_equal(msg.prior_table(np.zeros((2, msg.CODES))), np.full((2, msg.CODES), msg.PRIOR_TOTAL // 256))
    assert np.array_equal(msg.check_prior(msg.prior_from_json(msg.prior_to_json(table, "scalar"), 3)), table)
    for bad in (table[:, :255], table + 1, np.zeros_like(table), [[1.5] * 256]):
        with pytest.raises(ValueError):
            msg.check_prior(bad)
    with pytest.raises(ValueError):
        msg.prior_from_json({"format": "other", "table": table.tolist()})
    with pytest.raises(ValueError):
        msg.check_prior(table, z=2)


@pytest.mark.parametrize("z", [1, 3])
def test_blocks_round_trip_exactly_and_cost_about_the_entropy(z):
    table, q = _skewed(z, seed=z)
    at = 0
    for n in (1, 2, 5, 64, 256, 272):
        block = msg.code_block(q[at:at + n], table)
        assert np.array_equal(msg.decode_block(block, n, table), q[at:at + n])
        ideal = msg.message_bits(q[at:at + n], table).sum() / 8
        assert ideal <= len(block) <= ideal + 8  # a range coder: at most two 32-bit words more than ideal
        at = (at + n) % 300
    big = msg.code_block(q, table)
    assert len(big) < 0.9 * q.size  # the skewed source codes well below one byte per value


def test_decoding_refuses_what_is_not_a_block():
    table, q = _skewed(2)
    block = msg.code_block(q[:40], table)
    with pytest.raises(ValueError):
        msg.decode_block(block + b"\x01", 40, table)  # trailing bytes
    with pytest.raises(ValueError):
        msg.decode_block(b"", 1, table)
    with pytest.raises(ValueError):
        msg.decode_block(block, 0, table)
    with pytest.raises(ValueError):
        msg.code_block(q[:0], table)
    with pytest.raises(ValueError):
        msg.code_block(q[:, :1], table)  # messages of the wrong size
    rng = np.random.default_rng(1)
    for _ in range(50):  # random bytes either decode to messages that code back to them, or are refused
        data = rng.integers(0, 256, size=int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
        try:
            got = msg.decode_block(data, 5, table)
        except ValueError:
            continue
        assert msg.code_block(got, table) == data


def test_block_frames_carry_many_messages_in_one_payload():
    table, q = _skewed(3)
    block = msg.code_block(q[:200], table)
    data = frame.encode_block(0x2AB, 65530, 200, block)
    assert len(data) == len(block) + frame.overhead_bytes(200, 3, block=True) == len(block) + 7
    f = frame.decode(data, codec=0x2AB)
    assert f.block == f.count == 200 and f.payloads == [block]
    assert f.seqs()[:7] == [65530, 65531, 65532, 65533, 65534, 65535, 0]
    one = frame.decode(frame.encode_block(1, 5, 1, block[:3]))
    assert one.count == 1 and one.block == 0 and one.payloads == [block[:3]]
    key = frame.mac_key(b"0123456789abcdef")
    tagged = frame.encode_block(1, 0, 9, block, tag_key=key, key_expr="tasknet/r/1/in")
    assert frame.decode(tagged, tag_key=key, key_expr="tasknet/r/1/in").count == 9
    with pytest.raises(frame.FrameError):
        frame.decode(frame.encode_block(1, 0, 9, block)[:7])  # a block frame without its block
    with pytest.raises(ValueError):
        frame.encode_block(1, 0, 257, block)


def test_rate_term_pulls_messages_to_cheap_codes():
    """The prior's bits fall for the likely byte values, and their gradient moves an encoder's output
    towards them: for categorical bytes through the one-hot, for scalar bytes along the grid."""
    from tasknet_edge.codec.codec import MessagePrior

    prior = MessagePrior(1, momentum=1.0)
    hot = torch.zeros(8, msg.CODES)
    hot[:, 10] = 1
    prior.train()
    prior.bits(hot, "categorical")  # the estimate is now this batch: every message is code 10
    prior.eval()
    logits = torch.zeros(1, msg.CODES, requires_grad=True)
    soft = torch.softmax(logits, -1)
    bits = prior.bits(soft, "categorical")
    bits.sum().backward()
    assert logits.grad[0, 10] < 0 and (logits.grad[0, 11:] > 0).all()  # more mass on code 10 is cheaper

    scalar = MessagePrior(1, momentum=1.0)
    scalar.train()
    scalar.bits(torch.full((16, 1), 20 / 128), "scalar")  # every byte is 20
    scalar.eval()
    z = torch.tensor([[19.5 / 128], [20.5 / 128]], requires_grad=True)  # either side of the likely byte
    b = scalar.bits(z, "scalar")
    b.sum().backward()
    assert z.grad[0, 0] < 0 < z.grad[1, 0]
    assert float(scalar.bits(torch.tensor([[20 / 128]]), "scalar")) < 0.01


def test_rate_weight_is_validated():
    from tasknet_edge.errors import UserError
    from tasknet_edge.train.options import TrainOptions

    TrainOptions(rate_weight=0.05).validate()
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(UserError, match="rate weight"):
            TrainOptions(rate_weight=bad).validate()


def test_a_message_kind_owns_its_bytes_on_both_sides():
    import numpy as np
    import pytest
    import torch

    from tasknet_edge.codec import message as msg

    rng = np.random.default_rng(0)
    for k, out in ((msg.SCALAR, rng.uniform(-1, 1, (5, 3))), (msg.CATEGORICAL, rng.normal(size=(5, 3 * msg.CODES)))):
        assert msg.kind(k.name) is k and k.encoder_outputs(3) == out.shape[1]
        q = k.encode(out.astype(np.float32))
        assert q.dtype == np.int8 and q.shape == (5, 3)
        tq = k.to_message(torch.from_numpy(out.astype(np.float32)))
        assert np.array_equal(tq.numpy(), q)  # the robot's numpy bytes are training's torch bytes
        assert np.array_equal(k.from_message(tq).numpy(), k.decode(q))
    assert msg.CATEGORICAL.learned_codes and not msg.SCALAR.learned_codes and msg.SCALAR.continuous
    with pytest.raises(ValueError, match="valid: scalar, categorical"):
        msg.kind("vector")
