"""DeepVideoMVS plugin: FusionNet architecture and weights, geometry, keyframe buffer, TSDF integration."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Bundle, Frame
from livepose.core.nn.layers import count_parameters
from livepose.plugins.deepvideomvs import geometry
from livepose.plugins.deepvideomvs.baseline import plane_sweep_depth
from livepose.plugins.deepvideomvs.keyframes import KeyframeBuffer, KeyframeDecision, measurement_penalty
from livepose.plugins.deepvideomvs.model import MODULE_FILES, FusionNet, FusionNetWidths
from livepose.plugins.deepvideomvs.predictor import DepthPredictor
from livepose.plugins.deepvideomvs.weights import load_checkpoint, load_official_weights, official_state_dicts, save_checkpoint

TINY = FusionNetWidths(mnasnet_alpha=0.25, fpn_channels=4, hyper_channels=2, n_planes=8)


def translation(x=0.0, y=0.0, z=0.0):
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose


def plane_view(pose, k, hw, plane_z=2.0, seed=0):
    """Image + exact depth of a textured wall z = plane_z (world), seen by a camera looking along +z.

    The texture is a fixed random pattern in world (x, y), so views agree photometrically.
    """
    h, w = hw
    rng = np.random.default_rng(seed)
    tex = rng.integers(0, 255, size=(64, 64, 3)).astype(np.float64)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(k) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    rays_w = pose[:3, :3] @ rays
    t = (plane_z - pose[2, 3]) / rays_w[2]
    pts = pose[:3, 3:4] + rays_w * t
    tu = (pts[0] / 0.05) % 64
    tv = (pts[1] / 0.05) % 64
    img = tex[tv.astype(int) % 64, tu.astype(int) % 64].reshape(h, w, 3)
    depth = (t * rays[2]).reshape(h, w).astype(np.float32)
    return img.astype(np.uint8), depth


def small_k(h, w, f=None):
    f = f or 0.9 * w
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


# ----------------------------------------------------------------------------- architecture


@pytest.fixture(scope="module")
def official_net():
    torch.manual_seed(0)
    return FusionNet().eval()


def test_default_widths_match_the_official_files(official_net):
    net = official_net
    expected = {  # keys, parameters per official file (METHODS.md section 6)
        "feature_extractor": (306, 2_690_152),
        "feature_shrinker": (20, 62_272),
        "cost_volume_encoder": (96, 8_984_128),
        "lstm_fusion": (1, 18_874_368),
        "cost_volume_decoder": (94, 4_063_269),
    }
    for attr, (keys, params) in expected.items():
        module = getattr(net, attr)
        assert (len(module.state_dict()), count_parameters(module)) == (keys, params), attr
    sd = net.cost_volume_encoder.state_dict()
    assert sd["aggregator0.0.weight"].shape == (32, 96, 5, 5)
    assert "encoder_block3.standard_convolution.conv2.1.running_mean" in sd
    dec = net.cost_volume_decoder.state_dict()
    assert dec["decoder_block1.up_convolution.conv.0.weight"].shape == (256, 512, 3, 3)
    assert dec["refine.0.0.weight"].shape == (32, 36, 5, 5) and dec["depth_layer_full.0.bias"].shape == (1,)
    assert net.lstm_fusion.state_dict()["lstm_cell.conv.weight"].shape == (2048, 1024, 3, 3)
    assert list(MODULE_FILES) == ["0_feature_extractor", "1_feature_pyramid", "2_encoder", "3_lstm_fusion", "4_decoder"]
    planes = net.planes.numpy()
    assert planes.shape == (64,) and planes[0] == pytest.approx(20.0) and planes[-1] == pytest.approx(0.25)
    assert np.allclose(np.diff(1.0 / planes), (4.0 - 0.05) / 63)


@pytest.mark.parametrize("which", ["tiny", "official"])
def test_every_module_output_shape(which, request):
    torch.manual_seed(0)
    net = FusionNet(TINY).eval() if which == "tiny" else request.getfixturevalue("official_net")
    widths = net.widths
    h, w, b = 64, 96, 1
    f, hc, d = widths.fpn_channels, widths.hyper_channels, widths.n_planes
    image = torch.randn(b, 3, h, w)
    with torch.no_grad():
        stages = net.feature_extractor(image)
        assert [s.shape[1:] for s in stages] == [
            (c, h // s, w // s) for c, s in zip(net.feature_extractor.out_channels, (2, 4, 8, 16, 32))
        ]
        feats = net.feature_shrinker(*stages)
        assert [tuple(x.shape) for x in feats] == [(b, f, h // s, w // s) for s in (2, 4, 8, 16)]
        cost = torch.randn(b, d, h // 2, w // 2)
        enc = net.cost_volume_encoder(*feats, cost)
        assert [tuple(x.shape) for x in enc] == [(b, hc * m, h // s, w // s) for m, s in ((1, 2), (2, 4), (4, 8), (8, 16), (16, 32))]
        hidden, cell = net.lstm_fusion(enc[-1], None, None, torch.eye(4)[None], None, torch.eye(3)[None])
        assert hidden.shape == cell.shape == enc[-1].shape
        depths = net.cost_volume_decoder(image, *enc[:4], hidden)
        assert [tuple(x.shape) for x in depths] == [(b, h // s, w // s) for s in (1, 2, 4, 8, 16)]
        for depth in depths:  # sigmoid heads: depth within [min_depth, max_depth]
            assert float(depth.min()) >= widths.min_depth - 1e-5 and float(depth.max()) <= widths.max_depth + 1e-3


def test_step_runs_with_warped_state_and_hidden_is_zero_where_no_depth():
    torch.manual_seed(0)
    net = FusionNet(TINY).eval()
    h, w = 64, 64
    k = torch.as_tensor(small_k(h, w), dtype=torch.float32)[None]
    image = torch.randn(1, 3, h, w)
    p0, p1 = torch.eye(4)[None], torch.as_tensor(translation(0.1), dtype=torch.float32)[None]
    with torch.no_grad():
        meas = net.features(image)[0]
        d0, state = net.step(image, p0, k, [meas], [p1])
        d1, state1 = net.step(image, p1, k, [meas], [p0], state=state, previous_pose=p0, previous_depth=d0[0][:, None])
        # an estimate of 0 everywhere (nothing splatted) zeroes the warped hidden state:
        # with a zero cell too, the step equals a step from the zero state
        zero = torch.zeros(1, 1, 2, 2)
        cell0 = torch.zeros_like(state[1])
        warped_h, _ = net.lstm_fusion(state[0], (state[0], cell0), p0, p1, zero, k / 32)
        fresh_h, _ = net.lstm_fusion(state[0], None, None, p1, None, k / 32)
        kept_h, _ = net.lstm_fusion(state[0], (state[0], cell0), None, p1, None, k / 32)
    assert d1[0].shape == (1, h, w) and torch.isfinite(d1[0]).all()
    assert torch.allclose(warped_h, fresh_h, atol=1e-6)
    assert not torch.allclose(kept_h, fresh_h, atol=1e-6)


def test_widths_config_errors():
    with pytest.raises(ConfigError, match="unknown key"):
        FusionNetWidths.from_mapping({"hyper": 3})
    with pytest.raises(ConfigError, match="min_depth"):
        FusionNetWidths.from_mapping({"min_depth": 5, "max_depth": 1})
    with pytest.raises(ConfigError, match="hyper_channels"):
        FusionNetWidths.from_mapping({"hyper_channels": 0})
    assert FusionNetWidths.from_mapping({"hyper_channels": "4"}).hyper_channels == 4


# ----------------------------------------------------------------------------- weights


OFFICIAL_SHRINKER = FusionNetWidths(mnasnet_alpha=1.0, fpn_channels=32, hyper_channels=2, n_planes=64)


def _write_folder(folder, net, legacy=("2_encoder",)):
    folder.mkdir()
    for name, state in official_state_dicts(net).items():
        torch.save(state, folder / name, _use_new_zipfile_serialization=name not in legacy)


@pytest.mark.shared
def test_weights_dir_loads_five_files_with_the_real_pyramid(tmp_path, dvmvs_weights_dir):
    torch.manual_seed(1)
    source = FusionNet(OFFICIAL_SHRINKER)
    folder = tmp_path / "weights"
    _write_folder(folder, source)
    shutil.copyfile(dvmvs_weights_dir / "1_feature_pyramid", folder / "1_feature_pyramid")  # the real, legacy file
    torch.manual_seed(2)
    net = FusionNet(OFFICIAL_SHRINKER)
    load_official_weights(net, folder)
    real = torch.load(dvmvs_weights_dir / "1_feature_pyramid", map_location="cpu", weights_only=True)
    assert torch.equal(net.feature_shrinker.fpn.inner_blocks[4].weight, real["fpn.inner_blocks.4.weight"])
    for attr in ("feature_extractor", "cost_volume_encoder", "lstm_fusion", "cost_volume_decoder"):
        for key, value in getattr(source, attr).state_dict().items():
            assert torch.equal(getattr(net, attr).state_dict()[key], value), (attr, key)


def test_weights_dir_reports_missing_files_keys_and_shapes(tmp_path):
    net = FusionNet(TINY)
    with pytest.raises(DataFormatError, match="not a folder"):
        load_official_weights(net, tmp_path / "nowhere")
    folder = tmp_path / "w"
    _write_folder(folder, net)
    (folder / "3_lstm_fusion").unlink()
    with pytest.raises(DataFormatError, match="missing official weight file.*3_lstm_fusion"):
        load_official_weights(net, folder)
    states = official_state_dicts(FusionNet(TINY))
    enc = dict(states["2_encoder"])
    enc["aggregator0.0.weight"] = torch.zeros(1, 1, 5, 5)
    dec = dict(states["4_decoder"])
    del dec["refine.1.0.weight"]
    torch.save(states["3_lstm_fusion"], folder / "3_lstm_fusion")
    torch.save(enc, folder / "2_encoder")
    torch.save(dec, folder / "4_decoder")
    with pytest.raises(DataFormatError) as info:
        load_official_weights(net, folder)
    msg = str(info.value)
    assert "2_encoder (cost_volume_encoder): shape mismatch for 'aggregator0.0.weight'" in msg
    assert "4_decoder (cost_volume_decoder): missing key 'refine.1.0.weight'" in msg
    (folder / "0_feature_extractor").write_bytes(b"garbage")
    with pytest.raises(DataFormatError, match="0_feature_extractor.*weights_only"):
        load_official_weights(net, folder)


def test_livepose_checkpoint_roundtrip_and_errors(tmp_path):
    net = FusionNet(TINY)
    save_checkpoint(net, tmp_path / "c.pt", (64, 96), meta={"note": "x"})
    loaded, meta = load_checkpoint(tmp_path / "c.pt")
    assert meta["image_size"] == [64, 96] and meta["widths"]["hyper_channels"] == 2
    for key, value in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    with pytest.raises(DataFormatError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"state_dict": {}}, tmp_path / "bad.pt")
    with pytest.raises(DataFormatError, match="livepose DeepVideoMVS checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")


# ----------------------------------------------------------------------------- geometry


def test_pose_distance_and_penalty():
    combined, r, t = geometry.pose_distance(np.eye(4), translation(0.3, 0.4))
    assert (t, r, combined) == pytest.approx((0.5, 0.0, 0.5))
    rot = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    rot[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    _, r, _ = geometry.pose_distance(np.eye(4), rot)
    assert r == pytest.approx(np.sqrt(2 * (1 - (1 + 2 * c) / 3)))
    assert measurement_penalty(0.0, 0.10) == pytest.approx(5 * 0.05**2)  # too short: 5x
    assert measurement_penalty(0.0, 0.20) == pytest.approx(0.05**2)


def test_plane_sweep_recovers_a_wall():
    h, w = 48, 64
    k = small_k(h, w)
    ref_pose, meas = translation(0.0), [translation(0.15), translation(-0.1, 0.05)]
    ref_img, ref_depth = plane_view(ref_pose, k, (h, w), plane_z=2.0)
    meas_imgs = [plane_view(p, k, (h, w), plane_z=2.0)[0] for p in meas]
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))[None]  # noqa: E731
    img_t = lambda a: torch.as_tensor(a.astype(np.float32)).permute(2, 0, 1)[None] / 255.0  # noqa: E731
    planes = geometry.depth_planes(64, 0.25, 20.0)
    depth = plane_sweep_depth(img_t(ref_img), [img_t(m) for m in meas_imgs], t(ref_pose), [t(p) for p in meas], t(k), planes)[0]
    inner = depth[8:-8, 8:-8].numpy()
    step = np.abs(1 / planes[30] - 1 / planes[31])
    assert np.median(np.abs(1.0 / inner - 1.0 / 2.0)) <= step  # within one inverse-depth plane


def test_depth_warp_and_splat_are_identity_for_identity_pose():
    h, w = 16, 20
    k = torch.as_tensor(small_k(h, w), dtype=torch.float32)[None]
    src = torch.randn(1, 3, h, w)
    depth = torch.full((1, 1, h, w), 2.0)
    out = geometry.warp_by_depth(src, depth, torch.eye(4)[None], k)
    assert torch.allclose(out, src, atol=1e-4)
    half = k.clone()
    half[:, :2] /= 2
    splat = geometry.splat_previous_depth(torch.full((1, 1, h, w), 3.0), torch.eye(4)[None], k, half)
    assert splat.shape == (1, 1, h // 2, w // 2) and float(splat.max()) == pytest.approx(3.0)
    assert float((splat > 0).float().mean()) > 0.9
    # moving the camera 1 m back makes everything 1 m farther
    back = torch.as_tensor(translation(z=-1.0), dtype=torch.float32)[None]
    splat = geometry.splat_previous_depth(torch.full((1, 1, h, w), 3.0), torch.linalg.inv(back), k, half)
    assert float(splat[splat > 0].mean()) == pytest.approx(4.0)


# ----------------------------------------------------------------------------- keyframe buffer


def test_keyframe_buffer_decisions_selection_and_lost_tracking():
    buf = KeyframeBuffer(buffer_size=5, keyframe_pose_distance=0.1, lost_limit=3)
    assert buf.try_new_keyframe(translation(0.0), "a") == KeyframeDecision.FIRST
    assert buf.try_new_keyframe(translation(0.05), "x") == KeyframeDecision.TOO_CLOSE
    for i in range(1, 7):
        assert buf.try_new_keyframe(translation(0.11 * i), f"k{i}") == KeyframeDecision.NEW
    assert len(buf) == 5  # oldest dropped: k2..k6 remain
    # reference k6 (0.66 m); candidates k2..k5 at t = 0.44, 0.33, 0.22, 0.11 m; penalties
    # 0.29^2 = 0.084, 0.18^2 = 0.032, 0.07^2 = 0.0049, 5 * 0.04^2 = 0.008 (short baselines cost 5x)
    chosen = sorted(item for _, item in buf.best_measurement_frames(2))
    assert chosen == ["k4", "k5"]
    assert len(buf.best_measurement_frames(10)) == 4
    nan = np.full((4, 4), np.nan)
    assert [buf.try_new_keyframe(nan, None) for _ in range(3)] == [KeyframeDecision.INVALID] * 3
    assert buf.try_new_keyframe(nan, None) == KeyframeDecision.TRACKING_LOST and len(buf) == 0
    assert buf.try_new_keyframe(nan, None) == KeyframeDecision.INVALID_EMPTY
    assert buf.try_new_keyframe(translation(3.0), "b") == KeyframeDecision.FIRST


def test_predictor_resets_recurrent_state_when_tracking_is_lost():
    h, w = 64, 64
    k = small_k(h, w)
    pred = DepthPredictor(FusionNet(TINY), (h, w), 2, {"lost_limit": 2})
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    decisions = [pred.process(i, img, k, translation(0.12 * i))[0] for i in range(3)]
    assert decisions == [KeyframeDecision.FIRST, KeyframeDecision.NEW, KeyframeDecision.NEW]
    assert pred.state is not None and pred.previous_depth is not None
    bad = np.full((4, 4), np.inf)
    out = [pred.process(9, img, k, bad)[0] for _ in range(3)]
    assert out[-1] == KeyframeDecision.TRACKING_LOST
    assert pred.state is None and pred.previous_pose is None and len(pred.buffer) == 0
    with pytest.raises(ValueError, match="multiples of 32"):
        DepthPredictor(FusionNet(TINY), (60, 64))


# ----------------------------------------------------------------------------- livepose integration


def _parts(tmp_path, **overrides):
    """The method built from its typed config (checked as ``livepose run`` checks it) with a tiny random network
    of ``overrides["network"]`` (fusion by default)."""
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method
    from livepose.plugins.deepvideomvs.model import build_network

    torch.manual_seed(0)
    network = overrides.get("network", "fusion")
    save_checkpoint(build_network(network, TINY), tmp_path / f"tiny_{network}.pt", (64, 64))
    return build_method(get_method("deepvideomvs"), {"weights": str(tmp_path / f"tiny_{network}.pt"), "voxel_size": 0.1,
                                                     **overrides})


def _bundle(bundle_id, indices, poses, hw=(48, 64)):
    k = small_k(*hw)
    frames = []
    for i, pose in zip(indices, poses):
        img, _ = plane_view(pose, k, hw, plane_z=1.5)
        frames.append(Frame(index=i, image=img, intrinsics=k))
    return Bundle(bundle_id, frames, np.stack(poses))


@pytest.mark.parametrize("network", ["fusion", "pair"])
def test_integrate_then_deintegrate_is_exact_and_memory_counts_depths(tmp_path, network):
    parts = _parts(tmp_path, network=network)
    assert parts.info["network"] == network
    assert parts.info["integration"] == "linear (TSDF)"
    rec = parts.new_reconstruction()
    empty_bytes = rec.memory_bytes()
    poses = [translation(0.12 * i) for i in range(4)]
    b0 = _bundle(0, [0, 1, 2, 3], poses)
    parts.integrator.integrate(rec, b0)
    stored = rec.store.depths
    assert stored[0].depth is None and all(stored[i].depth.shape == (64, 64) for i in (1, 2, 3))
    assert stored[3].measurement_indices and set(stored[3].measurement_indices) <= {0, 1, 2}
    assert rec.volume.n_blocks > 0
    assert rec.memory_bytes() >= empty_bytes + sum(stored[i].depth.nbytes for i in (1, 2, 3))
    mesh = rec.extract_mesh()
    assert len(mesh.vertices) > 0
    ijk, tsdf, weight = rec.volume.voxels()
    # update: remove with the stale poses, add with new ones, then remove again -> empty
    new_poses = [p @ translation(0.02) for p in poses]
    predictions = rec.store.predictions
    parts.deintegrator.deintegrate(rec, b0)
    assert rec.volume.voxels()[0].shape[0] == 0
    parts.integrator.integrate(rec, _bundle(0, [0, 1, 2, 3], new_poses))
    assert rec.store.predictions == predictions  # depth computed once (relaxed policy)
    parts.deintegrator.deintegrate(rec, _bundle(0, [0, 1, 2, 3], new_poses))
    assert rec.volume.voxels()[0].shape[0] == 0
    parts.integrator.integrate(rec, b0)
    ijk2, tsdf2, weight2 = rec.volume.voxels()
    assert np.array_equal(ijk, ijk2) and np.allclose(tsdf, tsdf2) and np.array_equal(weight, weight2)


def test_recompute_depth_on_update_and_state_roundtrip(tmp_path):
    parts = _parts(tmp_path, recompute_depth_on_update=True)
    rec = parts.new_reconstruction()
    poses = [translation(0.12 * i) for i in range(3)]
    parts.integrator.integrate(rec, _bundle(0, [0, 1, 2], poses))
    before = rec.store.depths[2].depth.copy()
    count = rec.store.predictions
    parts.deintegrator.deintegrate(rec, _bundle(0, [0, 1, 2], poses))
    moved = [translation(0.12 * i, y=0.03 * i) for i in range(3)]
    parts.integrator.integrate(rec, _bundle(0, [0, 1, 2], moved))
    assert rec.store.predictions > count
    assert not np.allclose(rec.store.depths[2].depth, before)
    state = rec.state_dict()
    other = _parts(tmp_path, recompute_depth_on_update=True).new_reconstruction()
    other.load_state_dict(state)
    assert np.array_equal(other.store.depths[2].depth, rec.store.depths[2].depth)
    assert len(other.store.predictor.buffer) == len(rec.store.predictor.buffer)
    assert np.array_equal(other.volume.voxels()[1], rec.volume.voxels()[1])
    with pytest.raises(ConfigError, match="never integrated"):
        parts.deintegrator.deintegrate(rec, _bundle(5, [7], [translation(1.0)]))


def test_lost_tracking_between_keyframes_resets_the_buffer_and_lstm(tmp_path):
    """Lost frames never reach the method; the scheduler's count of them does, and the reset fires."""
    from livepose.core.scheduler import OnlineSession

    k = small_k(48, 64)

    def frame(i):
        img, _ = plane_view(translation(0.12 * i), k, (48, 64), plane_z=1.5)
        return Frame(index=i, image=img, intrinsics=k)

    resets = {}
    for n_lost in (3, 4):  # lost_limit 3: a run of 3 is tolerated, 4 counts as lost tracking
        parts = _parts(tmp_path, lost_limit=3)
        session = OnlineSession(parts, "deintegrate", {"bundle_size": 2, "update_threshold_m": 10.0})
        lost = set(range(4, 4 + n_lost))
        for t in range(4 + n_lost + 4):
            session.add_frame(frame(t), None if t in lost else translation(0.12 * t))
            session.step()
        store = session.reconstruction.store
        first_after = 4 + n_lost
        resets[n_lost] = parts.stats()["tracking_lost_resets"]
        decision = store.depths[first_after].decision
        if n_lost == 4:
            assert decision == KeyframeDecision.FIRST and store.depths[first_after].depth is None
            assert all(m >= first_after for m in store.depths[first_after + 1].measurement_indices)
        else:
            assert decision == KeyframeDecision.NEW and store.depths[first_after].depth is not None
    assert resets == {3: 0, 4: 1}


