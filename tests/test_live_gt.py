"""The live ground truth (paper Eq. 1): incremental de-/re-integration equals fusing from scratch."""

from __future__ import annotations

import numpy as np
import pytest

from eval_scene import SceneDataset
from livepose.core.evaluation.live_gt import LiveGroundTruth, selected_frames
from livepose.core.evaluation.metrics import mesh_metrics

CHECKPOINTS = (3, 5, 6, 8, 11)


def current_poses(base: np.ndarray, t: int) -> np.ndarray:
    """(t+1, 4, 4) estimates at time t: every third frame drifts with t (so it moves between
    checkpoints), frame 4 is lost for 5 <= t < 8 and comes back, the rest are exact."""
    out = base[: t + 1].copy()
    for i in range(t + 1):
        if i % 3 == 0:
            out[i, :3, 3] += np.array([0.02, -0.01, 0.015]) * (t // 2)
    if 5 <= t < 8:
        out[4] = np.nan
    return out


def _assert_same_volume(a, b):
    ia, ta, wa = a.voxels()
    ib, tb, wb = b.voxels()
    assert np.array_equal(ia, ib)
    assert np.allclose(ta, tb, atol=1e-5) and np.allclose(wa, wb, atol=1e-5)


def _assert_same_mesh(a, b):
    assert np.array_equal(a.faces, b.faces)
    assert np.allclose(a.vertices, b.vertices, atol=1e-5)


@pytest.mark.parametrize("stride", [1, 2])
def test_incremental_equals_from_scratch_at_every_checkpoint(stride):
    ds = SceneDataset(12)
    base = ds.gt_poses
    live = LiveGroundTruth(ds, stride=stride)
    scratch = LiveGroundTruth(ds, stride=stride)
    for t in CHECKPOINTS:
        poses = current_poses(base, t)
        live.update(t, poses)
        scratch.rebuild(t, poses)
        assert sorted(live.integrated) == sorted(scratch.integrated)
        _assert_same_volume(live.volume, scratch.volume)
        _assert_same_mesh(live.mesh(), scratch.mesh())
        assert len(live.mesh().faces) > 1000
    # the lost frame is out at t=5 and back at t=8 (stride 1 and 2 both select frame 4)
    assert 4 in live.integrated


def test_only_changed_frames_are_refused():
    ds = SceneDataset(12)
    base = ds.gt_poses
    live = LiveGroundTruth(ds, stride=1)
    live.update(3, current_poses(base, 3))
    assert live.last_update["n_new"] == 4 and live.last_update["n_moved"] == 0
    live.update(5, current_poses(base, 5))
    # t=5: frames 4, 5 are new but 4 is lost, so only 5; frames 0 and 3 drifted (t//2: 1 -> 2)
    assert (live.last_update["n_new"], live.last_update["n_moved"], live.last_update["n_lost"]) == (1, 2, 0)
    live.update(5, current_poses(base, 5))  # nothing changed: nothing is fused again
    assert (live.last_update["n_new"], live.last_update["n_moved"]) == (0, 0)
    reads = ds.reads
    live.update(6, current_poses(base, 6))  # frame 6 new; drifting frames 0, 3 come from the cache
    assert ds.reads == reads + 1


def test_ground_truth_follows_the_current_pose_estimates():
    ds = SceneDataset(6)
    base = ds.gt_poses
    a = LiveGroundTruth(ds, stride=1)
    a.update(5, base)
    shifted = base.copy()
    shifted[:, :3, 3] += (0.4, 0.0, 0.0)  # 10 voxels: the grid is unchanged by the shift
    b = LiveGroundTruth(ds, stride=1)
    b.update(5, shifted)
    moved = a.mesh().copy()
    moved.apply_translation((0.4, 0.0, 0.0))
    m = mesh_metrics(moved, b.mesh(), downsample=0)
    assert m["chamfer"] < 1e-3 and m["fscore"] == pytest.approx(1.0)
    assert mesh_metrics(a.mesh(), b.mesh())["fscore"] < 0.5  # and it did move


def test_state_dict_resume_continues_exactly():
    ds = SceneDataset(12)
    base = ds.gt_poses
    ref = LiveGroundTruth(ds, stride=1)
    first = LiveGroundTruth(ds, stride=1)
    for t in CHECKPOINTS[:2]:
        ref.update(t, current_poses(base, t))
        first.update(t, current_poses(base, t))
    resumed = LiveGroundTruth(ds, stride=1)
    resumed.load_state_dict(first.state_dict())
    for t in CHECKPOINTS[2:]:
        ref.update(t, current_poses(base, t))
        resumed.update(t, current_poses(base, t))
    _assert_same_volume(ref.volume, resumed.volume)
    _assert_same_mesh(ref.mesh(), resumed.mesh())


def test_selected_frames_and_empty_start():
    assert selected_frames(9, 4).tolist() == [0, 4, 8, 9]  # the checkpoint's own frame is always in
    assert selected_frames(8, 4).tolist() == [0, 4, 8]
    assert selected_frames(9, 4, n_frames=5).tolist() == [0, 4]
    assert selected_frames(0, 4).tolist() == [0]
    ds = SceneDataset(3)
    live = LiveGroundTruth(ds)
    live.update(2, np.full((3, 4, 4), np.nan))  # every pose lost: an empty volume and mesh
    assert len(live.mesh().vertices) == 0 and live.volume.n_blocks == 0


def test_a_dataset_without_depth_is_rejected():
    class NoDepth(SceneDataset):
        has_depth = False

    with pytest.raises(ValueError, match="needs depth"):
        LiveGroundTruth(NoDepth(3))


def test_state_dict_is_compact_and_restores_the_mesh_without_another_update():
    import pickle

    ds = SceneDataset(12)
    live = LiveGroundTruth(ds, stride=1)
    live.update(11, current_poses(ds.gt_poses, 11))
    state = live.state_dict()
    assert len(pickle.dumps(state)) < 20_000  # (frame, pose) pairs, not the volume
    back = LiveGroundTruth(ds, stride=1)
    back.load_state_dict(state)
    _assert_same_mesh(back.mesh(), live.mesh())


def test_offered_keyframe_depths_are_not_read_again_and_change_nothing(monkeypatch):
    """The run's keyframes give their decoded depth to the live GT: fewer reads, the same volume bit for bit."""
    ds = SceneDataset(12)
    reads: list[int] = []
    original = type(ds).depth if hasattr(type(ds), "depth") else None

    def counting_depth(self, index):
        reads.append(int(index))
        return original(self, index) if original is not None else (self.frame(index).depth, self.frame(index).intrinsics)

    monkeypatch.setattr(type(ds), "depth", counting_depth, raising=False)
    base = ds.gt_poses
    plain = LiveGroundTruth(ds, stride=2)
    plain.update(11, current_poses(base, 11))
    plain_reads = sorted(reads)
    reads.clear()
    shared = LiveGroundTruth(ds, stride=2)
    offered = [shared.offer(i, ds.frame(i).depth, ds.frame(i).intrinsics) for i in range(12)]
    assert offered == [i % 2 == 0 for i in range(12)]  # only frames on the stride grid are kept
    frame0 = ds.frame(0)
    assert not shared.offer(0, frame0.depth, frame0.intrinsics)  # already kept
    shared.update(11, current_poses(base, 11))
    assert plain_reads == [0, 2, 4, 6, 8, 10, 11] and reads == [11]  # frame t itself was not offered
    _assert_same_volume(plain.volume, shared.volume)
    other = LiveGroundTruth(ds, stride=1)
    frame = ds.frame(4)
    assert frame.depth.any() and other.offer(4, frame.depth, frame.intrinsics)
    frame.depth[:] = 0  # a method changing its frame's array cannot change the ground truth
    assert other.depth_and_intrinsics(4)[0].any()


def test_odd_pose_inputs_and_a_restored_state_independent_of_the_callers_arrays():
    """No pose yet is an empty target, a pose array of the wrong shape an error naming the
    shape; a loaded state keeps its own poses (the caller's array may be reused after)."""
    ds = SceneDataset(6)
    live = LiveGroundTruth(ds, stride=1)
    assert live.target_poses(3, []) == {}
    with pytest.raises(ValueError, match=r"expected \(n, 4, 4\).*\(4, 4\)"):
        live.target_poses(3, np.eye(4))
    live.update(5, current_poses(ds.gt_poses, 5))
    state = live.state_dict()
    back = LiveGroundTruth(ds, stride=1)
    back.load_state_dict(state)
    state["poses"][:] = np.nan  # the caller recycles its array
    _assert_same_mesh(back.mesh(), live.mesh())
    assert all(np.isfinite(p).all() for p in back.integrated.values())
