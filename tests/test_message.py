"""The message format's exact values: what each byte means, the integer prior table, and the pinned wire
bytes of entropy-coded blocks (a robot and a server of different builds must agree on every byte)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasknet_edge.codec import message as msg
from tasknet_edge.codec.codec import from_message, to_message


def test_message_kinds_and_widths():
    assert [msg.resolve_kind("auto", z) for z in (1, 2, 3, 4, None)] == ["categorical"] * 3 + ["scalar"] * 2
    assert msg.resolve_kind("categorical", 1, variational=True) == "scalar"  # the VAE's KL needs scalars
    assert msg.resolve_kind("scalar", 1) == "scalar" and msg.resolve_kind("categorical", 9) == "categorical"
    with pytest.raises(ValueError, match="unknown message kind 'vector'; valid: scalar, categorical"):
        msg.resolve_kind("vector", 2)
    assert msg.check_kind("scalar") == "scalar"
    assert msg.decoder_inputs(3) == 3 and msg.decoder_inputs(3, "categorical") == 768
    assert msg.encoder_outputs(2, "categorical") == 512 and msg.encoder_outputs(5) == 5
    assert (msg.SCALE, msg.QMIN, msg.QMAX, msg.CODES, msg.PRIOR_TOTAL) == (128.0, -128, 127, 256, 65536)


def test_scalar_bytes_round_half_to_even_and_saturate_as_training_does():
    z = np.array([[-2.0, -1.0, -0.5, 0.0, 1 / 256, 3 / 256, 5 / 256, 0.99, 1.0, 2.0]], np.float32)
    want = [-128, -128, -64, 0, 0, 2, 2, 127, 127, 127]
    got = msg.scalar_bytes(z)
    assert got.dtype == np.int8 and got.tolist() == [want]
    assert to_message(torch.from_numpy(z)).tolist() == [want]  # the torch side sends the very same bytes
    assert msg.encode(z.reshape(1, 2, 5)).tolist() == [want]  # any [N, ...] output is flattened per sample
    z_sent = msg.decode(np.array([want], np.int8))
    assert z_sent.dtype == np.float32 and np.array_equal(z_sent, np.array([want], np.float32) / 128)  # ONNX's input


def test_categorical_bytes_are_argmax_codes_and_decode_to_one_hot():
    logits = np.zeros((2, 2 * msg.CODES), np.float32)
    logits[0, 0], logits[0, msg.CODES + 255] = 1, 1  # sample 0: codes 0 and 255
    logits[1, 128], logits[1, msg.CODES + 7] = 2, 3  # sample 1: codes 128 and 7
    q = msg.encode(logits, "categorical")
    assert q.dtype == np.int8 and q.tolist() == [[-128, 127], [0, -121]]
    assert msg.categorical_bytes(logits.astype(np.int8)).tolist() == q.tolist()  # int8 logits: the same argmax
    assert msg.categorical_bytes(np.zeros((1, msg.CODES))).tolist() == [[-128]]  # ties: the first code
    onehot = msg.decode(q, "categorical")
    assert onehot.shape == (2, 2 * msg.CODES) and onehot.dtype == np.float32 and onehot.sum() == 4
    assert [np.flatnonzero(row).tolist() for row in onehot] == [[0, 2 * msg.CODES - 1], [128, msg.CODES + 7]]
    assert np.array_equal(from_message(torch.from_numpy(q), "categorical").numpy(), onehot)


def test_bytes_on_the_wire():
    q = np.array([[-128, -1, 0], [1, 127, 5]], np.int8)
    data = msg.to_bytes(q)
    assert data == bytes([0x80, 0xFF, 0x00, 0x01, 0x7F, 0x05])
    assert msg.from_bytes(data).tolist() == q.ravel().tolist()
    assert msg.from_bytes(data, 3).tolist() == q.tolist() and msg.from_bytes(data, 1).shape == (6, 1)
    assert msg.to_bytes(q[:, ::2]) == bytes([0x80, 0x00, 0x01, 0x05])  # a strided view: values in order
    for z in (0, 4):
        with pytest.raises(ValueError, match="not a whole number"):
            msg.from_bytes(data, z)


def test_prior_table_shares_by_largest_remainder():
    t = msg.prior_table(np.array([[1] * 7 + [0] * 249, [0] * 255 + [5], [3, 1] + [0] * 254]))
    # 65,280 free counts over 7 equal weights: 9,325 each and 5 left, to the first five (then + 1 each)
    assert t[0, :8].tolist() == [9327] * 5 + [9326] * 2 + [1] and t[0, 8:].max() == 1
    assert t[1, -1] == 65281 and t[1, :-1].max() == 1
    assert t[2, :3].tolist() == [48961, 16321, 1]
    assert t.dtype == np.int64 and np.all(t.sum(1) == msg.PRIOR_TOTAL)
    assert np.all(msg.prior_table(np.zeros((1, msg.CODES))) == 256)  # an all-zero row: uniform
    for bad in (np.ones((2, 255)), np.ones(256), -np.ones((1, 256)), np.full((1, 256), np.nan)):
        with pytest.raises(ValueError, match="prior weights"):
            msg.prior_table(bad)


def test_prior_records_and_their_refusals():
    t = msg.prior_table(np.arange(512).reshape(2, 256))
    rec = msg.prior_to_json(t, "scalar")
    assert rec == {"format": "tasknet-prior/1", "message": "scalar", "z": 2, "total": 65536, "table": t.tolist()}
    assert np.array_equal(msg.prior_from_json(rec, 2), t)
    with pytest.raises(ValueError, match="not a tasknet-prior/1 record"):
        msg.prior_from_json([rec])
    with pytest.raises(ValueError, match="prior total 1024, this end codes with 65536"):
        msg.prior_from_json({**rec, "total": 1024})
    with pytest.raises(ValueError, match=r"expected \[3, 256\]"):
        msg.prior_from_json(rec, 3)
    with pytest.raises(ValueError, match="unknown message kind"):
        msg.prior_to_json(t, "other")
    with pytest.raises(ValueError, match="not an integer array"):
        msg.check_prior("table")
    with pytest.raises(ValueError, match=r"expected \[Z, 256\]"):
        msg.check_prior(t[0])
    flat = np.full((1, 256), 256)
    flat[0, 0], flat[0, 1] = 0, 512
    with pytest.raises(ValueError, match="rows must be >= 1"):
        msg.check_prior(flat)


def test_message_bits_are_the_ideal_code_length():
    uniform = np.full((2, msg.CODES), 256)
    assert msg.message_bits(np.array([[0, 5], [-128, 127]], np.int8), uniform).tolist() == [16.0, 16.0]
    t = msg.prior_table(np.array([[1] * 7 + [0] * 249]))
    bits = msg.message_bits(np.array([[-128], [-121], [-120]], np.int8), t)
    np.testing.assert_allclose(bits, -np.log2(np.array([9327, 1, 1]) / 65536))
    with pytest.raises(ValueError, match="for a prior of 2 bytes"):
        msg.message_bits(np.zeros((1, 3), np.int8), uniform)


@pytest.mark.parametrize("q, table, block", [
    ([[0, 1], [-128, 127]], "uniform", "800081fefe"),
    ([[0, 0]], "uniform", "8080"),  # three zero bytes of the last word dropped
    ([[5, -7], [5, -7], [5, -7]], "uniform", "8585857977708687"),
    ([[-128], [-128], [-128], [-128]], "skewed", "00"),  # the likeliest code, four times: one byte
    ([[-121], [-128]], "skewed", "ff0607"),
])
def test_coded_blocks_are_pinned_byte_for_byte(q, table, block):
    """The range coder's output, word order and trimmed tail are the wire format: pinned."""
    z = len(q[0])
    t = np.full((z, msg.CODES), 256) if table == "uniform" else msg.prior_table(np.array([[1] * 7 + [0] * 249] * z))
    q = np.array(q, np.int8)
    assert msg.code_block(q, t).hex() == block
    assert np.array_equal(msg.decode_block(bytes.fromhex(block), len(q), t), q)
