"""Atlas: exact Avg+/Avg- on the sparse feature volume, local re-prediction, the network
shapes and the official-checkpoint key mapping (tiny widths throughout)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Bundle, Frame
from livepose.plugins.atlas.checkpoint import load_official_state_dict, official_to_livepose_key, read_checkpoint
from livepose.plugins.atlas.model import AtlasConfig, AtlasNet, EncoderDecoder, TSDFHead, count_parameters
from livepose.plugins.atlas.reconstruction import AtlasDeintegrator, AtlasIntegrator, AtlasReconstruction
from livepose.plugins.atlas.volume import BlockFeatureVolume

TINY = dict(
    backbone_width=4,
    backbone_layers=(1, 1, 1, 1),
    fpn_channels=8,
    channels=(4, 8, 8, 8),
    layers_down=(1, 1, 1, 1),
    layers_up=(1, 1, 1),
    image_size=(64, 64),
    voxel_size=0.1,
    max_depth=2.0,
)
K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])


@pytest.fixture(scope="module")
def tiny_net() -> AtlasNet:
    torch.manual_seed(0)
    net = AtlasNet(AtlasConfig(**TINY)).eval()
    for m in net.modules():  # non-trivial BN so the test sees real values
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            torch.nn.init.uniform_(m.weight, 0.5, 1.5)
            torch.nn.init.uniform_(m.bias, -0.2, 0.2)
    return net


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = [x, 0.05 * x, 0.0]
    return pose


def _frames(n: int, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    return [Frame(index=i, image=rng.integers(0, 256, (60, 80, 3), dtype=np.uint8), intrinsics=K) for i in range(n)]


def _bundle(bid: int, frames: list[Frame], shift: float = 0.0) -> Bundle:
    poses = np.stack([_pose(0.13 * f.index + shift, 0.07 * f.index) for f in frames])
    return Bundle(bid, frames, poses)


def _vol_state(rec: AtlasReconstruction) -> dict:
    return rec.volume.state_dict()


def _assert_same_volume(a: dict, b: dict) -> None:
    for key in ("keys", "sums", "counts"):
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("store", ["features", "images"])
def test_deintegrate_restores_sums_and_counts_exactly(tiny_net, store):
    frames = _frames(6)
    first, second = _bundle(0, frames[:3]), _bundle(1, frames[3:])
    rec = AtlasReconstruction(tiny_net, store=store)
    integ, deinteg = AtlasIntegrator(), AtlasDeintegrator()
    integ.integrate(rec, first)
    only_first = _vol_state(rec)
    assert int(only_first["counts"].sum()) > 0
    integ.integrate(rec, second)
    # an update of the second bundle: out with the old poses, in with new ones, out again
    moved = _bundle(1, frames[3:], shift=0.031)
    deinteg.deintegrate(rec, second)
    integ.integrate(rec, moved)
    assert not torch.equal(_vol_state(rec)["counts"].sum(), only_first["counts"].sum())
    deinteg.deintegrate(rec, moved)
    _assert_same_volume(_vol_state(rec), only_first)
    deinteg.deintegrate(rec, first)
    assert rec.volume.n_blocks == 0  # emptied blocks are freed
    assert len(rec.feature_cache) == (6 if store == "features" else 0)


def test_order_does_not_matter_and_sum_is_divided_only_on_read(tiny_net):
    frames = _frames(4, seed=3)
    a, b = _bundle(0, frames[:2]), _bundle(1, frames[2:])
    r1, r2 = AtlasReconstruction(tiny_net), AtlasReconstruction(tiny_net)
    for rec, order in ((r1, (a, b)), (r2, (b, a))):
        for bundle in order:
            rec.apply(bundle, +1)
    _assert_same_volume(_vol_state(r1), _vol_state(r2))
    lo, dims = r1.block_bounds()
    mean, counts = r1.volume.dense(lo, dims)
    assert counts.max() == 4 and (mean[:, counts == 0] == 0).all()
    # the mean read-out is the average of the per-frame fixed-point features
    sums = mean.to(torch.float64) * counts.clamp(min=1)
    assert torch.allclose(sums * r1.volume.scale, torch.round(sums * r1.volume.scale), atol=1e-2)


def test_deintegrating_what_was_never_integrated_fails_clearly(tiny_net):
    rec = AtlasReconstruction(tiny_net)
    with pytest.raises(ValueError, match="not integrated"):
        AtlasDeintegrator().deintegrate(rec, _bundle(0, _frames(1)))


def test_backprojection_is_atlas_nearest_pixel():
    vol = BlockFeatureVolume(channels=1, voxel_size=0.5, block_size=8, frac_bits=0)
    k_feat = np.array([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]])
    feats = torch.arange(16, dtype=torch.int64).view(1, 4, 4)
    touched = vol.add_frame(feats, k_feat, np.eye(4), max_depth=1.0)
    lo, dims = np.array([-1, -1, -1]), np.array([2, 2, 2])
    mean, counts = vol.dense(lo, dims)
    # voxel (0, 0, 2) is at z = 1.0 on the optical axis: px = round(1.5) = 2, py = 2
    assert counts[8, 8, 10] == 1 and mean[0, 8, 8, 10] == feats[0, 2, 2]
    # voxel (1, 0, 2) at x = 0.5: px = round(2 * 0.5 + 1.5) = round(2.5) = 2 (half to even)
    assert mean[0, 9, 8, 10] == feats[0, 2, 2]
    assert counts[8, 8, 8] == 0  # the camera centre (z = 0) is not in front of the camera
    assert counts[8, 8, 11] == 0  # z = 1.5 is beyond max_depth
    assert touched == int(counts.sum())


def test_update_repredicts_only_near_changed_blocks(tiny_net):
    frames = _frames(8, seed=5)
    far = [Frame(index=10 + i, image=f.image, intrinsics=K) for i, f in enumerate(frames[:2])]
    rec = AtlasReconstruction(tiny_net, margin_blocks=1, context_blocks=1)
    integ = AtlasIntegrator()
    integ.integrate(rec, _bundle(0, frames[:2]))
    moved_far = Bundle(1, far, np.stack([_pose(6.0 + 0.1 * i) for i in range(2)]))
    integ.integrate(rec, moved_far)
    assert set(rec.tsdf_blocks) == set(rec.volume.blocks())  # every allocated block has a TSDF
    before = {k: v.copy() for k, v in rec.tsdf_blocks.items()}
    AtlasDeintegrator().deintegrate(rec, moved_far)
    changed = set(rec.volume.dirty)
    integ.integrate(rec, Bundle(1, far, np.stack([_pose(6.05 + 0.1 * i) for i in range(2)])))
    near = rec._dilate(changed | set(rec.volume.blocks()) - set(before), 1)
    for key, block in before.items():
        if key not in near and key in rec.tsdf_blocks:
            assert np.array_equal(rec.tsdf_blocks[key], block), key
    assert any(not np.array_equal(rec.tsdf_blocks[k], before[k]) for k in before if k in rec.tsdf_blocks and k in near)
    assert rec.last_predicted_blocks < rec.volume.n_blocks


def test_full_reprediction_is_the_whole_volume_pass_and_local_differs(tiny_net):
    frames = _frames(2, seed=5)
    far = [Frame(index=10 + i, image=f.image, intrinsics=K) for i, f in enumerate(frames)]
    far_bundle = lambda x: Bundle(1, far, np.stack([_pose(x + 0.1 * i) for i in range(2)]))  # noqa: E731
    recs = {mode: AtlasReconstruction(tiny_net, reprediction=mode) for mode in ("local", "full")}
    for rec in recs.values():
        AtlasIntegrator().integrate(rec, _bundle(0, frames))
        AtlasIntegrator().integrate(rec, far_bundle(3.0))
        AtlasDeintegrator().deintegrate(rec, far_bundle(3.0))
        AtlasIntegrator().integrate(rec, far_bundle(3.05))
        rec.dense_tsdf()
    _assert_same_volume(_vol_state(recs["local"]), _vol_state(recs["full"]))
    full = recs["full"]
    whole = full.predict_full()
    lo, _ = full.block_bounds()
    b = full.block_size
    assert set(full.tsdf_blocks) == set(full.volume.blocks()) == set(recs["local"].tsdf_blocks)
    for key, block in full.tsdf_blocks.items():
        r = [(key[d] - int(lo[d])) * b for d in range(3)]
        assert np.array_equal(block, whole[r[0]:r[0] + b, r[1]:r[1] + b, r[2]:r[2] + b]), key
    diff = [np.abs(recs["local"].tsdf_blocks[k] - full.tsdf_blocks[k]).max() for k in full.tsdf_blocks]
    assert max(diff) > 0  # the local pass's margin is a real (small) approximation
    with pytest.raises(ConfigError, match="method.reprediction"):
        AtlasReconstruction(tiny_net, reprediction="global")


def test_volume_bounds_fill_the_box_past_max_depth_and_stay_exact(tiny_net):
    frames = _frames(4, seed=2)
    box = [[-1.0, -1.0, 0.0], [1.5, 1.0, 4.0]]  # the network's max_depth is 2 m; the box reaches 4 m
    capped = AtlasReconstruction(tiny_net)
    filled = AtlasReconstruction(tiny_net, volume_bounds=box)
    deeper = AtlasReconstruction(tiny_net, max_depth=4.0)
    for rec in (capped, filled, deeper):
        rec.apply(_bundle(0, frames), +1)
    ijk_of = lambda rec: rec.volume.state_dict()["keys"]  # noqa: E731 - block keys
    z_reach = lambda rec: float(torch.as_tensor(ijk_of(rec))[:, 2].max() + 1) * 8 * 0.1  # noqa: E731
    assert z_reach(capped) < 2.9 and z_reach(filled) >= 3.9 and z_reach(deeper) >= 3.9
    lo_blocks = torch.as_tensor(ijk_of(filled)).min(0).values
    assert bool((lo_blocks >= torch.tensor([-2, -2, 0])).all())  # clipped to the box (blocks of 0.8 m)
    before = filled.volume.state_dict()
    filled.apply(_bundle(1, frames[:2], shift=0.2), +1)
    filled.apply(_bundle(1, frames[:2], shift=0.2), -1)
    _assert_same_volume(filled.volume.state_dict(), before)
    for bad in ([[0, 0, 0], [0, 1, 1]], [[0, 0], [1, 1]], "box"):
        with pytest.raises(ConfigError, match="method.volume_bounds"):
            AtlasReconstruction(tiny_net, volume_bounds=bad)
    with pytest.raises(ConfigError, match="method.max_depth"):
        AtlasReconstruction(tiny_net, max_depth=-1.0)


def test_state_dict_round_trip_and_mesh(tiny_net):
    rec = AtlasReconstruction(tiny_net)
    AtlasIntegrator().integrate(rec, _bundle(0, _frames(3)))
    state = rec.state_dict()
    other = AtlasReconstruction(tiny_net)
    other.load_state_dict(state)
    _assert_same_volume(_vol_state(rec), _vol_state(other))
    assert rec.memory_bytes() > 0
    mesh = other.extract_mesh()
    assert mesh.vertices.shape[1] == 3
    assert AtlasReconstruction(tiny_net).extract_mesh().vertices.shape == (0, 3)
    with pytest.raises(DataFormatError, match="volume"):
        other.load_state_dict({"feature_cache": {}})


def test_network_shapes_heads_and_config_errors():
    cfg = AtlasConfig()
    assert count_parameters(EncoderDecoder(cfg)) == 21_695_040  # the original's 3D net
    assert cfg.head_voxel_sizes() == pytest.approx([0.16, 0.08, 0.04])
    net = AtlasNet(AtlasConfig(**TINY)).eval()
    with torch.no_grad():
        feats = net.features2d(torch.rand(1, 3, 64, 64) * 255)
        outs = net.forward3d(torch.rand(1, 4, 16, 16, 8))
    assert tuple(feats.shape) == (1, 4, 16, 16)
    assert [tuple(o.shape) for o in outs] == [(1, 1, 4, 4, 2), (1, 1, 8, 8, 4), (1, 1, 16, 16, 8)]
    head = TSDFHead([2, 2])
    torch.nn.init.constant_(head.decoders[0].weight, 10.0)  # saturated coarse: tanh -> 1.05
    x = [torch.ones(1, 2, 2, 2, 2), torch.randn(1, 2, 4, 4, 4)]
    coarse, fine = head(x)
    assert torch.all(coarse > 1.0) and torch.all(fine == torch.tensor(0.999))
    for bad, field in [
        (dict(image_size=(60, 64)), "image_size"),
        (dict(layers_down=(1, 1)), "layers_down"),
        (dict(layers_up=(1,)), "layers_up"),
        (dict(voxel_size=0), "voxel_size"),
    ]:
        with pytest.raises(ConfigError, match=field):
            AtlasConfig(**bad)
    with pytest.raises(ConfigError, match="unknown field"):
        AtlasConfig.from_mapping({"chanels": [1]})
    with pytest.raises(ConfigError, match="store"):
        AtlasReconstruction(net, store="disk")


def _official_layout(cfg: AtlasConfig, net: AtlasNet) -> dict[str, torch.Tensor]:
    """A state dict laid out as the official Lightning checkpoint is (detectron2 ResNet
    names under ``backbone2d.0.bottom_up``), written from the architecture, not from
    the loader's mapping."""
    g = torch.Generator().manual_seed(1)
    out: dict[str, torch.Tensor] = {}

    def conv_norm(prefix: str, c_out: int, c_in: int, k: int) -> None:
        out[f"{prefix}.weight"] = torch.randn(c_out, c_in, k, k, generator=g)
        for name in ("weight", "bias", "running_mean"):
            out[f"{prefix}.norm.{name}"] = torch.randn(c_out, generator=g)
        out[f"{prefix}.norm.running_var"] = torch.rand(c_out, generator=g) + 0.5

    w = cfg.backbone_width
    conv_norm("backbone2d.0.bottom_up.stem.conv1", w, 3, 7)
    c_in = w
    for stage, n_blocks in zip(range(2, 6), cfg.backbone_layers):
        mid = w * 2 ** (stage - 2)
        for b in range(n_blocks):
            p = f"backbone2d.0.bottom_up.res{stage}.{b}"
            if b == 0:
                conv_norm(f"{p}.shortcut", 4 * mid, c_in, 1)
            conv_norm(f"{p}.conv1", mid, c_in, 1)
            conv_norm(f"{p}.conv2", mid, mid, 3)
            conv_norm(f"{p}.conv3", 4 * mid, mid, 1)
            c_in = 4 * mid
    for key, value in net.state_dict().items():  # FPN, FPNFeature, 3D net, heads: same names
        if not key.startswith("backbone2d.0.bottom_up") and not key.endswith("num_batches_tracked"):
            out[key] = torch.randn(value.shape, generator=g)
    out["heads3d.heads.1.decoders.0.weight"] = torch.randn(41, 4, 1, 1, 1, generator=g)  # semseg
    return out


