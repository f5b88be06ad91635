"""DeepVideoMVS's pair network (``method.network=pair``): structure, no state, weights kinds, training, Table 2 (e)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.nn.layers import count_parameters
from livepose.plugins.deepvideomvs.model import (PAIR_MODULE_FILES, SHARED_MODULES, FusionNet, FusionNetWidths, PairNet,
                                                 build_network)
from livepose.plugins.deepvideomvs.predictor import DepthPredictor
from livepose.plugins.deepvideomvs.weights import (DEFAULT_WEIGHTS, PAIR_WEIGHTS, load_checkpoint, load_official_weights,
                                                   load_shared_modules, official_state_dicts, save_checkpoint)
from tests.test_deepvideomvs import TINY, _parts, plane_view, small_k, translation


def test_the_pair_network_is_fusions_modules_without_the_lstm():
    torch.manual_seed(0)
    pair, fusion = PairNet(TINY), FusionNet(TINY)
    assert [n for n, _ in pair.named_children()] == list(SHARED_MODULES)
    for name in SHARED_MODULES:  # the same classes, the same parameter shapes
        assert type(getattr(pair, name)) is type(getattr(fusion, name))
        assert {k: v.shape for k, v in getattr(pair, name).state_dict().items()} == \
               {k: v.shape for k, v in getattr(fusion, name).state_dict().items()}
    assert not pair.recurrent and fusion.recurrent and (pair.network, fusion.network) == ("pair", "fusion")
    assert list(PAIR_MODULE_FILES) == ["0_feature_extractor", "1_feature_pyramid", "2_encoder", "3_decoder"]
    official = PairNet()  # the original's pairnet: 15.8 M parameters, the fusion net's 34.7 M less its ConvLSTM
    assert count_parameters(official) == 15_799_821 == count_parameters(FusionNet()) - 18_874_368
    assert build_network("pair", TINY).widths == TINY
    with pytest.raises(ValueError, match="fusion | pair"):
        build_network("lstm", TINY)


def test_pair_step_output_shapes_and_no_state():
    torch.manual_seed(0)
    net = PairNet(TINY).eval()
    h, w = 64, 96
    k = torch.as_tensor(small_k(h, w), dtype=torch.float32)[None]
    image = torch.randn(1, 3, h, w)
    with torch.no_grad():
        meas = net.features(torch.randn(1, 3, h, w))[0]
        extras: dict = {}
        depths, state = net.step(image, torch.eye(4)[None], k, [meas], [torch.as_tensor(translation(0.1), dtype=torch.float32)[None]],
                                 extras=extras)
    assert state is None
    assert [tuple(d.shape) for d in depths] == [(1, h // s, w // s) for s in (1, 2, 4, 8, 16)]
    assert extras["cost_volume"].shape == (1, TINY.n_planes, h // 2, w // 2)
    assert all(float(d.min()) >= TINY.min_depth - 1e-5 and float(d.max()) <= TINY.max_depth + 1e-3 for d in depths)


@pytest.mark.parametrize("network", ["fusion", "pair"])
def test_only_the_fusion_network_depends_on_the_keyframes_before(network):
    """Buffer of 2, one measurement frame: f2 is predicted from f1 in both streams; what came before differs."""
    torch.manual_seed(0)
    net = build_network(network, TINY)
    hw = (64, 64)
    k = small_k(*hw)

    def view(x, y=0.0, seed=0):
        pose = translation(x, y)
        return plane_view(pose, k, hw, plane_z=1.5, seed=seed)[0], pose

    f1, f2 = view(0.5), view(0.65)
    others = [view(0.0, 0.3, seed=3), view(0.15, 0.3, seed=4), view(0.3, 0.3, seed=5)]
    depths = []
    for stream in ([f1, f2], [*others, f1, f2]):
        predictor = DepthPredictor(net, hw, n_measurement_frames=1, buffer={"buffer_size": 2})
        for i, (image, pose) in enumerate(stream):
            decision, pred = predictor.process(i, image, k, pose)
        assert pred is not None and pred.measurement_indices == [len(stream) - 2]
        depths.append(pred.depth)
        assert (predictor.state is None) is (network == "pair")
    assert np.array_equal(depths[0], depths[1]) is (network == "pair")


def test_the_wrong_kind_of_weights_is_an_error_naming_the_field(tmp_path):
    save_checkpoint(FusionNet(TINY), tmp_path / "fusion.pt", (64, 64))
    save_checkpoint(PairNet(TINY), tmp_path / "pair.pt", (64, 64))
    assert load_checkpoint(tmp_path / "pair.pt", network="pair")[1]["network"] == "pair"
    with pytest.raises(DataFormatError, match=r"method.weights=.*fusion.pt holds a fusion network \(FusionNet weights, "
                                              r"meta.network=fusion\), but method.network=pair needs PairNet weights"):
        _parts(tmp_path, network="pair", weights=str(tmp_path / "fusion.pt"))
    with pytest.raises(DataFormatError, match="holds a pair network .* method.network=fusion needs FusionNet"):
        _parts(tmp_path, weights=str(tmp_path / "pair.pt"))
    # a file from before meta.network: told apart by its keys
    blob = torch.load(tmp_path / "fusion.pt", weights_only=True)
    del blob["meta"]["network"]
    torch.save(blob, tmp_path / "old.pt")
    assert load_checkpoint(tmp_path / "old.pt")[1]["network"] == "fusion"
    with pytest.raises(DataFormatError, match="holds a fusion network"):
        load_checkpoint(tmp_path / "old.pt", network="pair")
    blob["meta"]["network"] = "triple"
    torch.save(blob, tmp_path / "odd.pt")
    with pytest.raises(DataFormatError, match="meta.network='triple' is not a DeepVideoMVS network"):
        load_checkpoint(tmp_path / "odd.pt")


def test_official_pair_folder_loads_and_a_fusion_folder_is_named(tmp_path):
    torch.manual_seed(0)
    pair = PairNet(TINY)
    (tmp_path / "pair").mkdir()
    for name, state in official_state_dicts(pair).items():
        torch.save(state, tmp_path / "pair" / name)
    other = PairNet(TINY)
    load_official_weights(other, tmp_path / "pair")
    assert all(torch.equal(v, other.state_dict()[k]) for k, v in pair.state_dict().items())
    (tmp_path / "fusion").mkdir()
    for name, state in official_state_dicts(FusionNet(TINY)).items():
        torch.save(state, tmp_path / "fusion" / name)
    with pytest.raises(DataFormatError, match="missing official weight file.*3_decoder of the pair network "
                                              r"\(method.network=pair\); the folder holds the official files of the fusion"):
        load_official_weights(PairNet(TINY), tmp_path / "fusion")


def test_init_from_the_other_network_takes_the_shared_modules_only(tmp_path):
    torch.manual_seed(0)
    fusion = FusionNet(TINY)
    save_checkpoint(fusion, tmp_path / "fusion.pt", (64, 64))
    pair, taken = load_shared_modules(tmp_path / "fusion.pt", "pair")
    assert isinstance(pair, PairNet) and taken == list(SHARED_MODULES)
    for key, value in pair.state_dict().items():
        assert torch.equal(value, fusion.state_dict()[key])
    save_checkpoint(pair, tmp_path / "pair.pt", (64, 64))
    torch.manual_seed(1)
    back, taken = load_shared_modules(tmp_path / "pair.pt", "fusion")  # the original's order: fusion from pairnet
    assert isinstance(back, FusionNet) and "lstm_fusion" not in taken
    assert torch.equal(back.cost_volume_decoder.refine[0][0].weight, fusion.cost_volume_decoder.refine[0][0].weight)
    assert not torch.equal(back.lstm_fusion.lstm_cell.conv.weight, fusion.lstm_fusion.lstm_cell.conv.weight)
    same, taken = load_shared_modules(tmp_path / "fusion.pt", "fusion")
    assert "lstm_fusion" in taken and torch.equal(same.lstm_fusion.lstm_cell.conv.weight, fusion.lstm_fusion.lstm_cell.conv.weight)


@pytest.mark.parametrize("override,message", [
    ("method.network=lstm", "method.network: expected fusion | pair, got 'lstm'"),
    ("method.network=3", "method.network: expected fusion | pair, got '3'"),
])
def test_the_network_is_a_checked_choice(override, message):
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method

    spec = get_method("deepvideomvs")
    with pytest.raises(ConfigError, match=message):
        build_method(spec, compose("run", ["method=deepvideomvs", override]).method)
    with pytest.raises(ConfigError, match=message):
        train_method(spec, compose("train", ["method=deepvideomvs", override, "data.train_scenes=[{name:nowhere}]"]))


def test_the_shipped_pair_weights_are_a_pair_network():
    from livepose.core.config import compose
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method

    net, meta = load_checkpoint(PAIR_WEIGHTS, network="pair")
    assert isinstance(net, PairNet) and meta["network"] == "pair" and meta["method"] == "deepvideomvs"
    assert meta["widths"] == load_checkpoint(DEFAULT_WEIGHTS)[1]["widths"]  # the shipped fusion network's size
    assert meta["image_size"] == [128, 160] and meta["init_modules"] == list(SHARED_MODULES)
    raw = torch.load(PAIR_WEIGHTS, weights_only=True)
    assert not any(k.startswith("lstm_fusion.") for k in raw["state_dict"])
    parts = build_method(get_method("deepvideomvs"), compose("run", ["method=deepvideomvs", "method.network=pair"]).method)
    assert parts.info["network"] == "pair" and parts.info["weights"].endswith("pairnet_synthetic.pt")
    with pytest.raises(DataFormatError, match="fusionnet_synthetic.pt holds a fusion network"):
        build_method(get_method("deepvideomvs"), compose("run", ["method=deepvideomvs", "method.network=pair",
                                                                 f"method.weights={DEFAULT_WEIGHTS}"]).method)


def test_the_pair_recipe_passes_the_core_check():
    """Two pair-network steps on the core's tiny room, a resumed third, and a reconstruction with its final.pt."""
    from livepose.testing import check_recipe
    from tests.test_deepvideomvs_train import TINY_TRAIN

    report = check_recipe("deepvideomvs", [*TINY_TRAIN, "method.network=pair", "data.val_max_frames=8"],
                          run_overrides=["method.network=pair"])
    assert len(report.passed) == 3, report.passed


