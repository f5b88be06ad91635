"""NeuralRecon training data: the scheduler trace, update episodes, the live GT per step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError
from livepose.core.posestream.stream import PoseStream
from livepose.core.training.data import TrainFrame
from livepose.plugins.neuralrecon.geometry import fuse_tsdf_at
from livepose.plugins.neuralrecon.train import Call, _Scene, live_views, make_episodes, record_trace, run_episode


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


# ---------------------------------------------------------------- method.train.target: integrated | live

class _DepthPerFrame:
    """Frames of cameras looking along +z at a wall whose distance depends on the frame (1 m + 0.1 m x index)."""

    valid_indices = list(range(100))

    def frame(self, index: int) -> TrainFrame:
        k = np.array([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]])
        depth = np.full((8, 8), 1.0 + 0.1 * index, np.float32)
        return TrainFrame(np.zeros((8, 8, 3), np.uint8), depth, k, np.eye(4), index)


class _GridRecorder(_Recorder):
    """Records the finest level's target on a line of points along the optical axes (x 0..1.4 m, z 0.5..2.5 m)."""

    POINTS = np.stack(np.meshgrid(np.linspace(0.0, 1.4, 8), [0.0, 0.5], np.linspace(0.5, 2.5, 41),
                                  indexing="ij"), -1).reshape(-1, 3)

    def process_fragment(self, state, images, ks, poses, mode, gt=None, key=None):
        self.gts.append((mode, None if gt is None else gt(2, self.POINTS)))

        class R:
            loss = torch.tensor(1.0, requires_grad=True)

        return R()


def _stream(n: int, moves: dict | None = None, still: tuple = ()) -> PoseStream:
    """Frame f's estimate at t = f (0.2 m apart in x; frames in ``still`` at their predecessor's place); ``moves``
    {t: {frame: dy}}: at t, those frames are shifted by dy in y."""
    poses = _moving_poses(n)
    for f in still:
        poses[f] = poses[f - 1]
    issued, frame, est = list(range(n)), list(range(n)), list(poses)
    for t, shifted in (moves or {}).items():
        for f, dy in shifted.items():
            p = poses[f].copy()
            p[1, 3] += dy
            issued.append(t)
            frame.append(f)
            est.append(p)
    order = np.argsort(np.array(issued), kind="stable")
    return PoseStream(np.array(issued)[order], np.array(frame)[order], np.stack(est)[order])


def _targets(stream: PoseStream, n: int, episode=None) -> tuple[list, list, list]:
    """The trace, and the targets every step of ``episode(trace)`` (default: the trace itself) got, per target."""
    trace = record_trace(stream, n, {"bundle_size": 2, "update_threshold_m": 0.45})
    calls = trace if episode is None else episode(trace)
    out = []
    for target in ("integrated", "live"):
        rec = _GridRecorder()
        run_episode(rec, _Scene(_DepthPerFrame(), trace, stream=stream, n_frames=n), calls, 3.0, target=target)
        out.append([g for _, g in rec.gts])
    return trace, out[0], out[1]


def test_trace_calls_carry_the_time_step_the_scheduler_made_them_at():
    trace = record_trace(_stream_with_correction(), 8, {"bundle_size": 2, "update_threshold_m": 0.45})
    assert [(c.op, c.frames, c.t) for c in trace] == [
        ("integrate", (0, 1), 1), ("integrate", (2, 3), 3), ("integrate", (4, 5), 5),
        ("deintegrate", (0, 1), 6), ("integrate", (0, 1), 6), ("integrate", (6, 7), 7)]
    episode = make_episodes(trace)[0]
    assert [c.t for c in episode[1:]] == [1, 6, 6]  # the target's integration keeps its own time


def test_the_live_target_equals_the_integrated_one_with_static_poses_and_every_frame_a_keyframe():
    trace, integrated, live = _targets(_stream(8), 8)
    assert [c.t for c in trace] == [1, 3, 5, 7]  # each call holds every frame up to its t
    assert any(np.any(g < 1) for g in live)  # the target sees the walls
    for a, b in zip(integrated, live):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def test_a_frame_that_is_no_keyframe_is_in_the_live_target_only():
    stream = _stream(8, still=(2,))  # frame 2 does not move from frame 1: no keyframe
    trace, integrated, live = _targets(stream, 8)
    assert all(2 not in c.frames for c in trace)
    scene = _Scene(_DepthPerFrame(), trace, stream=stream, n_frames=8)
    assert live_views(scene, trace[1].t)[0] == list(range(trace[1].t + 1))
    np.testing.assert_allclose(integrated[0], live[0], atol=1e-6)  # before frame 2 arrives
    assert not np.allclose(integrated[1], live[1], atol=1e-3)  # frame 2's wall (1.2 m) is in the live one only


