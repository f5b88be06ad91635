"""``livepose train method=deepvideomvs`` end to end (tiny) and the shipped default weights."""

from __future__ import annotations

import json

import pytest

from livepose.core.config import compose


def test_registered_with_training_and_default_weights_build():
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method
    from livepose.plugins.deepvideomvs.train import FusionNetRecipe

    spec = get_method("deepvideomvs")
    assert isinstance(spec.recipe(), FusionNetRecipe) and spec.deintegration == "exact" and not spec.needs_depth
    parts = build_method(spec, compose("run", ["method=deepvideomvs"]).method)
    assert parts.info["integration"] == "linear (TSDF)"
    assert parts.info["weights"].endswith("fusionnet_synthetic.pt")
    assert parts.info["image_size"] == [128, 160]
    rec = parts.new_reconstruction()
    assert rec.memory_bytes() >= 0 and len(rec.extract_mesh().vertices) == 0


@pytest.mark.slow
def test_livepose_train_tiny_run_resumes_and_exports(tmp_path):
    from livepose.core.commands import train as train_cmd
    from livepose.plugins.deepvideomvs.weights import load_checkpoint

    scene = "{name:synthetic,seed:%d,n_frames:40,height:64,width:64}"
    args = [
        "method=deepvideomvs",
        "method.train.model={mnasnet_alpha:0.25,fpn_channels:4,hyper_channels:2,n_planes:8}",
        "method.train.image_size=[64,64]",
        "method.train.sequence_length=3",
        "method.train.cost_volume_loss=0.25",
        f"data.train_scenes=[{scene % 1}]",
        f"data.val_scenes=[{scene % 2}]",
        "data.val_max_frames=12",
        "optim.progress=false",
        f"out_dir={tmp_path / 'run'}",
        f"export={tmp_path / 'w.pt'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    assert train_cmd.main(args + ["optim.steps=2"]) == 0
    metrics = json.loads((tmp_path / "run" / "depth_metrics.json").read_text())
    (scene_metrics,) = metrics.values()
    assert set(scene_metrics) == {"fusionnet", "plane_sweep"}
    assert scene_metrics["fusionnet"]["frames"] >= 1
    net, meta = load_checkpoint(tmp_path / "w.pt")
    assert meta["steps"] == 2 and meta["image_size"] == [64, 64] and net.widths.hyper_channels == 2
    assert meta["method"] == "deepvideomvs" and meta["train"]["sequence_length"] == 3 and "depth_metrics" in meta
    import torch

    assert all(v.dtype == torch.float16 for v in torch.load(tmp_path / "w.pt", weights_only=True)["state_dict"].values()
               if v.is_floating_point())  # the export is float16, final.pt float32
    assert train_cmd.main(args + ["optim.steps=3"]) == 0  # resumes at step 2
    history = [json.loads(s) for s in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert [r["step"] for r in history if "loss" in r][-1] == 3
    assert all(r["cost_volume_ce"] > 0 for r in history if "loss" in r)
    assert load_checkpoint(tmp_path / "w.pt")[1]["steps"] == 3


def test_cost_volume_loss_rewards_the_true_plane_and_skips_invalid_pixels():
    import torch

    from livepose.plugins.deepvideomvs.model import FusionNet, FusionNetWidths
    from livepose.plugins.deepvideomvs.train import cost_volume_loss

    net = FusionNet(FusionNetWidths.from_mapping({"mnasnet_alpha": 0.25, "fpn_channels": 4, "hyper_channels": 2, "n_planes": 8}))
    planes = net.planes  # plane 0 = max_depth, uniform in inverse depth
    gt = torch.full((1, 4, 4), float(planes[5]))
    gt[0, 0, 0] = 0.0  # invalid pixel: not scored
    right = torch.zeros(1, 8, 2, 2)
    right[:, 5] = 10.0
    wrong = torch.zeros(1, 8, 2, 2)
    wrong[:, 1] = 10.0
    assert cost_volume_loss(right, gt, net) < 0.01 < 5.0 < cost_volume_loss(wrong, gt, net)
    # half way between planes 2 and 3 in inverse depth: two-hot, both neighbours count
    mid = 1.0 / (0.5 / float(planes[2]) + 0.5 / float(planes[3]))
    two = torch.zeros(1, 8, 2, 2)
    two[:, 2] = two[:, 3] = 10.0
    assert cost_volume_loss(two, torch.full((1, 4, 4), mid), net) == pytest.approx(float(torch.log(torch.tensor(2.0))), abs=1e-3)
    # gradient only through valid pixels: a depth-less image gives a zero loss with a graph
    cost = torch.zeros(1, 8, 2, 2, requires_grad=True)
    empty = cost_volume_loss(cost, torch.zeros(1, 4, 4), net)
    empty.backward()
    assert float(empty.detach()) == 0.0 and float(cost.grad.abs().sum()) == 0.0


TINY_TRAIN = ["method.train.model={mnasnet_alpha:0.25,fpn_channels:4,hyper_channels:2,n_planes:8}",
              "method.train.image_size=[64,64]", "method.train.sequence_length=3", "method.train.batch_size=1",
              "method.train.cost_volume_loss=0.25"]


def test_the_recipe_passes_the_core_check():
    """Two steps on the core's tiny room, a resumed third, and a reconstruction with the final.pt it wrote."""
    from livepose.testing import check_recipe

    report = check_recipe("deepvideomvs", [*TINY_TRAIN, "data.val_max_frames=8"])
    assert len(report.passed) == 3, report.passed


def test_two_trainings_with_one_seed_give_identical_weights(tmp_path):
    """The network is built after the core seeded torch: the same seed gives the same final.pt (it did not before)."""
    import torch

    from livepose.core.commands.train import train_method
    from livepose.core.plugins import get_method
    from livepose.core.training import load_final_weights

    spec = get_method("deepvideomvs")
    common = ["method=deepvideomvs", *TINY_TRAIN, "data.train_scenes=[{name:synthetic,seed:11,n_frames:30,height:48,width:64}]",
              "data.val_scenes=[]", "optim.steps=1", "optim.progress=false", "seed=5"]
    states = []
    for run in ("a", "b", "c"):
        seed = ["seed=6"] if run == "c" else []
        train_method(spec, compose("train", [*common, *seed, f"out_dir={tmp_path / run}"]))
        states.append(load_final_weights(tmp_path / run / "final.pt")["state_dict"])
    a, b, c = states
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)  # and the seed matters


@pytest.mark.slow
def test_shipped_weights_do_multi_view_stereo_and_beat_the_plane_sweep():
    """The shipped network must follow the true depth, not predict the training rooms' mean.

    The first shipped weights failed exactly this: their per-keyframe median depth varied
    by 0.03 m where the ground truth varied by 0.29 m.
    """
    import numpy as np
    import torch

    from livepose.core.datasets.synthetic import SyntheticDataset
    from livepose.core.training.metrics import depth_errors, mean_depth_errors
    from livepose.plugins.deepvideomvs.config import DeepVideoMVSConfig
    from livepose.plugins.deepvideomvs.method import load_network
    from livepose.plugins.deepvideomvs.predictor import DepthPredictor

    torch.set_num_threads(1)
    net, size, _ = load_network(DeepVideoMVSConfig())
    scene = SyntheticDataset(scene=0, seed=101, n_frames=90)  # held out: training used seeds 11-14
    predictor = DepthPredictor(net, size, 2, {"keyframe_pose_distance": 0.1}, with_baseline=True)
    gt_median, pred_median, ours, sweep = [], [], [], []
    for i in range(len(scene)):
        frame = scene.frame(i)
        _, pred = predictor.process(i, frame.image, frame.intrinsics, frame.gt_pose)
        if pred is None:
            continue
        gt = torch.nn.functional.interpolate(torch.from_numpy(frame.depth)[None, None], size=pred.depth.shape, mode="nearest")[0, 0].numpy()
        valid = gt > 0.5
        gt_median.append(np.median(gt[valid]))
        pred_median.append(np.median(pred.depth[valid]))
        ours.append(depth_errors(pred.depth, gt))
        sweep.append(depth_errors(pred.baseline_depth, gt))
    assert len(gt_median) >= 10
    assert np.corrcoef(gt_median, pred_median)[0, 1] > 0.5
    assert np.std(pred_median) > 0.25 * np.std(gt_median)
    assert mean_depth_errors(ours)["abs_rel"] < mean_depth_errors(sweep)["abs_rel"]


def test_the_loss_and_the_validation_make_their_tensors_on_the_network_device(tmp_path):
    """The training half of the device audit: loss (with backward) and validation under a ``meta`` default device.

    The batch is drawn before (the core moves it); a tensor the loss or the validation's
    online predictor made without naming the network's device would be a meta tensor and fail.
    """
    import numpy as np
    import torch

    from livepose.core.training import TrainContext
    from livepose.plugins.deepvideomvs.config import DeepVideoMVSConfig, DeepVideoMVSTrainConfig
    from livepose.plugins.deepvideomvs.train import FusionNetRecipe

    tcfg = DeepVideoMVSTrainConfig(model={"mnasnet_alpha": 0.25, "fpn_channels": 4, "hyper_channels": 2, "n_planes": 8},
                                   image_size=[64, 64], sequence_length=3, batch_size=1, cost_volume_loss=0.25)
    scene = {"name": "synthetic", "seed": 11, "n_frames": 30, "height": 48, "width": 64}
    recipe = FusionNetRecipe()
    torch.manual_seed(0)
    net = recipe.setup(TrainContext(None, DeepVideoMVSConfig(train=tcfg), tmp_path, 0, torch.device("cpu"),
                                    {"train_scenes": [scene], "val_scenes": [{**scene, "seed": 12}], "val_max_frames": 10}))
    batch = next(recipe.batches("train", np.random.default_rng(0)))
    with torch.device("meta"):
        loss, figures = recipe.loss(net.train(), batch)
        loss.backward()
        metrics = recipe.validate(net)
    assert loss.device.type == "cpu" and np.isfinite(float(loss.detach())) and np.isfinite(figures["cost_volume_ce"])
    assert all(p.grad is None or p.grad.device.type == "cpu" for p in net.parameters())
    assert metrics and all(np.isfinite(v) for v in metrics.values())
