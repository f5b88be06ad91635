"""NeuralRecon plugin: network shapes, fragment geometry, G+/G- on the shared scene state."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Bundle, Frame
from livepose.plugins.neuralrecon.backbone import MnasMulti, normalise_image
from livepose.plugins.neuralrecon.geometry import back_project, fuse_tsdf_at, place_fragment_volume, view_frustum_corners
from livepose.plugins.neuralrecon.method import NeuralReconScene, build
from livepose.plugins.neuralrecon.model import NeuralRecon, NeuralReconConfig, level_loss
from livepose.plugins.neuralrecon.sparse_net import SPVCNN, ConvGRU, devoxelize
from livepose.core.nn.sparse import SparseTensor
from livepose.core.nn.sparse import encode as sparse_keys

SMALL = dict(image_width=64, image_height=64, n_vox=16, voxel_size=0.1, width=0.25, alpha=0.5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


K64 = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])


def _poses(n: int = 4, z: float = 0.0) -> np.ndarray:
    p = np.repeat(np.eye(4)[None], n, 0)
    p[:, 0, 3] = np.linspace(0, 0.3, n)
    p[:, 2, 3] = z
    return p


def _images(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(n)]


def test_backbone_gives_24_40_80_channels_at_strides_4_8_16():
    net = MnasMulti(1.0).eval()
    with torch.no_grad():
        out = net(normalise_image(torch.zeros(1, 64, 96, 3, dtype=torch.uint8)))
    assert [tuple(o.shape[1:]) for o in out] == [(24, 16, 24), (40, 8, 12), (80, 4, 6)]
    assert net.out_channels == [24, 40, 80]


@pytest.mark.parametrize("level,c_in,c_out", [(0, 81, 96), (1, 139, 48), (2, 75, 24)])
def test_spvcnn_channels_match_the_original(level, c_in, c_out):
    net = SPVCNN(c_in, level, 1.0).eval()
    coords = torch.unique(torch.randint(0, 6, (60, 3)), dim=0)
    with torch.no_grad():
        out = net(SparseTensor(coords, torch.randn(coords.shape[0], c_in)))
    assert out.shape == (coords.shape[0], c_out)


def test_devoxelize_interpolates_and_renormalises():
    coarse = SparseTensor(torch.tensor([[0, 0, 0], [4, 0, 0]]), torch.tensor([[0.0], [4.0]]), stride=4)
    pts = torch.tensor([[0, 0, 0], [2, 0, 0], [3, 0, 0], [2, 2, 2]])
    val = devoxelize(coarse, pts)[:, 0]
    # along x the missing y/z corners are renormalised away: linear in x
    torch.testing.assert_close(val, torch.tensor([0.0, 2.0, 3.0, 2.0]))


def test_gru_keeps_hidden_state_when_update_gate_closed():
    gru = ConvGRU(3, 2)
    with torch.no_grad():
        gru.convz.net.weight.zero_()
        gru.convz.point_transforms[0].weight.zero_()
        gru.convz.point_transforms[0].bias.fill_(-50.0)  # z = sigmoid(-50) ~ 0
    h = SparseTensor(torch.tensor([[0, 0, 0], [1, 0, 0]]), torch.randn(2, 3))
    out = gru(h, torch.randn(2, 2))
    torch.testing.assert_close(out, h.feats, atol=1e-6, rtol=0)


def test_fragment_volume_is_placed_like_the_original():
    poses = _poses(3)
    o = place_fragment_volume(K64, poses, (64, 64), 96, 0.04, max_depth=3.0, z_placement="floor", floor_z=-0.2)
    assert o[2] == -8  # floor(-0.2 / 0.04 / 8) * 8
    assert ((o[:2] + 48) % 8 == 0).all() and o.dtype == np.int64
    # the frustums' centre in x, y lies within 4 voxels (half the rounding step) of the volume's centre
    pts = np.concatenate([view_frustum_corners(K64, p, (64, 64), 3.0) for p in poses])
    mid = (pts.min(0) + pts.max(0)) / 2 / 0.04
    assert (np.abs(o[:2] + 48 - mid[:2]) <= 4).all()
    c = place_fragment_volume(K64, poses, (64, 64), 96, 0.04, 3.0, "centre")
    assert abs((c[2] + 48) * 0.04 - 1.5) <= 0.17  # frustum spans z 0..3 m
    with pytest.raises(ValueError, match="z_placement"):
        place_fragment_volume(K64, poses, (64, 64), 96, 0.04, 3.0, "up")


def test_back_project_means_views_and_normalises_depth():
    feats = torch.zeros(2, 1, 8, 8)
    feats[0, 0] = 1.0
    feats[1, 0] = 3.0
    k = torch.tensor([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]])
    proj = torch.cat([k, torch.zeros(3, 1)], 1)[None].repeat(2, 1, 1)  # identity poses
    pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0]])
    vol, count = back_project(pts, feats, proj)
    assert count.tolist() == [2, 2, 0]
    torch.testing.assert_close(vol[:, 0], torch.tensor([2.0, 2.0, 0.0]))
    # depths 1 and 2 -> mean 1.5, deviations -0.5, 0.5, L2 norm 0.707
    torch.testing.assert_close(vol[:, 1], torch.tensor([-0.5, 0.5, 0.0]) / (0.5 ** 0.5 + 1e-5))


def test_live_gt_fusion_of_a_wall():
    depth = np.full((8, 8), 2.0, dtype=np.float32)
    k = np.array([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]])
    pts = np.array([[0, 0, 1.0], [0, 0, 1.95], [0, 0, 2.05], [0, 0, 2.5], [5.0, 0, 1.0]])
    t = fuse_tsdf_at(pts, [depth], [k], np.eye(4)[None], trunc=0.1)
    np.testing.assert_allclose(t, [1.0, 0.5, -0.5, 1.0, 1.0], atol=1e-5)  # behind truncation / outside: unobserved


def test_loss_penalises_occupancy_even_without_positives():
    tsdf = torch.zeros(4, requires_grad=True)
    occ = torch.full((4,), 3.0, requires_grad=True)
    occ_l, tsdf_l = level_loss(tsdf, occ, torch.ones(4), 1.5)
    assert float(occ_l.detach()) > 2.9 and float(tsdf_l.detach()) == 0.0
    occ_l, tsdf_l = level_loss(tsdf, occ, torch.tensor([0.5, 1.0, 1.0, 1.0]), 1.5)
    assert float(tsdf_l.detach()) == pytest.approx(float(np.log(1.5)), rel=1e-5)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="n_vox"):
        NeuralReconConfig(n_vox=20)
    with pytest.raises(ConfigError, match="image_width"):
        NeuralReconConfig(image_width=100)
    with pytest.raises(ConfigError, match="unknown field"):
        NeuralReconConfig.from_mapping({"nvox": 8})


def _dense_model(seed: int) -> NeuralRecon:
    """Untrained, with the heads biased so every level refines everywhere and every TSDF is near."""
    torch.manual_seed(seed)
    model = NeuralRecon(NeuralReconConfig(**SMALL)).eval()
    with torch.no_grad():
        for head in model.neucon_net.occ_preds:
            head.bias.fill_(5.0)
        for head in model.neucon_net.tsdf_preds:
            head.weight.zero_()
            head.bias.fill_(0.3)
    return model


def test_fragment_pass_replaces_state_inside_the_volume_only():
    model = _dense_model(0)
    scene = NeuralReconScene(model)
    far = torch.tensor([[1000, 1000, 1000]])
    scene.state.hidden_coords[0] = far.clone()
    scene.state.hidden_feats[0] = torch.ones(1, model.channels[0])
    images, ks = model.prepare_views(_images(4), [K64] * 4)
    with torch.no_grad():
        res = model.process_fragment(scene.state, images, ks, _poses(4))
    assert [lv["n_sites"] for lv in res.levels] == [4 ** 3, 8 ** 3, 16 ** 3]
    for i, c in enumerate(model.channels):
        assert scene.state.hidden_feats[i].shape[1] == c
    # the far voxel is outside the FBV: kept as it was
    assert torch.equal(scene.state.hidden_coords[0][0], far[0])
    assert torch.equal(scene.state.hidden_feats[0][0], torch.ones(model.channels[0]))
    assert scene.state.tsdf_coords.shape[0] == 16 ** 3
    torch.testing.assert_close(scene.state.tsdf_values, torch.full((16 ** 3,), 0.3))
    # the fragment's own voxels are world indices inside its volume
    rel = scene.state.tsdf_coords - torch.from_numpy(res.origin)
    assert bool(((rel >= 0) & (rel < 16)).all())


@pytest.mark.parametrize("empty_fragment", ["keep", "clear"])
def test_a_fragment_where_nothing_survives_keeps_the_tsdf_like_the_original(empty_fragment):
    """The original returns before fuse_to_global when an occupancy test leaves nothing; "clear" wipes the FBV."""
    model = _dense_model(0)
    images, ks = model.prepare_views(_images(4), [K64] * 4)
    state = model.new_state()
    with torch.no_grad():
        model.process_fragment(state, images, ks, _poses(4))
        coords, values = state.tsdf_coords.clone(), state.tsdf_values.clone()
        assert coords.shape[0] == 16 ** 3
        for head in model.neucon_net.occ_preds:
            head.bias.fill_(-50.0)  # nothing survives the coarsest level
        res = model.process_fragment(state, images, ks, _poses(4), empty_fragment=empty_fragment)
        assert res.empty and len(res.levels) == 1
        if empty_fragment == "keep":
            assert torch.equal(state.tsdf_coords, coords) and torch.equal(state.tsdf_values, values)
        else:
            assert state.tsdf_coords.shape[0] == 0
        # a G- pass that leaves nothing always clears: the removed bundle's surface goes
        model.process_fragment(state, images, ks, _poses(4), mode="deintegrate", empty_fragment=empty_fragment)
        assert state.tsdf_coords.shape[0] == 0
    with pytest.raises(ValueError, match="empty_fragment"):
        model.process_fragment(state, images, ks, _poses(4), empty_fragment="wipe")
    with pytest.raises(ConfigError, match="method.empty_fragment"):
        build({"name": "neuralrecon", "untrained": True, "model": SMALL, "empty_fragment": "wipe"})


def test_deintegration_runs_g_minus_and_shares_the_scene_state():
    torch.manual_seed(1)
    model = NeuralRecon(NeuralReconConfig(**SMALL)).eval()
    calls = {"plus": 0, "minus": 0}
    for net in model.neucon_net.gru_fusion.fusion_nets:
        net.register_forward_hook(lambda *a: calls.__setitem__("plus", calls["plus"] + 1))
    for net in model.neucon_net.gru_fusion.defusion_nets:
        net.register_forward_hook(lambda *a: calls.__setitem__("minus", calls["minus"] + 1))
    with torch.no_grad():
        for head in model.neucon_net.occ_preds:
            head.bias.fill_(5.0)  # every level refines, so every level's GRU runs
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": False})
    parts.integrator.model = parts.deintegrator.model = model
    assert parts.info["integration"] == "non-linear (features)"
    scene = NeuralReconScene(model)
    frames = [Frame(i, img, K64) for i, img in enumerate(_images(4))]
    bundle = Bundle(0, frames, _poses(4))
    parts.integrator.integrate(scene, bundle)
    assert calls == {"plus": 3, "minus": 0}
    before = scene.state_dict()
    n_before = [c.shape[0] for c in before["hidden_coords"]]
    parts.deintegrator.deintegrate(scene, bundle)
    assert calls == {"plus": 3, "minus": 3}
    # G- rewrote the same hidden state (no second volume): same level count, changed values
    assert len(scene.state.hidden_feats) == 3
    assert scene.state.hidden_coords[0].shape[0] == n_before[0]
    assert not torch.allclose(scene.state.hidden_feats[0], before["hidden_feats"][0])
    # state round trip
    other = NeuralReconScene(model)
    other.load_state_dict(scene.state_dict())
    assert torch.equal(other.state.tsdf_coords, scene.state.tsdf_coords)
    assert other.memory_bytes() == scene.memory_bytes() > 0
    mesh = scene.extract_mesh()
    assert mesh.vertices.shape[1] == 3


def test_training_loss_backpropagates_into_g_minus():
    torch.manual_seed(2)
    model = NeuralRecon(NeuralReconConfig(**SMALL)).train()
    images, ks = model.prepare_views(_images(3), [K64] * 3)
    state = model.new_state()
    with torch.no_grad():
        model.process_fragment(state, images, ks, _poses(3))
    res = model.process_fragment(state, images, ks, _poses(3), mode="deintegrate",
                                 gt=lambda level, pts: np.ones(len(pts), dtype=np.float32))
    res.loss.backward()
    g_minus = model.neucon_net.gru_fusion.defusion_nets[0].convz.net.weight.grad
    g_plus = model.neucon_net.gru_fusion.fusion_nets[0].convz.net.weight.grad
    assert g_minus is not None and float(g_minus.abs().sum()) > 0
    assert g_plus is None


def test_registered_as_a_learned_trainable_method_with_shipped_weights():
    from livepose.core.plugins import get_method
    from livepose.plugins.neuralrecon.method import DEFAULT_WEIGHTS

    spec = get_method("neuralrecon")
    assert spec.deintegration == "learned" and spec.recipe is not None and spec.trainable and not spec.needs_depth
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 8 * 2**20
    parts = spec.build({"name": "neuralrecon", "weights": "default", "model": {"z_placement": None, "n_vox": None}})
    assert parts.info["integration"] == "non-linear (features)"
    assert parts.deintegrator is not None
    model = parts.integrator.model
    assert not model.training and model.cfg.image_width % 32 == 0
    assert model.cfg.z_placement == "floor"  # null overrides keep what the weights were trained with
    centred = spec.build({"name": "neuralrecon", "model": {"z_placement": "centre", "n_vox": 16}}).integrator.model
    assert centred.cfg.z_placement == "centre" and centred.cfg.n_vox == 16


def test_bad_weights_files_name_the_file(tmp_path):
    from livepose.core.errors import DataFormatError
    from livepose.plugins.neuralrecon.method import load_model

    with pytest.raises(DataFormatError, match="not found"):
        load_model(tmp_path / "none.pt")
    junk = tmp_path / "junk.pt"
    torch.save({"weights": 1}, junk)
    with pytest.raises(DataFormatError, match="junk.pt"):
        load_model(junk)
    wrong = tmp_path / "wrong.pt"
    torch.save({"state_dict": {"backbone2d.out1.weight": torch.zeros(1)}, "meta": {"model": SMALL}}, wrong)
    with pytest.raises(DataFormatError, match="do not fit"):
        load_model(wrong)


def _site_sets(state) -> list[set]:
    return [set(map(tuple, c.tolist())) for c in state.hidden_coords]


def test_exact_site_removal_leaves_the_sites_of_the_remaining_bundles():
    model = _dense_model(3)
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": True})
    assert parts.info["exact_site_removal"] is True
    parts.integrator.model = parts.deintegrator.model = model
    frames = [Frame(i, img, K64) for i, img in enumerate(_images(8))]
    a = Bundle(0, frames[:4], _poses(4))
    b_poses = _poses(4)
    b_poses[:, 0, 3] += 0.8  # half a volume along x: B shares sites with A and has its own
    b = Bundle(1, frames[4:], b_poses)
    only_a = NeuralReconScene(model)
    parts.integrator.integrate(only_a, a)
    scene = NeuralReconScene(model)
    parts.integrator.integrate(scene, a)
    parts.integrator.integrate(scene, b)
    sites_ab = _site_sets(scene.state)
    assert all(len(ab) > len(x) for ab, x in zip(sites_ab, _site_sets(only_a.state)))
    # counts: sites of A's volume only count 1, shared ones 2
    assert {int(c) for c in scene.state.site_counts[0].unique()} == {1, 2}
    parts.deintegrator.deintegrate(scene, b)
    # the site set is exactly A's, at every level; G- rewrote the shared sites' features
    assert _site_sets(scene.state) == _site_sets(only_a.state)
    assert parts.stats() == {"sites_deleted_per_level": [len(ab) - len(x) for ab, x in zip(sites_ab, _site_sets(only_a.state))],
                             "empty_fragments_integrate": 0, "empty_fragments_deintegrate": 0}
    assert set(map(tuple, scene.state.tsdf_coords.tolist())) == set(map(tuple, only_a.state.tsdf_coords.tolist()))
    assert [int(c.max()) for c in scene.state.site_counts] == [1, 1, 1]
    assert list(scene.state.bundle_sites) == [0]
    order = lambda st: torch.argsort(sparse_keys(st.hidden_coords[0]))  # noqa: E731 - same sites, same order
    assert not torch.allclose(scene.state.hidden_feats[0][order(scene.state)], only_a.state.hidden_feats[0][order(only_a.state)])
    # re-integration records again; a saved state keeps the bookkeeping
    parts.integrator.integrate(scene, b)
    other = NeuralReconScene(model)
    other.load_state_dict(scene.state_dict())
    parts.deintegrator.deintegrate(other, b)
    assert _site_sets(other.state) == _site_sets(only_a.state)


def test_without_site_removal_the_removed_bundle_keeps_its_sites():
    model = _dense_model(3)
    from livepose.core.config import compose

    assert compose("run", ["method=neuralrecon"]).method.exact_site_removal is False  # the default: G- alone
    assert build({"name": "neuralrecon", "untrained": True, "model": SMALL}).info["exact_site_removal"] is False
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": False})
    assert parts.info["exact_site_removal"] is False
    parts.integrator.model = parts.deintegrator.model = model
    frames = [Frame(i, img, K64) for i, img in enumerate(_images(8))]
    b_poses = _poses(4)
    b_poses[:, 0, 3] += 0.8
    scene = NeuralReconScene(model)
    parts.integrator.integrate(scene, Bundle(0, frames[:4], _poses(4)))
    sites_a = _site_sets(scene.state)
    b = Bundle(1, frames[4:], b_poses)
    parts.integrator.integrate(scene, b)
    sites_ab = _site_sets(scene.state)
    parts.deintegrator.deintegrate(scene, b)
    assert _site_sets(scene.state) == sites_ab != sites_a
    assert not scene.state.tracked and not scene.state.bundle_sites


def test_old_scene_states_load_untracked_and_bad_counts_are_named():
    model = _dense_model(4)
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": True})
    parts.integrator.model = parts.deintegrator.model = model
    frames = [Frame(i, img, K64) for i, img in enumerate(_images(4))]
    bundle = Bundle(0, frames, _poses(4))
    scene = NeuralReconScene(model)
    parts.integrator.integrate(scene, bundle)
    state = scene.state_dict()
    old = {k: state[k] for k in ("hidden_coords", "hidden_feats", "tsdf_coords", "tsdf_values")}
    loaded = NeuralReconScene(model)
    loaded.load_state_dict(old)
    assert not loaded.state.tracked
    n = [c.shape[0] for c in loaded.state.hidden_coords]
    parts.deintegrator.deintegrate(loaded, bundle)  # no record: G- only, nothing deleted
    assert [c.shape[0] for c in loaded.state.hidden_coords] == n
    bad = dict(state, site_counts=[c[:-1] for c in state["site_counts"]])
    with pytest.raises(DataFormatError, match="site_counts"):
        NeuralReconScene(model).load_state_dict(bad)
    with pytest.raises(ConfigError, match="method.exact_site_removal"):
        build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": "yes"})


# ----------------------------------------------------------------------------- typed config, recipe

def _method_node(overrides: list[str], kind: str = "run"):
    from livepose.core.config import compose
    from livepose.core.method_config import method_config
    from livepose.core.plugins import get_method

    return method_config(get_method("neuralrecon"), compose(kind, ["method=neuralrecon", *overrides]).method)


def test_the_typed_config_has_no_yaml_and_its_defaults_are_the_old_yamls():
    from livepose.core.method_keys import method_yaml
    from livepose.plugins.neuralrecon.config import NeuralReconMethodConfig

    assert method_yaml("neuralrecon") is None  # method/neuralrecon comes from the ConfigStore
    cfg = _method_node([])
    assert isinstance(cfg, NeuralReconMethodConfig)
    assert (cfg.weights, cfg.untrained, cfg.threads, cfg.exact_site_removal, cfg.empty_fragment) == (
        "default", False, None, False, "keep")
    assert cfg.model.given() == {}  # every inference override null: as trained
    t = cfg.train
    assert t.posestream == {"name": "simulated", "preset": "scannet_like", "seed": 0}
    assert (t.filter, t.update_fraction, t.chain_calls, t.init) == (None, 0.7, 0, None)
    assert t.model.given() == dict(image_height=96, image_width=128, n_vox=32, voxel_size=0.08, alpha=0.5, width=0.5,
                                   max_depth=3.0, z_placement="floor", floor_z=-0.2, train_num_sample=[256, 1024, 4096])


@pytest.mark.parametrize("override, message", [
    ("method.exact_site_removl=true", "method.exact_site_removl"),  # misspelt: Hydra refuses it, naming it
    ("method.model.n_voxx=32", "method.model.n_voxx"),
    ("method.train.chain_call=2", "method.train.chain_call"),
    ("method.train.model.widht=0.5", "method.train.model.widht"),
    ("method.threads=abc", "method.threads"),  # wrong type
    ("method.exact_site_removal=abc", "method.exact_site_removal"),
    ("method.train.update_fraction=many", "method.train.update_fraction"),
])
def test_misspelt_keys_and_wrong_types_fail_at_composition_naming_the_key(override, message):
    from livepose.core.config import compose

    for kind in ("run", "train"):
        with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
            compose(kind, ["method=neuralrecon", override])


@pytest.mark.parametrize("override, message", [
    ("+method.exact_site_removl=true", "method=neuralrecon: unknown key exact_site_removl; valid keys: device, empty_fragment"),
    ("+method.model.n_voxx=32", "method.model: unknown key n_voxx; valid keys: alpha"),
    ("+method.train.chain_call=2", "method.train: unknown key chain_call; valid keys: chain_calls"),
    ("method.train.chain_calls=-1", "method.train.chain_calls: expected an integer >= 0, got -1"),
    ("method.train.update_fraction=1.5", "method.train.update_fraction: expected a finite number >= 0 and <= 1"),
    ("method.threads=0", "method.threads: expected an integer >= 1"),
    ("method.model.n_vox=20", "method.model.n_vox: expected an integer multiple of 8"),
    ("method.train.model.image_width=100", "method.train.model.image_width: expected an integer multiple of 32"),
    ("method.model.thresholds=[0,0]", "method.model.thresholds: expected 3 values"),
    ("method.model.z_placement=up", "method.model.z_placement: expected floor | centre, got 'up'"),
    ("method.empty_fragment=wipe", "method.empty_fragment: expected keep | clear, got 'wipe'"),
])
def test_added_unknown_keys_and_out_of_range_values_are_refused_naming_the_key(override, message):
    for kind in ("run", "train"):
        with pytest.raises(ConfigError, match=re.escape(message)):
            _method_node([override], kind)


def test_a_built_config_takes_the_same_overrides_as_before():
    parts = build(_method_node(["method.untrained=true", "method.model.n_vox=16", "method.model.z_placement=floor",
                                *(f"+method.model.{k}={v}" for k, v in SMALL.items() if k != "n_vox")]))
    cfg = parts.integrator.model.cfg
    assert (cfg.n_vox, cfg.z_placement, cfg.image_width, cfg.width) == (16, "floor", 64, 0.25)
    assert parts.info["weights"] == "untrained"


def test_the_named_weights_are_the_shipped_files_of_their_training_target():
    """default = fine-tuned with the live target (its meta says so); integrated = the previous default; static."""
    from livepose.plugins.neuralrecon.config import NeuralReconMethodConfig
    from livepose.plugins.neuralrecon.method import DEFAULT_WEIGHTS, INTEGRATED_WEIGHTS, STATIC_WEIGHTS, weights_path

    named = {w: weights_path(NeuralReconMethodConfig(weights=w)) for w in ("default", "integrated", "static")}
    assert named == {"default": DEFAULT_WEIGHTS, "integrated": INTEGRATED_WEIGHTS, "static": STATIC_WEIGHTS}
    assert weights_path(NeuralReconMethodConfig(weights=None)) == DEFAULT_WEIGHTS
    meta = {w: torch.load(p, weights_only=True)["meta"] for w, p in named.items()}
    assert meta["default"]["train_target"] == "live" and meta["default"]["live_stride"] == 4
    assert "train_target" not in meta["integrated"]  # trained before the option, with today's target=integrated
    blobs = {w: torch.load(p, weights_only=True)["state_dict"] for w, p in named.items()}
    assert not torch.equal(blobs["default"]["backbone2d.conv0.0.weight"], blobs["integrated"]["backbone2d.conv0.0.weight"])


@pytest.mark.parametrize("weights, fscore", [("default", 0.242), ("integrated", 0.289)])
def test_the_shipped_weights_load_and_score_on_a_synthetic_room(tmp_path, weights, fscore):
    """The shipped checkpoints through the typed config, scored by the runner: 36 frames of the default room
    at 160x120 (two bundles) give F = 0.242 with the default (live-target) weights and 0.289 with the previous
    default, ``weights=integrated`` (measured 2026-12-23; 0.289 also before the typed config), where untrained
    weights predict no surface at all (F = 0)."""
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    base = ["method=neuralrecon", "method.threads=1", "threads=1", "dataset.n_frames=120", "dataset.height=120",
            "dataset.width=160", "max_frames=36", "eval.stride=4", "save_meshes=false", "warmup=false",
            f"method.weights={weights}"]
    metrics = run_online(compose("run", base), tmp_path / "shipped")
    assert metrics["fscore"] == pytest.approx(fscore, abs=0.03), metrics["fscore"]


def config_reference_table() -> str:
    """The markdown table of every ``method.*`` key of NeuralReconMethodConfig (docs/neuralrecon.md holds it)."""
    import typing
    from dataclasses import MISSING, fields, is_dataclass

    from livepose.plugins.neuralrecon.config import NeuralReconMethodConfig

    def text(v) -> str:
        if v is None or isinstance(v, bool):
            return {None: "null", True: "true", False: "false"}[v]
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k}: {text(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list):
            return "[" + ", ".join(text(x) for x in v) + "]"
        return str(v)

    def rows(cls, prefix):
        for f in fields(cls):
            default = f.default if f.default is not MISSING else f.default_factory()
            if is_dataclass(default):
                yield from rows(type(default), f"{prefix}{f.name}.")
                continue
            m = f.metadata
            bounds = ", ".join(f"{op} {m[k]:g}" for k, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
                               if m.get(k) is not None)
            doc = m.get("doc", "").replace("|", "\\|") + (f" ({bounds})" if bounds else "")
            yield f"| `{prefix}{f.name}` | `{text(default)}` | {doc} |"

    return "\n".join(["| key | default | meaning |", "|---|---|---|", *rows(NeuralReconMethodConfig, "method.")])


def test_the_docs_config_reference_is_the_dataclass():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "neuralrecon.md").read_text()
    table = config_reference_table()
    assert table in doc, "docs/neuralrecon.md: paste tests/test_neuralrecon.py::config_reference_table()\n" + table
