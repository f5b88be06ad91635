"""The simulator's output pinned bit for bit: a refactor must not change a single estimate.

A fingerprint is a SHA-256 of the issuing indices, the frame indices, the poses (rounded
to 1e-7, so last-bit differences of another BLAS do not count; any change of behaviour
moves poses by far more) and the stream's meta. When the model changes on purpose, the
fingerprints are updated in the same commit, which says why.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from livepose.core.posestream.simulator import simulate_stream


def fingerprint(stream) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(stream.issued, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(stream.frame, dtype=np.int64).tobytes())
    poses = np.round(np.asarray(stream.poses, dtype=np.float64), 7) + 0.0  # + 0.0: -0 and 0 hash alike
    h.update(np.nan_to_num(poses, nan=1e300).tobytes())
    h.update(json.dumps(stream.meta, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


@pytest.fixture(scope="module")
def synthetic_gt():
    from livepose.core.datasets import open_dataset

    return open_dataset({"name": "synthetic"}).gt_poses


GOLDEN = {
    # (preset, seed): fingerprint on the default synthetic room (400 frames)
    ("scannet_like", 0): "d3a0c765856a80a2",
    ("scannet_like", 5): "86c9504c0354c5ab",
    ("mild", 0): "106b070be3276650",
    ("severe", 0): "e39430fd73ab5433",
}
GOLDEN_GAPS = "a25f4524fcc55ae4"  # scannet_like, seed 1, on the default room with frames 100-104 and 250 without ground truth


@pytest.mark.parametrize("preset,seed", sorted(GOLDEN))
def test_golden_streams(synthetic_gt, preset, seed):
    assert fingerprint(simulate_stream(synthetic_gt, preset, seed=seed)) == GOLDEN[(preset, seed)]


def test_golden_stream_with_frames_without_ground_truth(synthetic_gt):
    gt = synthetic_gt.copy()
    gt[100:105] = np.nan
    gt[250] = np.nan
    assert fingerprint(simulate_stream(gt, "scannet_like", seed=1)) == GOLDEN_GAPS
