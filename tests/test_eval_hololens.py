"""The evaluator on the real hololens sample (../shared): a prediction fused from the same
depth scores perfectly after trimming, a drifted one does not."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.datasets import open_dataset
from livepose.core.evaluation import OnlineEvaluator
from livepose.core.tsdf import TSDFVolume

pytestmark = pytest.mark.shared


def test_hololens_prediction_from_gt_depth_scores_perfectly(hololens_dir):
    ds = open_dataset({"name": "dvmvs", "root": str(hololens_dir), "scene": "hololens-000", "height": None, "width": None, "depth_scale": 1000.0})
    n = 13
    poses = ds.gt_poses[:n]
    ev = OnlineEvaluator({"stride": 4}, ds)
    # the "method": the same 4 cm fusion of the same frames (0, 4, 8, 12) as the live GT
    pred = TSDFVolume(voxel_size=0.04, trunc_voxels=3, max_depth=3.0)
    for i in ev.frames_at(n - 1):
        f = ds.frame(int(i))
        pred.integrate(f.depth, f.intrinsics, poses[i])
    row = ev.checkpoint(n - 1, pred.extract_mesh(), poses)
    assert row["n_views"] == 4 and row["n_gt_points"] > 2000
    # trimmed: rendered at 1/4 resolution and fused again, close to but not the GT mesh
    assert row["fscore"] > 0.93 and row["chamfer"] < 0.02
    exact = OnlineEvaluator({"stride": 4, "trim": False}, ds).checkpoint(n - 1, pred.extract_mesh(), poses)
    assert exact["fscore"] == 1.0 and exact["chamfer"] == 0.0
    # the same prediction while the SLAM poses at t say the camera was 15 cm elsewhere
    moved = poses.copy()
    moved[:, :3, 3] += (0.15, 0.0, 0.0)
    bad = OnlineEvaluator({"stride": 4}, ds).checkpoint(n - 1, pred.extract_mesh(), moved)
    assert bad["fscore"] < 0.5 * row["fscore"]
    assert np.isfinite([bad[k] for k in ("acc", "comp", "chamfer")]).all()


@pytest.mark.parametrize("size", [(None, None), (180, 270)])
def test_depth_reader_matches_frame_without_rgb(hololens_dir, size):
    """Dataset.depth (the live GT's reader, no RGB decoding) gives frame()'s depth and intrinsics."""
    ds = open_dataset({"name": "dvmvs", "root": str(hololens_dir), "scene": "hololens-000", "height": size[0], "width": size[1], "depth_scale": 1000.0})
    for i in (0, 7, len(ds) - 1):
        depth, K = ds.depth(i)
        f = ds.frame(i)
        assert depth.dtype == f.depth.dtype and depth.shape == f.depth.shape
        np.testing.assert_array_equal(depth, f.depth)
        np.testing.assert_array_equal(K, f.intrinsics)
