"""ResNet-50 keeps torchvision's key names and sizes, and both stride placements work."""

from __future__ import annotations

import pytest
import torch

from livepose.core.nn.resnet import ResNet, resnet50


def test_resnet50_matches_torchvision_layout():
    net = resnet50()
    state = net.state_dict()
    # torchvision's resnet50 has 320 state-dict entries and 25,557,032 parameters,
    # of which fc (2048*1000 + 1000) is left out here.
    assert len(state) == 318
    assert sum(p.numel() for p in net.parameters()) == 25_557_032 - 2_049_000
    for key, shape in {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.running_var": (64,),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer1.0.downsample.1.weight": (256,),
        "layer2.0.conv2.weight": (128, 128, 3, 3),
        "layer3.5.bn3.bias": (1024,),
        "layer4.2.conv3.weight": (2048, 512, 1, 1),
    }.items():
        assert tuple(state[key].shape) == shape, key
    assert "layer1.1.downsample.0.weight" not in state


@pytest.mark.parametrize("stride_in_1x1", [False, True])
def test_stage_strides_and_stride_placement(stride_in_1x1):
    net = ResNet((1, 1, 1, 1), width=4, stride_in_1x1=stride_in_1x1).eval()
    outs = net(torch.rand(1, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(1, 16, 16, 24), (1, 32, 8, 12), (1, 64, 4, 6), (1, 128, 2, 3)]
    block = net.layer2[0]
    assert block.conv1.stride == ((2, 2) if stride_in_1x1 else (1, 1))
    assert block.conv2.stride == ((1, 1) if stride_in_1x1 else (2, 2))


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="layers"):
        ResNet((3, 4, 6))
    with pytest.raises(ValueError, match="width"):
        ResNet(width=0)