@pytest.mark.parametrize("measurement_poses", ["arrival", "latest"])
def test_measurement_poses_of_a_new_keyframe_after_an_update(tmp_path, measurement_poses):
    """arrival: a buffered keyframe measures with the pose it came with, whatever the strategy did since;
    latest: with the pose of its last re-integration."""
    poses = [translation(0.12 * i) for i in range(3)]
    moved = [translation(0.12 * i, y=0.05 * i) for i in range(3)]
    depths = []
    for update in (False, True):
        parts = _parts(tmp_path, measurement_poses=measurement_poses)
        rec = parts.new_reconstruction()
        parts.integrator.integrate(rec, _bundle(0, [0, 1, 2], poses))
        if update:
            parts.deintegrator.deintegrate(rec, _bundle(0, [0, 1, 2], poses))
            parts.integrator.integrate(rec, _bundle(0, [0, 1, 2], moved))
        parts.integrator.integrate(rec, _bundle(1, [3], [translation(0.36)]))
        depths.append(rec.store.depths[3].depth)
    assert np.array_equal(depths[0], depths[1]) is (measurement_poses == "arrival")
    with pytest.raises(ConfigError, match="measurement_poses"):
        _parts(tmp_path, measurement_poses="newest")


def test_build_rejects_bad_config(tmp_path):
    with pytest.raises(ConfigError, match="method.n_measurement_frames: expected an integer >= 1, got 0"):
        _parts(tmp_path, n_measurement_frames=0)
    with pytest.raises(ConfigError, match="method.recompute_depth_on_update: expected true or false"):
        _parts(tmp_path, recompute_depth_on_update="yes")
    with pytest.raises(ConfigError, match=r"method.image_size: expected \[height, width\], positive multiples of 32"):
        _parts(tmp_path, image_size=[60, 64])
    with pytest.raises(ConfigError, match="method.model: unknown key"):
        _parts(tmp_path, weights_dir=str(tmp_path), model={"n_plane": 8})
    with pytest.raises(DataFormatError, match="method.weights: .*nope.pt: weights file not found"):
        _parts(tmp_path, weights=str(tmp_path / "nope.pt"))


