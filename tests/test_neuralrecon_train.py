"""NeuralRecon training data: the scheduler trace, update episodes, the live GT per step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError
from livepose.core.posestream.stream import PoseStream
from livepose.core.training.data import TrainFrame
from livepose.plugins.neuralrecon.train import Call, _Scene, make_episodes, record_trace, run_episode


def _moving_poses(n: int, step: float = 0.2) -> np.ndarray:
    p = np.repeat(np.eye(4)[None], n, 0)
    p[:, 0, 3] = np.arange(n) * step
    return p


def _stream_with_correction() -> PoseStream:
    """Frames 0..7, each its own estimate at t = frame; at t = 6 frames 0, 1 move by 0.5 m."""
    n = 8
    poses = _moving_poses(n)
    issued = list(range(n))
    frame = list(range(n))
    est = list(poses)
    for f in (0, 1):
        corrected = poses[f].copy()
        corrected[1, 3] += 0.5
        issued.append(6)
        frame.append(f)
        est.append(corrected)
    order = np.argsort(np.array(issued), kind="stable")
    return PoseStream(np.array(issued)[order], np.array(frame)[order], np.stack(est)[order])


def test_trace_records_new_deintegrate_and_reintegrate_calls():
    trace = record_trace(_stream_with_correction(), 8, {"bundle_size": 2, "update_threshold_m": 0.45})
    ops = [(c.op, c.frames) for c in trace]
    assert ops[:3] == [("integrate", (0, 1)), ("integrate", (2, 3)), ("integrate", (4, 5))]
    j = ops.index(("deintegrate", (0, 1)))
    assert ops[j + 1] == ("integrate", (0, 1))
    np.testing.assert_allclose(trace[j].poses, _moving_poses(2))  # the stale poses
    assert np.allclose(trace[j + 1].poses[:, 1, 3], 0.5)  # the corrected ones
    episodes = make_episodes(trace)
    assert len(episodes) == 1
    ep = episodes[0]
    assert [c.op for c in ep] == ["integrate", "integrate", "deintegrate", "integrate"]
    assert ep[0].frames != (0, 1) and ep[1].frames == (0, 1)
    np.testing.assert_allclose(ep[1].poses, trace[j].poses)  # integrated with what is later de-integrated


class _Cache:
    """Frames of a camera facing a wall 2 m ahead (depth 2 everywhere)."""

    def frame(self, index: int) -> TrainFrame:
        k = np.array([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]])
        pose = np.eye(4)
        return TrainFrame(np.zeros((8, 8, 3), np.uint8), np.full((8, 8), 2.0, np.float32), k, pose, index)


class _Recorder:
    """Stands in for the network: records the live GT it is given at every step."""

    class cfg:
        voxel_size = 0.1

    def __init__(self) -> None:
        self.gts = []
        self.keys = []

    def new_state(self):
        return None

    def process_fragment(self, state, images, ks, poses, mode, gt=None, key=None):
        pts = np.array([[0, 0, 1.95], [0, 0, 0.5]])
        self.gts.append((mode, None if gt is None else gt(2, pts)))
        self.keys.append(key)

        class R:
            loss = torch.tensor(float(len(self.gts)), requires_grad=True)

        return R()


def test_each_step_is_supervised_with_the_live_gt_of_that_moment():
    a, b = (0, 1), (2, 3)
    calls = [Call("integrate", a, _moving_poses(2, 0.0)), Call("integrate", b, _moving_poses(2, 0.0)),
             Call("deintegrate", a, _moving_poses(2, 0.0)), Call("deintegrate", b, _moving_poses(2, 0.0)),
             Call("integrate", a, _moving_poses(2, 0.0))]
    rec = _Recorder()
    loss, figures = run_episode(rec, _Scene(_Cache(), calls), calls, max_depth=3.0)
    modes = [m for m, _ in rec.gts]
    assert modes == ["integrate", "integrate", "deintegrate", "deintegrate", "integrate"]
    near_wall = [float(g[0]) for _, g in rec.gts]
    # 5 cm in front of the wall while any frame is integrated (trunc 0.3 m); unobserved (1) once all are removed
    assert near_wall == pytest.approx([0.05 / 0.3, 0.05 / 0.3, 0.05 / 0.3, 1.0, 0.05 / 0.3], rel=1e-5)
    assert set(figures) == {"loss_new", "loss_deint", "loss_reint"}
    assert figures["loss_reint"] == 5.0 and float(loss.detach()) == pytest.approx(3.0)


def test_episodes_key_their_calls_by_bundle_only_with_exact_site_removal():
    a, b = (0, 1), (2, 3)
    calls = [Call("integrate", a, _moving_poses(2, 0.0)), Call("integrate", b, _moving_poses(2, 0.0)),
             Call("deintegrate", b, _moving_poses(2, 0.0)), Call("integrate", b, _moving_poses(2, 0.1))]
    plain, keyed = _Recorder(), _Recorder()
    run_episode(plain, _Scene(_Cache(), calls), calls, max_depth=3.0)
    run_episode(keyed, _Scene(_Cache(), calls), calls, max_depth=3.0, n_context=1, exact_site_removal=True)
    assert plain.keys == [None] * 4
    assert keyed.keys == [frozenset(a), frozenset(b), frozenset(b), frozenset(b)]


def test_context_calls_build_the_scene_without_supervision():
    calls = [Call("integrate", (0, 1), _moving_poses(2, 0.0)), Call("integrate", (2, 3), _moving_poses(2, 0.0))]
    rec = _Recorder()
    loss, figures = run_episode(rec, _Scene(_Cache(), calls), calls, max_depth=3.0, n_context=1)
    assert [g is None for _, g in rec.gts] == [True, False]
    assert figures == {"loss_new": 2.0}


def test_chain_episodes_replay_earlier_updates_and_only_remove_what_they_hold():
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream import make_posestream
    from livepose.plugins.neuralrecon.train import make_chain_episodes

    dataset = open_dataset({"name": "synthetic", "n_frames": 400, "height": 60, "width": 80})
    # the severe stream: 7 updates in 400 frames (scannet_like updates 4 bundles there since
    # the simulator's corrections stopped re-touching the whole history, issue 23)
    stream = make_posestream({"name": "simulated", "preset": "severe", "seed": 0}, dataset)
    trace = record_trace(stream, 400)
    short = make_episodes(trace)
    chains = make_chain_episodes(trace, 8)
    assert len(chains) == len(short) > 5
    with_earlier_updates = 0
    for ep in chains:
        *context, deint, reint = ep
        assert deint.op == "deintegrate" and reint.op == "integrate" and deint.frames == reint.frames
        held: dict = {}
        for c in context:
            if c.op == "integrate":
                held[frozenset(c.frames)] = c.poses
            else:
                assert frozenset(c.frames) in held  # never removes a bundle the episode does not hold
                del held[frozenset(c.frames)]
        # the target is held with exactly the poses it is de-integrated with
        np.testing.assert_array_equal(held[frozenset(deint.frames)], deint.poses)
        with_earlier_updates += any(c.op == "deintegrate" for c in context)
    assert with_earlier_updates > len(chains) // 3  # G- meets states that went through G- before
    assert max(len(ep) for ep in chains) > max(len(ep) for ep in short)


def test_a_bad_chain_length_is_named_before_any_data_is_loaded():
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method

    cfg = compose("train", ["method=neuralrecon", "method.train.chain_calls=-1", "data.train_scenes=[{name:nowhere}]"])
    with pytest.raises(ConfigError, match="method.train.chain_calls: expected an integer >= 0, got -1"):
        train_method(get_method("neuralrecon"), cfg)


TINY = ("{image_height:32,image_width:32,n_vox:16,voxel_size:0.16,alpha:0.5,width:0.25,max_depth:3.0,"
        "z_placement:floor,floor_z:-0.2,train_num_sample:[64,256,1024]}")
#: two small 48x64 rooms: a training trace with 3 updates, in seconds
TINY_DATA = ["data.train_scenes=[{name:synthetic,seed:11,n_frames:120,height:48,width:64}]",
             "data.val_scenes=[{name:synthetic,seed:101,n_frames:120,height:48,width:64}]", "data.val_max_frames=40"]


def _train(out_dir, *overrides: str) -> dict:
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method

    cfg = compose("train", ["method=neuralrecon", f"method.train.model={TINY}", *TINY_DATA, "optim.progress=false",
                            "optim.checkpoint_every=0", f"out_dir={out_dir}", *overrides])
    return train_method(get_method("neuralrecon"), cfg)


def test_the_recipe_passes_the_core_check():
    from livepose.testing import check_recipe

    report = check_recipe("neuralrecon", [f"method.train.model={TINY}", "method.train.update_fraction=1.0",
                                          "optim.bn_recalibration_batches=2"],
                          run_overrides=["method.threads=1"])
    assert len(report.passed) == 3, report.passed


def test_two_trainings_into_two_folders_give_identical_weights(tmp_path):
    """Seeded before the network is built (the core's run_recipe): before the recipe, two runs differed."""
    from livepose.core.training import load_final_weights

    blobs = []
    for name in ("a", "b"):
        result = _train(tmp_path / name, "optim.steps=1", "optim.bn_recalibration_batches=2",
                        "method.train.update_fraction=1.0")
        assert result["steps"] == 1 and result["update_episodes"] > 0
        blobs.append(load_final_weights(tmp_path / name / "final.pt"))
    a, b = (blob["state_dict"] for blob in blobs)
    assert sorted(a) == sorted(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = _train(tmp_path / "c", "optim.steps=1", "optim.bn_recalibration_batches=2", "seed=1",
                   "method.train.update_fraction=1.0")
    c = load_final_weights(other["weights"])["state_dict"]
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the seed is what fixes them


def test_bad_init_weights_are_named(tmp_path):
    from livepose.core.errors import DataFormatError

    with pytest.raises(DataFormatError, match="nothing.pt: weights file not found"):  # before any data is loaded
        _train(tmp_path / "a", f"method.train.init={tmp_path / 'nothing.pt'}", "data.train_scenes=[{name:nowhere}]")
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"backbone2d.conv0.weight": torch.zeros(1)}, "meta": {}}, other)
    with pytest.raises(DataFormatError, match=r"other.pt \(method.train.init\): weights do not fit"):
        _train(tmp_path / "b", f"method.train.init={other}", "optim.steps=1")
    assert not (tmp_path / "b" / "final.pt").exists()


