"""Categorical points at Z >= 2 that refine their chain's one-byte point (Codec.refine)."""

from __future__ import annotations

import json

import pytest
import torch

from tasknet_edge.codec.codec import Codec, to_message
from tasknet_edge.codec.message import CODES
from tasknet_edge.train.options import TrainOptions, scheme_options
from tasknet_edge.train.points import train_options


def _codecs(**base_kw):
    torch.manual_seed(0)
    base = Codec((1, 12, 12), 1, channels=(4, 8), hidden=16, message="categorical", softmax_gain=True, **base_kw)
    base.train()
    for _ in range(3):  # running statistics that are not the initial ones
        base(torch.rand(16, 1, 12, 12))
    base.eval()
    return base, Codec((1, 12, 12), 3, channels=(4, 8), hidden=16, message="categorical", **base_kw)


@pytest.mark.parametrize("norm", [False, True])
def test_refined_codec_starts_as_its_one_byte_codec_and_keeps_that_byte(norm):
    base, codec = _codecs(norm=norm)
    codec.refine(base)
    x = torch.rand(32, 1, 12, 12)
    codec.eval()
    with torch.no_grad():
        assert torch.equal(to_message(codec.encoder(x), "categorical")[:, 0], to_message(base.encoder(x), "categorical")[:, 0])
        assert torch.allclose(codec(x)[0], base(x)[0], atol=1e-6)  # the new bytes start unread
    stats = {n: b.clone() for n, b in codec.named_buffers()}
    codec.train()
    opt = torch.optim.SGD([p for p in codec.parameters() if p.requires_grad], lr=0.5)
    for _ in range(2):  # the new bytes' heads get a gradient once the decoder reads their codes (step 2)
        opt.zero_grad()
        codec(x)[0].pow(2).mean().backward()
        opt.step()
    enc = codec.encoder
    assert all(not p.requires_grad for p in [*enc.convs.parameters(), *enc.fc.parameters()])
    assert float(enc.mean.weight.grad[:CODES].abs().sum()) == 0 and float(enc.mean.bias.grad[:CODES].abs().sum()) == 0
    assert float(enc.mean.weight.grad[CODES:].abs().sum()) > 0  # the new bytes learn
    assert float(codec.decoder.fc[0].weight.grad[:, CODES:].abs().sum()) > 0  # and the decoder reads them
    after = dict(codec.named_buffers())
    assert torch.equal(after["encoder.standardize.running_mean"][:CODES], stats["encoder.standardize.running_mean"][:CODES])
    assert not torch.equal(after["encoder.standardize.running_mean"][CODES:],
                           stats["encoder.standardize.running_mean"][CODES:])
    for n, b in after.items():  # the frozen trunk's batch norms keep base's statistics
        if n.startswith(("encoder.convs", "encoder.fc")) and b.dtype.is_floating_point:
            assert torch.equal(b, stats[n]), n


def test_refine_refuses_what_it_cannot_start_from():
    base, codec = _codecs()
    with pytest.raises(ValueError, match="categorical Z >= 2"):
        Codec((1, 12, 12), 3, channels=(4, 8), hidden=16, message="scalar").refine(base)
    with pytest.raises(ValueError, match="categorical Z >= 2"):
        codec.refine(codec)
    with pytest.raises(ValueError, match="built otherwise"):
        Codec((1, 12, 12), 3, channels=(4, 8), hidden=32, message="categorical").refine(base)


def test_a_refining_point_takes_the_plain_epochs():
    o = train_options("mnist")  # epochs 5, categorical_epochs 8
    assert scheme_options(o, "tasknet", 3).epochs == 8 and scheme_options(o, "tasknet", 3, refines=True).epochs == 5


def test_a_sweep_with_one_byte_refines_it_and_retrains_when_it_changes(mnist_home, tmp_path):
    """Z = 2 starts from Z = 1's codec: its first byte is Z = 1's byte on every test input, its metrics name the
    codec (by hash), and a rerun after Z = 1 changed retrains Z = 2 too."""
    from tasknet_edge.store.runs import load_run
    from tasknet_edge.train.sweep import sweep

    opts = TrainOptions(epochs=1, limit=600, test_limit=200, max_restarts=0, progress=False)
    kw = dict(opts=opts, home=mnist_home)
    res = sweep("mnist", ["tasknet"], [1, 2], [0.01], tmp_path, log=lambda *_: None, **kw)
    assert res[1]["refines"] == {"run": "tasknet_z1_lam0.01", "codec_sha256": res[0]["codec_sha256"]}
    one, two = (load_run(tmp_path / f"tasknet_z{z}_lam0.01", home=mnist_home) for z in (1, 2))
    x = torch.as_tensor(one.data.test.x[:200])
    with torch.no_grad():
        assert torch.equal(to_message(one.robot(x), "categorical")[:, 0], to_message(two.robot(x), "categorical")[:, 0])
    cfg = json.loads((tmp_path / "tasknet_z2_lam0.01" / "manifest.json").read_text())["config"]
    assert cfg["code_training"] == "refines z1" and cfg["epochs"] == 1
    logs: list[str] = []
    sweep("mnist", ["tasknet"], [1, 2], [0.01], tmp_path, log=logs.append, **kw)
    assert sum("done already" in line for line in logs) == 2
    m1 = tmp_path / "tasknet_z1_lam0.01" / "metrics.json"  # Z = 1 trained again (its codec.pt replaced)
    (tmp_path / "tasknet_z1_lam0.01" / "codec.pt").write_bytes(b"replaced")
    logs.clear()
    again = sweep("mnist", ["tasknet"], [1, 2], [0.01], tmp_path, log=logs.append, **kw)
    assert not any("done already" in line for line in logs), logs
    assert again[1]["refines"]["codec_sha256"] == json.loads(m1.read_text())["codec_sha256"]
    # Z = 2 asked alone: the one-byte point it refines is part of its sweep, reused here by its codec's hash
    alone: list[str] = []
    res = sweep("mnist", ["tasknet"], [2], [0.01], tmp_path, log=alone.append, **kw)
    assert any("tasknet_z1_lam0.01 trains first" in line for line in alone)
    assert sum("done already" in line for line in alone) == 2
    assert res[1]["refines"]["codec_sha256"] == res[0]["codec_sha256"]