def test_pair_training_predicts_every_keyframe_from_the_others():
    from livepose.core.training.data import open_scenes, scene_configs
    from livepose.plugins.deepvideomvs.config import DeepVideoMVSTrainConfig
    from livepose.plugins.deepvideomvs.train import make_batch_source, pairnet_loss

    tcfg = DeepVideoMVSTrainConfig(image_size=[64, 64], batch_size=1, sequence_length=3, n_measurement_frames=2)
    scenes = open_scenes(scene_configs([{"name": "synthetic", "seed": 11, "n_frames": 40, "height": 48, "width": 64}]), (64, 64), 1, None)
    batch = next(make_batch_source(scenes, tcfg, recurrent=False)("train", np.random.default_rng(0)))
    assert batch["n_meas"] == [2, 2, 2]
    assert [sorted(m) for m in batch["measurements"][0]] == [[1, 2], [0, 2], [0, 1]]
    fusion_batch = next(make_batch_source(scenes, tcfg, recurrent=True)("train", np.random.default_rng(0)))
    assert fusion_batch["n_meas"] == [0, 1, 2]
    torch.manual_seed(0)
    loss, figures = pairnet_loss(PairNet(TINY), batch)
    assert loss.requires_grad and float(loss.detach()) > 0 and figures["l1_inv_full"] > 0


@pytest.mark.slow
def test_pair_network_conforms_and_its_deintegration_is_exact():
    from livepose.testing import check_method

    report = check_method("deepvideomvs", ["method.network=pair"], strategies=["deintegrate", "perfect_deintegrate"])
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed
    assert "deintegrate ends with perfect_deintegrate's mesh" in report.passed