def test_the_config_is_a_dataclass_with_the_old_yaml_defaults():
    """configs/method/deepvideomvs.yaml is gone: its keys and defaults are DeepVideoMVSConfig's."""
    from livepose.core.config import compose
    from livepose.core.method_keys import method_yaml
    from livepose.core.plugins import get_method
    from livepose.plugins.deepvideomvs.config import DeepVideoMVSConfig, DeepVideoMVSTrainConfig

    assert get_method("deepvideomvs").config is DeepVideoMVSConfig and method_yaml("deepvideomvs") is None
    node = compose("run", ["method=deepvideomvs"]).method
    assert node.name == "deepvideomvs" and node.voxel_size == 0.04 and node.measurement_poses == "arrival"
    assert node.carve_free_space is True and node.image_size is None and node.train.image_size == [128, 160]
    assert dict(node.train.model) == {"mnasnet_alpha": 0.35, "fpn_channels": 16, "hyper_channels": 6, "n_planes": 64,
                                      "min_depth": 0.25, "max_depth": 20.0}
    assert DeepVideoMVSConfig().train == DeepVideoMVSTrainConfig()


@pytest.mark.parametrize("override,message", [
    ("method.voxel_sise=0.02", "method.voxel_sise"),  # Hydra refuses an unknown key while composing
    ("method.voxel_size=abc", "method.voxel_size"),  # and a wrong type
    ("method.lost_limit=1.5", "method.lost_limit"),
    ("method.train.batch_sise=3", "method.train.batch_sise"),
    ("method.train.cost_volume_loss=much", "method.train.cost_volume_loss"),
])
def test_misspelt_keys_and_wrong_types_fail_while_composing(override, message):
    from livepose.core.config import compose

    for config in ("run", "train"):
        with pytest.raises(ConfigError, match=message):
            compose(config, ["method=deepvideomvs", override])