def test_after_a_correction_the_live_target_holds_every_frame_at_its_current_pose_the_integrated_one_does_not():
    stream = _stream(8, moves={4: {1: 0.3}, 6: {0: 0.5, 1: 0.5}})  # frame 1 moves at t 4 (under the threshold)
    # the update episode: context (2, 3), the stale (0, 1), G- on (0, 1), G+ on (0, 1) at its poses at t = 6
    trace, integrated, live = _targets(stream, 8, episode=lambda tr: make_episodes(tr)[0])
    episode = make_episodes(trace)[0]
    assert [(c.op, c.frames, c.t) for c in episode] == [
        ("integrate", (4, 5), 5), ("integrate", (0, 1), 1), ("deintegrate", (0, 1), 6), ("integrate", (0, 1), 6)]
    cache = _DepthPerFrame()

    def fused(frames, poses):
        return fuse_tsdf_at(_GridRecorder.POINTS, [cache.frame(i).depth for i in frames],
                            [cache.frame(i).intrinsics for i in frames], np.asarray(poses), 3.0 * 0.1, 3.0)

    now = stream.poses_at(6, 7)
    # G- and G+ (both at t 6): all frames 0..6 at their poses at t 6, the de-integrated bundle's included
    np.testing.assert_allclose(live[2], fused(range(7), now), atol=1e-6)
    np.testing.assert_allclose(live[3], live[2])
    # the integrated target after G-: only the context bundle; after G+: (4, 5) and (0, 1) at the corrected poses
    np.testing.assert_allclose(integrated[2], fused((4, 5), episode[0].poses), atol=1e-6)
    assert not np.allclose(integrated[2], live[2], atol=1e-3)
    # the context call at t 5: frame 1 moved at t 4, after its integration at t 1; the live target follows it
    np.testing.assert_allclose(live[0], fused(range(6), stream.poses_at(5, 6)), atol=1e-6)
    assert not np.allclose(fused(range(6), stream.poses_at(5, 6)), fused(range(6), stream.poses_at(3, 6)), atol=1e-3)


def test_a_live_stride_keeps_the_evaluations_frames_and_frame_t():
    stream = _stream(12, moves={10: {1: 0.5}})
    trace = record_trace(stream, 12, {"bundle_size": 2, "update_threshold_m": 0.45})
    every, strided = (_Scene(_DepthPerFrame(), trace, stream=stream, n_frames=12, live_stride=s) for s in (1, 4))
    assert live_views(every, 10)[0] == list(range(11))
    frames, poses = live_views(strided, 10)
    assert frames == [0, 4, 8, 10]
    np.testing.assert_array_equal(poses, stream.poses_at(10, 11)[[0, 4, 8, 10]])


def test_fuse_tsdf_at_culls_only_views_that_see_none_of_the_points():
    """The frustum cull skips work, never a contribution: the same values as fusing every view point by point."""
    rng = np.random.default_rng(0)
    cache = _DepthPerFrame()
    pts = rng.uniform([-3, -3, -1], [3, 3, 4], (400, 3))
    poses = np.repeat(np.eye(4)[None], 12, 0)
    poses[:, :3, 3] = rng.uniform(-2, 2, (12, 3))
    frames = [cache.frame(i) for i in range(12)]
    together = fuse_tsdf_at(pts, [f.depth for f in frames], [f.intrinsics for f in frames], poses, 0.3, 3.0)
    one_by_one = np.array([fuse_tsdf_at(p[None], [f.depth for f in frames], [f.intrinsics for f in frames], poses,
                                        0.3, 3.0)[0] for p in pts])
    np.testing.assert_array_equal(together, one_by_one)
    assert np.any(together < 1)


def test_a_bad_train_target_is_named_before_any_data_is_loaded():
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method

    cfg = compose("train", ["method=neuralrecon", "method.train.target=paper", "data.train_scenes=[{name:nowhere}]"])
    with pytest.raises(ConfigError, match=r"method.train.target: expected integrated \| live, got 'paper'"):
        train_method(get_method("neuralrecon"), cfg)
    cfg = compose("train", ["method=neuralrecon", "method.train.live_stride=0", "data.train_scenes=[{name:nowhere}]"])
    with pytest.raises(ConfigError, match="method.train.live_stride: expected an integer >= 1, got 0"):
        train_method(get_method("neuralrecon"), cfg)


def test_the_recipe_with_the_live_target_passes_the_core_check():
    from livepose.testing import check_recipe

    report = check_recipe("neuralrecon", [f"method.train.model={TINY}", "method.train.update_fraction=1.0",
                                          "method.train.target=live", "optim.bn_recalibration_batches=2"],
                          run_overrides=["method.threads=1"])
    assert len(report.passed) == 3, report.passed
