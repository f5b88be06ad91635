"""Shared learned blocks: MNASNet layout and stages, the FPN, strict loading of the official file."""

from __future__ import annotations

import pytest
import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.fpn import FeaturePyramid, FeatureShrinker, upgrade_fpn_keys
from livepose.core.nn.layers import count_parameters, load_state_dict_reporting
from livepose.core.nn.mnasnet import STAGES, MNASNet, mnasnet_depths


def test_mnasnet_matches_torchvision_layout_and_dvmvs_counts():
    net = MNASNet(alpha=1.0)
    keys = list(net.state_dict())
    # DVMVS's FeatureExtractor holds layers[0:14]: 306 keys, 2,690,152 parameters.
    assert len(keys) == 306
    assert count_parameters(net) == 2_690_152
    assert keys[0] == "layers.0.weight"
    assert "layers.13.0.layers.7.running_var" in keys
    assert len(net.layers) == 14
    assert len(MNASNet(include_head=True).layers) == 17
    assert mnasnet_depths(1.0) == [32, 16, 24, 40, 80, 96, 192, 320]


def test_mnasnet_stage_shapes_and_early_stop():
    net = MNASNet(alpha=1.0).eval()
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        out = net(x)
    expect = {"stage1": (16, 2), "stage2": (24, 4), "stage3": (40, 8), "stage4": (80, 16), "stage5": (96, 16), "stage6": (320, 32)}
    assert list(out) == list(expect)
    for name, (ch, stride) in expect.items():
        assert out[name].shape == (1, ch, 64 // stride, 96 // stride), name
        assert net.stage_channels[name] == ch and net.stage_strides[name] == stride
    with torch.no_grad():
        part = net(x, stages=["stage2", "stage3", "stage4"])  # NeuralRecon's taps
    assert list(part) == ["stage2", "stage3", "stage4"]
    assert torch.allclose(part["stage4"], out["stage4"])
    with pytest.raises(KeyError, match="head"):
        net(x, stages=["head"])
    with pytest.raises(KeyError, match="nope"):
        net.stage_modules("nope")
    # slicing by stage shares modules with ``layers`` (the DVMVS / NeuralRecon split)
    assert net.stage_modules("stage6")[0] is net.layers[12]
    assert set(STAGES) >= set(expect)


def test_mnasnet_reduced_width():
    net = MNASNet(alpha=0.5).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, 32, 32))
    assert out["stage6"].shape[1] == net.stage_channels["stage6"] == mnasnet_depths(0.5)[7]
    assert count_parameters(net) < count_parameters(MNASNet(1.0)) / 2
    with pytest.raises(ValueError, match="alpha"):
        MNASNet(alpha=0)


def test_feature_pyramid_shapes():
    fpn = FeaturePyramid([4, 8, 16], 6)
    feats = [torch.randn(2, 4, 16, 20), torch.randn(2, 8, 8, 10), torch.randn(2, 16, 4, 5)]
    out = fpn(feats)
    assert [tuple(o.shape) for o in out] == [(2, 6, 16, 20), (2, 6, 8, 10), (2, 6, 4, 5)]
    with pytest.raises(ValueError, match="3 levels"):
        fpn(feats[:2])
    shrink = FeatureShrinker()
    assert count_parameters(shrink) == 62_272
    ins = [torch.randn(1, c, 64 // s, 80 // s) for c, s in zip((16, 24, 40, 96, 320), (2, 4, 8, 16, 32))]
    outs = shrink(*ins)
    assert [tuple(o.shape) for o in outs] == [(1, 32, 32, 40), (1, 32, 16, 20), (1, 32, 8, 10), (1, 32, 4, 5)]


@pytest.mark.shared
def test_official_feature_pyramid_loads_strictly(dvmvs_weights_dir):
    state = torch.load(dvmvs_weights_dir / "1_feature_pyramid", map_location="cpu", weights_only=True)
    shrinker = FeatureShrinker()
    result = shrinker.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert torch.equal(shrinker.fpn.layer_blocks[4].weight, state["fpn.layer_blocks.4.weight"])
    load_state_dict_reporting(FeatureShrinker(), state, source="1_feature_pyramid")  # same, via the reporter
    # the modern torchvision naming maps back onto the legacy layout
    modern = {k.replace("inner_blocks.0.", "inner_blocks.0.0."): v for k, v in state.items()}
    assert "fpn.inner_blocks.0.0.weight" in modern
    FeatureShrinker().load_state_dict(upgrade_fpn_keys(modern), strict=True)


def test_reporting_loader_names_every_mismatch():
    shrinker = FeatureShrinker()
    state = shrinker.state_dict()
    state.pop("fpn.inner_blocks.1.bias")
    state["fpn.layer_blocks.2.weight"] = torch.zeros(32, 32, 1, 1)
    state["extra.weight"] = torch.zeros(1)
    with pytest.raises(DataFormatError) as info:
        load_state_dict_reporting(FeatureShrinker(), state, source="my_file")
    msg = str(info.value)
    assert "my_file" in msg and "3 problems" in msg
    assert "missing key 'fpn.inner_blocks.1.bias'" in msg
    assert "shape mismatch for 'fpn.layer_blocks.2.weight'" in msg and "(32, 32, 1, 1)" in msg
    assert "unexpected key 'extra.weight'" in msg
    with pytest.raises(DataFormatError, match="expected a state dict"):
        load_state_dict_reporting(FeatureShrinker(), [1, 2], source="x")