@pytest.mark.parametrize("override,message", [
    ("+method.voxel_sise=0.02", "method=deepvideomvs: unknown key voxel_sise; valid keys: buffer_size, carve_free_space"),
    ("+method.train.batch_sise=3", "method.train: unknown key batch_sise; valid keys: batch_size, color_augmentation"),
    ("method.buffer_size=1", "method.buffer_size: expected an integer >= 2, got 1"),
    ("method.depth_filter_rel=1.0", "method.depth_filter_rel: expected a finite number >= 0 and < 1, got 1.0"),
    ("method.measurement_poses=newest", "method.measurement_poses: expected arrival | latest, got 'newest'"),
    ("method.train.sequence_length=1", "method.train.sequence_length: expected an integer >= 2, got 1"),
    ("method.train.cost_volume_loss=-1", "method.train.cost_volume_loss: expected a finite number >= 0, got -1"),
    ("method.train.image_size=[64,60]", r"method.train.image_size: expected \[height, width\], positive multiples of 32"),
    ("method.train.scale_augmentation=[1.5,0.5]", r"method.train.scale_augmentation: expected \[low, high\]"),
])
def test_added_keys_and_values_out_of_range_are_refused_naming_the_key(override, message):
    """Before anything is built or any training data loaded (livepose run and livepose train alike)."""
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method

    spec = get_method("deepvideomvs")
    with pytest.raises(ConfigError, match=message):
        build_method(spec, compose("run", ["method=deepvideomvs", override]).method)
    with pytest.raises(ConfigError, match=message):
        train_method(spec, compose("train", ["method=deepvideomvs", override, "data.train_scenes=[{name:nowhere}]"]))


