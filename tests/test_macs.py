"""Exact MAC and parameter counts against hand counts written out layer by layer."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tasknet_edge.split.macs import count, macs, params


def test_hand_counts_conv_grouped_depthwise_linear_transposed():
    net = nn.Sequential(
        nn.Conv2d(3, 8, 3, stride=2, padding=1),           # 3x17x17 -> 8x9x9
        nn.ReLU(),
        nn.Conv2d(8, 12, 3, stride=1, padding=0, groups=4),  # -> 12x7x7
        nn.BatchNorm2d(12),
        nn.Conv2d(12, 12, 5, padding=2, groups=12, bias=False),  # depthwise -> 12x7x7
        nn.ConvTranspose2d(12, 6, 4, stride=2, padding=1),  # -> 6x14x14
        nn.Flatten(),
        nn.Linear(6 * 14 * 14, 10),
    )
    c = count(net, (3, 17, 17))
    conv = 8 * 9 * 9 * 3 * 3 * 3            # out elements x C_in x k x k
    grouped = 12 * 7 * 7 * (8 // 4) * 3 * 3  # C_in / groups inputs per output
    depthwise = 12 * 7 * 7 * 1 * 5 * 5
    tconv = 12 * 7 * 7 * 6 * 4 * 4           # in elements x C_out x k x k
    linear = 6 * 14 * 14 * 10
    by_name = {lc.name: lc.macs for lc in c.layers}
    assert by_name["0"] == conv and by_name["2"] == grouped and by_name["4"] == depthwise
    assert by_name["5"] == tconv and by_name["7"] == linear
    assert c.macs == conv + grouped + depthwise + tconv + linear == macs(net, (3, 17, 17))
    n_params = ((8 * 3 * 9 + 8) + (12 * 2 * 9 + 12) + 2 * 12 + (12 * 1 * 25) + (12 * 6 * 16 + 6)
                + (1176 * 10 + 10))
    assert c.params == n_params == params(net)
    # int8 storage: 1 B per weight + int32 bias per output channel; batch norm folds away
    int8 = (8 * 27 + 32) + (12 * 18 + 48) + (300 + 48) + (1152 + 24) + (11760 + 40)
    assert c.int8_bytes == int8
    assert c.uncounted == []


def test_conv1d_and_3d_and_linear_on_sequences():
    net = nn.Sequential(nn.Conv1d(4, 6, 3, stride=2), nn.Linear(5, 3))  # 4x11 -> 6x5 -> 6 rows x 3
    assert macs(net, (4, 11)) == 6 * 5 * 4 * 3 + 6 * 3 * 5
    assert macs(nn.Conv3d(2, 3, (1, 3, 3), padding=(0, 1, 1)), (2, 4, 6, 6)) == 3 * 4 * 6 * 6 * 2 * 9


def test_repeated_calls_count_twice_and_shared_params_once():
    class Twice(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(7, 7)
            self.alias = self.fc

        def forward(self, x):
            return self.alias(self.fc(x))

    c = count(Twice(), (7,))
    assert c.macs == 2 * 49 and c.params == 56
    assert c.layers[0].calls == 2


def test_uncounted_parametric_modules_are_listed():
    c = count(nn.Sequential(nn.Linear(3, 4), nn.PReLU()), (3,))
    assert c.macs == 12 and any("PReLU" in u for u in c.uncounted)


def test_efficientnet_b0_matches_published_size():
    from efficientnet_pytorch import EfficientNet

    m = EfficientNet.from_name("efficientnet-b0", image_size=224)
    m.set_swish(memory_efficient=False)
    c = count(m.eval(), (3, 224, 224))
    assert c.params == 5_288_548  # Tan & Le 2019: 5.3 M parameters
    assert 0.38e9 < c.macs < 0.40e9  # and 0.39 B FLOPs (multiply-adds)


def test_batch_must_be_one():
    with pytest.raises(ValueError, match="batch 1"):
        count(nn.Linear(2, 2), example=torch.zeros(2, 2))


def test_a_torch_export_program_counts_as_its_module(tmp_path):
    """A program (an aten graph whose modules never run) gets the counts of the module it was exported from,
    whole and for the robot prefix at each cut (what `bench split` shows for a program recipe)."""
    import sys
    from pathlib import Path

    from tasknet_edge.models.programs import load_program
    from tasknet_edge.split.cut import split_model

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    try:
        from small_resnet import small_resnet
    finally:
        sys.path.pop(0)
    net = small_resnet(1, 10).eval()
    ep = torch.export.export(net, (torch.zeros(2, 1, 28, 28),), dynamic_shapes=({0: torch.export.Dim("batch")},))
    torch.export.save(ep, tmp_path / "net.pt2")
    program, _ = load_program(tmp_path / "net.pt2", "test")
    a, b = count(net, (1, 28, 28)), count(program, (1, 28, 28))
    assert (a.macs, a.params, a.int8_bytes) == (b.macs, b.params, b.int8_bytes) and not b.uncounted
    for cut in ("conv", "layer1", "layer2"):
        pa = count(split_model(net, cut, (1, 28, 28)).prefix, (1, 28, 28))
        pb = count(split_model(program, cut, (1, 28, 28)).prefix, (1, 28, 28))
        assert (pa.macs, pa.int8_bytes) == (pb.macs, pb.int8_bytes) and pb.macs > 0, cut
    robot = nn.Sequential(split_model(program, "layer1", (1, 28, 28)).prefix, nn.Conv2d(32, 4, 1))
    assert count(robot, (1, 28, 28)).macs == count(split_model(net, "layer1", (1, 28, 28)).prefix, (1, 28, 28)).macs \
        + 4 * 32 * 14 * 14
