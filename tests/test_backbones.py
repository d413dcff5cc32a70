"""EfficientNet-Lite0 with the shipped ImageNet weights: strict load, a real photo classified, cut like B0."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasknet_edge.models.backbones import InputNorm, efficientnet_lite0, freeze_front, load_lite0_imagenet

MILITARY_UNIFORM = 652  # ImageNet-1k class of matplotlib's bundled grace_hopper.jpg (TensorFlow's own example)


@pytest.fixture(scope="session")
def imagenet_lite0():
    torch.manual_seed(0)
    m = efficientnet_lite0()
    info = load_lite0_imagenet(m)
    return m.eval(), info


def _photo(size: int = 224) -> torch.Tensor:
    """matplotlib's bundled Grace Hopper portrait, centre-cropped, as a [0, 1] NCHW batch of one."""
    import matplotlib.cbook as cbook
    from PIL import Image

    img = Image.open(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)).convert("RGB")
    w, h = img.size
    s = min(w, h)
    img = img.crop(((w - s) // 2, (h - s) // 2, (w + s) // 2, (h + s) // 2)).resize((size, size), Image.BILINEAR)
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]


def test_imagenet_weights_load_strictly_and_classify_a_real_photo(imagenet_lite0):
    m, info = imagenet_lite0
    assert info["classifier"] == "imagenet" and len(info["sha256"]) == 64
    with torch.no_grad():
        p = m(_photo()).softmax(1)[0]
    assert int(p.argmax()) == MILITARY_UNIFORM and float(p.max()) > 0.2, p.topk(5)
    # the same photo without the model's own (x - 127) / 128 normalisation is not what the weights expect
    norm, m._normalize = m._normalize, torch.nn.Identity()
    try:
        with torch.no_grad():
            raw = m(_photo()).softmax(1)[0]
    finally:
        m._normalize = norm
    assert float(raw[MILITARY_UNIFORM]) < float(p[MILITARY_UNIFORM])


def test_lite0_is_relu6_without_squeeze_excitation_and_stays_so(imagenet_lite0):
    m, _ = imagenet_lite0
    m.set_swish(memory_efficient=False)  # efficientnet_pytorch's would put Swish back
    assert isinstance(m._swish, torch.nn.ReLU6)
    assert all(isinstance(b._swish, torch.nn.ReLU6) and not b.has_se for b in m._blocks)
    assert len(m._blocks) == 16


def test_normalisation_maps_pixels_onto_the_lite_scale():
    x = torch.tensor([0.0, 127 / 255, 1.0])
    assert torch.allclose(InputNorm()(x), (x * 255 - 127) / 128)
    assert not InputNorm().state_dict()  # no keys of its own: the wheel's state dict loads strictly


def test_every_cut_of_lite0_recombines_exactly_and_the_prefix_carries_the_normalisation(imagenet_lite0):
    from tasknet_edge.split.cut import list_cuts, split_model

    m, _ = imagenet_lite0
    small = efficientnet_lite0(image_size=64)
    small.load_state_dict(m.state_dict())
    small.eval()
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    cuts = list_cuts(small)
    assert cuts[:3] == ["1a", "2a", "2b"] and cuts[-1] == "7a" and len(cuts) == 16
    with torch.no_grad():
        ref = small(x)
        for cut in ("1a", "2b", "5c", "7a"):
            sp = split_model(small, cut, (3, 64, 64))
            assert torch.equal(sp.suffix(sp.prefix(x)), ref), cut
        sp = split_model(small, "1a", (3, 64, 64))
        assert isinstance(sp.prefix._normalize, InputNorm)
        manual = small._blocks[0](small._swish(small._bn0(small._conv_stem((x * 255 - 127) / 128))))
        assert torch.allclose(sp.prefix(x), manual, atol=1e-5)


def test_a_new_head_keeps_imagenet_features_and_the_front_can_be_frozen(imagenet_lite0):
    m, _ = imagenet_lite0
    eight = efficientnet_lite0(8, 64)
    assert load_lite0_imagenet(eight)["classifier"] == "fresh"
    assert torch.equal(eight._blocks[7]._depthwise_conv.weight, m._blocks[7]._depthwise_conv.weight)
    assert eight._fc.out_features == 8
    n = freeze_front(eight, 3)
    front = [eight._conv_stem, eight._bn0, *eight._blocks[:3]]
    assert n == sum(p.numel() for f in front for p in f.parameters())
    assert not any(p.requires_grad for f in front for p in f.parameters())
    assert all(p.requires_grad for p in eight._blocks[3].parameters())


def test_terrain_recipes_lite0_by_default_b0_selectable():
    from tasknet_edge.models.backbones import InputNorm as Norm
    from tasknet_edge.recipes import RECIPES, get_recipe

    assert {"terrain", "terrain-b0"} <= set(RECIPES)
    lite, b0 = get_recipe("terrain").build_task_model(), get_recipe("terrain-b0").build_task_model()
    assert isinstance(lite._normalize, Norm) and isinstance(lite._swish, torch.nn.ReLU6)
    assert not hasattr(b0, "_normalize") and b0._blocks[0].has_se
    assert get_recipe("terrain-b0").init_pretraining(b0) == {"init": "random"}
    assert get_recipe("terrain").cuts() == get_recipe("terrain-b0").cuts()