def test_consistent_views_counts_agreeing_depth_maps():
    k = small_k(32, 40)
    depth = np.full((32, 40), 2.0, np.float32)
    depth[0, 0] = 0.0  # no depth: never counted
    moved = translation(0.1)
    # the same fronto-parallel plane z = 2 seen from a camera 10 cm to the side: depth 2 everywhere
    count = geometry.consistent_views(depth, k, translation(), [(depth, k, moved), (depth, k, translation())], 0.05)
    assert count[0, 0] == 0 and count[16, 20] == 2
    # pixels that leave the moved view's image agree only with the unmoved one
    assert count[16, 0] == 1 and count[16, -1] == 2
    wrong = depth * 1.2  # 20 % off: disagrees at 5 % tolerance, agrees at 25 %
    assert geometry.consistent_views(wrong, k, translation(), [(depth, k, translation())], 0.05).max() == 0
    assert geometry.consistent_views(wrong, k, translation(), [(depth, k, translation())], 0.25)[16, 20] == 1


def test_depth_filter_drops_disagreeing_pixels_and_stays_exact(tmp_path):
    parts = _parts(tmp_path, depth_filter_rel=0.1, depth_filter_views=2)
    assert parts.info["depth_filter_rel"] == 0.1
    rec = parts.new_reconstruction()
    poses = [translation(0.12 * i) for i in range(4)]
    b0 = _bundle(0, [0, 1, 2, 3], poses)
    parts.integrator.integrate(rec, b0)
    store = rec.store
    assert len(store.recent) == 2 and len(store.filtered_fraction) == 2  # 3 depths: the first is kept whole
    raw_last = store.recent[-1][0]
    kept = store.depths[3].depth
    assert np.all((kept == 0) | (kept == raw_last)) and (kept > 0).sum() <= (raw_last > 0).sum()
    stats = parts.stats()  # metrics.json's method_stats
    assert stats["depth_filtered_maps"] == 2 and stats["depth_predictions"] == store.predictions >= 3
    assert stats["depth_filtered_fraction_mean"] == pytest.approx(float(np.mean(store.filtered_fraction)))
    # what is stored is what is fused and de-fused: removal stays exact
    parts.deintegrator.deintegrate(rec, b0)
    assert rec.volume.voxels()[0].shape[0] == 0
    # and the filter's memory survives a save / load
    other = _parts(tmp_path, depth_filter_rel=0.1).new_reconstruction()
    other.load_state_dict(rec.state_dict())
    assert len(other.store.recent) == 2 and np.array_equal(other.store.recent[-1][0], raw_last)
    with pytest.raises(ConfigError, match="depth_filter_rel"):
        _parts(tmp_path, depth_filter_rel=1.5)
    with pytest.raises(ConfigError, match="method.depth_filter_views: expected an integer >= 1, got 'two'"):
        _parts(tmp_path, depth_filter_views="two")


