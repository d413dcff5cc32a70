"""Cutting networks: composition equals the whole, names, refusals, codec sizing, the prefix feature cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from tasknet_edge.codec.codec import Codec
from tasknet_edge.errors import UserError
from tasknet_edge.split.cut import feature_codec_kwargs, is_splittable, list_cuts, split_model
from tasknet_edge.train.cache import cache_key, cached_features

B0_BLOCKS = ["1a", "2a", "2b", "3a", "3b", "4a", "4b", "4c", "5a", "5b", "5c", "6a", "6b", "6c", "6d", "7a"]



@pytest.fixture(scope="session")
def b0():
    from efficientnet_pytorch import EfficientNet

    torch.manual_seed(0)
    m = EfficientNet.from_name("efficientnet-b0", num_classes=8, image_size=64)
    m.set_swish(memory_efficient=False)
    return m.eval()


class Block(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.conv1, self.conv2 = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return torch.relu(self.conv2(torch.relu(self.conv1(x))) + x)


class ResNetLike(nn.Module):
    """Not a Sequential: cuts only by module path."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.layer1 = nn.Sequential(Block(8), Block(8))
        self.layer2 = nn.Sequential(nn.Conv2d(8, 16, 3, stride=2, padding=1), Block(16))
        self.fc = nn.Linear(16, 5)

    def forward(self, x):
        x = self.layer2(self.layer1(torch.relu(self.stem(x))))
        return self.fc(x.mean(dim=(2, 3)))


def test_efficientnet_every_cut_composes_to_the_whole(b0):
    assert list_cuts(b0) == B0_BLOCKS and is_splittable(b0)
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = b0(x)
        for cut in B0_BLOCKS:
            s = split_model(b0, cut, (3, 64, 64))
            out = s.suffix(s.prefix(x))
            assert torch.allclose(out, ref, atol=1e-5), cut
            assert s.feature_shape == tuple(s.prefix(x[:1]).shape[1:])
    assert split_model(b0, "5c", (3, 64, 64)).feature_shape == (112, 4, 4)
    assert split_model(b0, "2b", (3, 64, 64)).feature_shape == (24, 16, 16)


def test_keras_block_names_and_frozen_halves(b0):
    s = split_model(b0, "block5c_add", (3, 64, 64))
    assert s.cut == "5c" and s.kind == "efficientnet"
    assert not s.prefix.training and not s.suffix.training
    assert all(not p.requires_grad for p in [*s.prefix.parameters(), *s.suffix.parameters()])
    n_model = sum(p.numel() for p in b0.parameters())
    assert sum(p.numel() for p in s.prefix.parameters()) + sum(p.numel() for p in s.suffix.parameters()) == n_model
    s.unfreeze()
    assert s.prefix.training and all(p.requires_grad for p in s.prefix.parameters())
    s.prefix.eval().requires_grad_(False)
    s.suffix.eval().requires_grad_(False)


def test_unknown_cut_lists_the_valid_ones(b0):
    with pytest.raises(UserError, match=r"unknown cut '9z'.*valid: 1a, 2a, 2b.*5c.*7a"):
        split_model(b0, "9z", (3, 64, 64))


def test_sequential_cut_by_child_name():
    torch.manual_seed(0)
    from collections import OrderedDict

    net = nn.Sequential(OrderedDict(stem=nn.Sequential(nn.Conv2d(1, 4, 3, padding=1), nn.ReLU()),
                                    stage1=nn.Sequential(nn.Conv2d(4, 8, 3, stride=2, padding=1), nn.ReLU()),
                                    head=nn.Sequential(nn.Flatten(), nn.Linear(8 * 7 * 7, 10))))
    assert list_cuts(net) == ["stem", "stage1"]
    x = torch.rand(3, 1, 14, 14)
    for cut, shape in (("stem", (4, 14, 14)), ("stage1", (8, 7, 7))):
        s = split_model(net, cut, (1, 14, 14))
        assert s.kind == "sequential" and s.feature_shape == shape
        assert torch.allclose(s.suffix(s.prefix(x)), net(x), atol=1e-6)
    with pytest.raises(UserError, match="valid: stem, stage1"):
        split_model(net, "head", (1, 14, 14))


def test_lead_residual_cnn_is_cut_by_stage():
    from tasknet_edge.models.store import residual_cnn

    net = residual_cnn(1, 10, (8, 16, 32)).eval()
    x = torch.rand(2, 1, 28, 28)
    for cut in list_cuts(net):
        s = split_model(net, cut, (1, 28, 28))
        with torch.no_grad():
            assert torch.allclose(s.suffix(s.prefix(x)), net(x), atol=1e-5)


def test_module_path_cut_of_a_residual_net():
    torch.manual_seed(0)
    net = ResNetLike().eval()
    x = torch.rand(2, 3, 16, 16)
    with torch.no_grad():
        ref = net(x)
        for path, shape in (("layer1.1", (8, 8, 8)), ("layer1", (8, 8, 8)), ("layer2.0", (16, 4, 4)),
                            ("stem", (8, 8, 8))):
            s = split_model(net, path, (3, 16, 16))
            assert s.kind == "fx" and s.feature_shape == shape, path
            assert torch.allclose(s.suffix(s.prefix(x)), ref, atol=1e-6), path
    # inside a residual block, the skip connection also crosses the cut
    with pytest.raises(UserError, match="not a single-tensor boundary"):
        split_model(net, "layer1.0.conv1", (3, 16, 16))
    with pytest.raises(UserError, match="give a module path"):
        list_cuts(net)
    with pytest.raises(UserError, match="no module 'layer9'"):
        split_model(net, "layer9", (3, 16, 16))