@pytest.mark.slow
def test_livepose_train_tiny_run_with_exact_site_removal_writes_loadable_weights(tmp_path):
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method
    from livepose.plugins.neuralrecon.method import load_model

    cfg = compose("train", [
        "method=neuralrecon", f"method.train.model={TINY}", "method.exact_site_removal=true",
        "method.train.update_fraction=1.0",
        "optim.steps=2", "optim.progress=false", "optim.checkpoint_every=0",
        "data.train_scenes=[{name:synthetic,seed:11,n_frames:120,height:48,width:64}]",
        "data.val_scenes=[{name:synthetic,seed:101,n_frames:120,height:48,width:64}]", "data.val_max_frames=120",
        f"out_dir={tmp_path / 'run'}", f"export={tmp_path / 'exported.pt'}",
    ])
    result = train_method(get_method("neuralrecon"), cfg)
    assert result["steps"] == 2 and np.isfinite(result["final_loss"]) and result["update_episodes"] > 0
    model = load_model(tmp_path / "exported.pt")
    assert model.cfg.n_vox == 16
    blob = torch.load(tmp_path / "exported.pt", weights_only=True)
    assert blob["meta"]["exact_site_removal"] is True and blob["meta"]["method"] == "neuralrecon"
    assert all(v.dtype == torch.float16 for v in blob["state_dict"].values() if v.is_floating_point())
    history = (tmp_path / "run" / "history.jsonl").read_text()
    assert '"bn_recalibration_batches": 24' in history  # the recipe's default: optim.bn_recalibration_batches=null