def _config_reference() -> str:
    """docs/deepvideomvs.md's configuration tables, made from the dataclasses."""
    import json
    from dataclasses import MISSING, fields, is_dataclass

    from livepose.plugins.deepvideomvs.config import DeepVideoMVSConfig, DeepVideoMVSTrainConfig

    def default(f):
        value = f.default if f.default is not MISSING else f.default_factory()
        return "(below)" if is_dataclass(value) else f"`{json.dumps(value).replace(' ', '')}`"

    def bounds(f):
        m = f.metadata
        return " and ".join(f"{op} {m[k]:g}" for k, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
                            if m.get(k) is not None)

    def cell(text):  # a "|" inside a doc would end the table cell
        return text.replace("|", "\\|")

    tables = []
    for cls, prefix in ((DeepVideoMVSConfig, "method."), (DeepVideoMVSTrainConfig, "method.train.")):
        rows = ["| key | default | range | meaning |", "|---|---|---|---|"]
        rows += [f"| `{prefix}{f.name}` | {default(f)} | {bounds(f)} | {cell(f.metadata.get('doc', ''))} |" for f in fields(cls)]
        tables.append("\n".join(rows))
    return "\n\n".join(tables)


def test_docs_config_reference_matches_the_dataclass():
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "deepvideomvs.md").read_text()
    expected = _config_reference()
    assert expected in docs, "docs/deepvideomvs.md's configuration tables should read:\n\n" + expected


