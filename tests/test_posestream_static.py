"""posestream=static: ground truth, each frame issued at its own index, no updates."""

from __future__ import annotations

import numpy as np

from livepose.core.posestream import make_posestream, posestream_specs


class _FakeDataset:
    def __init__(self, n: int):
        self.gt_poses = np.tile(np.eye(4), (n, 1, 1))
        self.gt_poses[:, 0, 3] = np.arange(n)
        self.gt_poses[2] = np.nan

    def __len__(self):
        return len(self.gt_poses)


def test_static_stream_is_ground_truth():
    ds = _FakeDataset(5)
    s = make_posestream({"name": "static"}, ds)
    assert len(s) == 5
    np.testing.assert_array_equal(s.issued, np.arange(5))
    np.testing.assert_array_equal(s.frame, np.arange(5))
    events = list(s.events())
    assert [t for t, _ in events] == [0, 1, 2, 3, 4]
    assert all(list(est) == [t] for t, est in events)
    now = s.poses_at(4)
    np.testing.assert_array_equal(now[[0, 1, 3, 4]], ds.gt_poses[[0, 1, 3, 4]])
    assert not np.isfinite(now[2]).any()  # no ground truth: issued as lost
    assert "static" in {p.name for p in posestream_specs()}