def test_official_checkpoint_keys_map_onto_ours(tmp_path):
    cfg = AtlasConfig(**TINY)
    net = AtlasNet(cfg)
    official = _official_layout(cfg, net)
    official["backbone3d.layers_up_conv.0.weight"] = torch.randn(3, 3, 1, 1, 1)  # wrong shape
    ckpt = {"state_dict": official, "epoch": 240, "hyper_parameters": {"MODEL.VOXEL_SIZE": 0.04}}
    path = tmp_path / "final.ckpt"
    torch.save(ckpt, path)
    report = load_official_state_dict(net, read_checkpoint(path))
    assert set(report.unmapped) == {"heads3d.heads.1.decoders.0.weight", "backbone3d.layers_up_conv.0.weight"}
    assert "shape" in report.unmapped["backbone3d.layers_up_conv.0.weight"]
    assert report.missing == ["backbone3d.layers_up_conv.0.weight"]
    state = net.state_dict()
    for key, value in official.items():
        if key in report.unmapped:
            continue
        ours = official_to_livepose_key(key)
        expected = -value if re.match(r"heads3d\.heads\.0\.", key) else value
        assert torch.equal(state[ours], expected), key
    assert "backbone2d.0.bottom_up.layer1.0.downsample.1.running_var" in report.loaded
    assert "layer4.0.bn3" in official_to_livepose_key("backbone2d.0.bottom_up.res5.0.conv3.norm.bias")
    assert "unmapped heads3d.heads.1.decoders.0.weight" in report.summary()
    (tmp_path / "bad.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataFormatError, match="bad.ckpt"):
        read_checkpoint(tmp_path / "bad.ckpt")
    with pytest.raises(DataFormatError, match="not found"):
        read_checkpoint(tmp_path / "missing.ckpt")


def test_loss_masks_balance_and_sparsified_voxels():
    from livepose.plugins.atlas.model import tsdf_loss

    target = torch.ones(1, 1, 2, 2, 4)
    target[..., 0] = -0.5  # one band voxel per column, three free ones
    observed = torch.ones_like(target, dtype=torch.bool)
    pred = torch.ones_like(target)  # perfect on free space, wrong on the band
    plain, _ = tsdf_loss([pred], [target], [observed])
    balanced, _ = tsdf_loss([pred], [target], [observed], balance=True)
    band_err = float((torch.log(torch.tensor(2.0)) + torch.log(torch.tensor(1.5))).item())
    assert plain.item() == pytest.approx(band_err / 4, rel=1e-5)
    assert balanced.item() == pytest.approx(band_err / 2, rel=1e-5)
    none_valid = [torch.zeros_like(observed)]
    assert tsdf_loss([pred], [target], [observed], valid=none_valid)[0].item() == 0.0
    # a confident coarse prediction removes the finer voxels under it from the loss
    coarse = torch.full((1, 1, 1, 1, 2), 1.0)
    fine_loss = tsdf_loss([coarse, pred], [torch.ones_like(coarse), target], [torch.ones_like(coarse, dtype=torch.bool), observed])[1]
    assert fine_loss[1] == 0.0