# ----------------------------------------------------------------------------- the device (issue 18: the GPU path)


def test_an_explicit_cpu_device_builds_the_network_on_the_cpu(tmp_path):
    parts = _parts(tmp_path, device="cpu")
    predictor = parts.new_reconstruction().store.predictor
    assert parts.info["device"] == "cpu" and predictor.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for p in predictor.net.parameters())


@pytest.mark.parametrize("override,message", [
    ("device=cuda", r"device=cuda: torch sees no CUDA GPU on this machine .*; use device=cpu"),
    ("method.device=cuda", r"method.device=cuda: torch sees no CUDA GPU on this machine .*; use method.device=cpu"),
    ("method.device=gpu", r"method.device: expected cpu, cuda or cuda:N, got 'gpu'"),
])
def test_cuda_on_a_machine_without_a_gpu_is_a_clear_error_naming_the_key(tmp_path, override, message):
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    if "cuda" in override and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    save_checkpoint(FusionNet(TINY), tmp_path / "tiny.pt", (64, 64))
    cfg = compose("run", ["method=deepvideomvs", f"method.weights={tmp_path / 'tiny.pt'}", "dataset.n_frames=20", override])
    with pytest.raises(ConfigError, match=message):
        run_online(cfg, tmp_path / "run")


def test_the_state_dict_of_a_reconstruction_holds_cpu_numpy_only(tmp_path):
    """A session saved where FusionNet runs on a GPU must load on a CPU: no tensor (on any device) in the state."""
    parts = _parts(tmp_path, device="cpu")
    rec = parts.new_reconstruction()
    parts.integrator.integrate(rec, _bundle(0, [0, 1, 2], [translation(0.12 * i) for i in range(3)]))
    state = rec.state_dict()
    assert state["recurrent"] is not None  # the LSTM state is in it, as numpy

    from livepose.core.device import nested_leaves as leaves

    found = list(leaves(state))
    assert not [x for x in found if isinstance(x, torch.Tensor)]
    assert any(isinstance(x, np.ndarray) for x in found)
    other = _parts(tmp_path, device="cpu").new_reconstruction()
    other.load_state_dict(state)
    p = other.store.predictor
    assert all(t.device == p.device for t in (*p.state, p.previous_depth, p.previous_pose))
    assert torch.equal(p.state[0], rec.store.predictor.state[0])