def test_untraceable_model_says_why():
    class Branchy(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = nn.Conv2d(3, 4, 1), nn.Conv2d(4, 4, 1)

        def forward(self, x):
            y = self.a(x)
            if y.sum() > 0:  # data-dependent control flow
                y = -y
            return self.b(y)

    with pytest.raises(UserError, match="cannot trace Branchy"):
        split_model(Branchy(), "a", (3, 8, 8))


def test_feature_codec_kwargs_sizes_the_codec():
    kw = feature_codec_kwargs((112, 14, 14), 16)
    assert kw["channels"] == (64, 128) and kw["hidden"] == 128  # 14 -> 7 -> 4
    assert feature_codec_kwargs((40, 8, 8), 16)["channels"] == (40,)  # 8 -> 4
    assert len(feature_codec_kwargs((16, 112, 112), 16)["channels"]) == 5  # 112 -> 56 -> 28 -> 14 -> 7 -> 4
    assert feature_codec_kwargs((192, 2, 2), 128)["hidden"] == 256
    for shape in ((112, 14, 14), (24, 15, 9), (192, 1, 1)):
        codec = Codec(shape, 8, **feature_codec_kwargs(shape, 8)).eval()
        x_hat, z, _ = codec(torch.randn(2, *shape))
        assert x_hat.shape == (2, *shape) and z.shape == (2, 8)
    with pytest.raises(UserError, match=r"Z=1000 .* 1\.\.768"):
        feature_codec_kwargs((192, 2, 2), 1000)
    with pytest.raises(UserError, match="feature map"):
        feature_codec_kwargs((10,), 4)


class CountingPrefix(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(1, 2, 3, stride=2, padding=1)
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        return self.conv(x)


def test_feature_cache_computes_once_and_reuses(tmp_path):
    torch.manual_seed(0)
    prefix = CountingPrefix().eval()
    x = np.random.default_rng(0).random((10, 1, 8, 8), dtype=np.float32)
    key = cache_key("modelhash", "stage1", "datahash", (1, 8, 8))
    f1 = cached_features(prefix, x, tmp_path, key, batch_size=4, progress=False)
    assert prefix.calls == 3 and isinstance(f1, np.memmap) and f1.shape == (10, 2, 4, 4)
    with torch.no_grad():
        np.testing.assert_allclose(f1, prefix.conv(torch.from_numpy(x)).numpy(), atol=1e-6)
    f2 = cached_features(prefix, x, tmp_path, key, batch_size=4, progress=False)
    assert prefix.calls == 3, "second call must not run the prefix"
    np.testing.assert_array_equal(f1, f2)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    # the key changes with the model, the cut and the data
    keys = {key, cache_key("other", "stage1", "datahash", (1, 8, 8)),
            cache_key("modelhash", "stage2", "datahash", (1, 8, 8)),
            cache_key("modelhash", "stage1", "otherdata", (1, 8, 8))}
    assert len(keys) == 4
    # a truncated file is not trusted
    path = tmp_path / f"features-{key}.npy"
    path.write_bytes(path.read_bytes()[:100])
    cached_features(prefix, x, tmp_path, key, batch_size=4, progress=False)
    assert prefix.calls == 6
    with pytest.raises(UserError, match="safe file name"):
        cached_features(prefix, x, tmp_path, "../escape", progress=False)


def _randomize_norms(model: nn.Module) -> None:
    """Trained-looking batch-norm statistics, so that folding them is not a no-op."""
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)


def test_folded_copy_is_the_same_function_without_batch_norms(b0):
    import copy

    from tasknet_edge.models.store import folded_copy, residual_cnn
    from tasknet_edge.store.artifacts import state_dict_sha256

    model = copy.deepcopy(b0)
    _randomize_norms(model)
    sp = split_model(model, "5c", (3, 64, 64))
    feats = sp.prefix(torch.rand(4, 3, 64, 64))
    before = state_dict_sha256(sp.suffix)
    folded, n = folded_copy(sp.suffix, feats)
    remaining = [m for m in folded.modules() if isinstance(m, nn.BatchNorm2d)]
    assert n == 5 * 3 + 1 and not remaining  # blocks 6a-7a, three norms each, and the head
    assert torch.allclose(folded(feats), sp.suffix(feats), atol=1e-4, rtol=1e-3)
    assert state_dict_sha256(sp.suffix) == before  # f itself is untouched
    assert not any(p.requires_grad for p in folded.parameters())
    cnn = residual_cnn()
    _randomize_norms(cnn)
    x = torch.rand(3, 1, 28, 28)
    folded, n = folded_copy(cnn.eval(), x)
    assert n == 7 and torch.allclose(folded(x), cnn(x), atol=1e-5)  # stem, 2 blocks x (2 + shortcut)


def test_folded_copy_falls_back_when_a_pair_is_not_adjacent():
    from tasknet_edge.models.store import folded_copy

    class Odd(nn.Module):  # bn1 normalises the input, not conv1's output: folding would change the function
        def __init__(self):
            super().__init__()
            self.conv1, self.bn1 = nn.Conv2d(3, 3, 1), nn.BatchNorm2d(3)

        def forward(self, x):
            return self.conv1(self.bn1(x))

    m = Odd().eval()
    _randomize_norms(m)
    x = torch.rand(2, 3, 4, 4)
    folded, n = folded_copy(m, x)
    assert n == 0 and torch.allclose(folded(x), m(x))