def test_every_tensor_the_method_makes_is_on_the_network_device(tmp_path):
    """The device audit, on the CPU: torch's default device set to ``meta`` while the method works.

    A tensor made without naming the network's device would be a meta tensor, and using it
    with the network's CPU tensors, or bringing it back to numpy, fails; so this fails for
    every place that would build a CPU tensor next to a network on a GPU. Covers F+ (with
    measurement frames and the splatted previous depth), recomputation on update, the
    multi-view filter, the plane-sweep baseline and a saved state loaded again.
    """
    parts = _parts(tmp_path, device="cpu", recompute_depth_on_update=True, depth_filter_rel=0.2)
    rec = parts.new_reconstruction()
    poses = [translation(0.12 * i) for i in range(4)]
    k = small_k(48, 64)
    frames = [plane_view(p, k, (48, 64), plane_z=1.5)[0] for p in poses]
    baseline = DepthPredictor(FusionNet(TINY), (64, 64), with_baseline=True)
    with torch.device("meta"):
        parts.integrator.integrate(rec, _bundle(0, [0, 1, 2, 3], poses))
        parts.deintegrator.deintegrate(rec, _bundle(0, [0, 1, 2, 3], poses))
        parts.integrator.integrate(rec, _bundle(0, [0, 1, 2, 3], [p @ translation(y=0.03) for p in poses]))
        other = parts.new_reconstruction()
        other.load_state_dict(rec.state_dict())
        predictions = [baseline.process(i, im, k, p)[1] for i, (im, p) in enumerate(zip(frames, poses))]
    assert rec.store.predictions == 3 + 3  # three new keyframes, each recomputed once
    assert all(np.isfinite(rec.store.depths[i].depth).all() for i in (1, 2, 3))
    assert other.store.predictor.state[0].device.type == "cpu"
    assert all(p.depth.dtype == np.float32 and p.baseline_depth.shape == (64, 64) for p in predictions[1:])
