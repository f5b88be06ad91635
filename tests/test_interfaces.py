import numpy as np
import pytest

from livepose.core.interfaces import Bundle, Frame, check_pose, check_poses


def _frame(i=0):
    return Frame(index=i, image=np.zeros((4, 5, 3), np.uint8), intrinsics=np.eye(3))


def test_check_pose_rejects_wrong_shape_and_nonfinite():
    with pytest.raises(ValueError, match=r"shape \(3, 4\)"):
        check_pose(np.eye(4)[:3])
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        check_pose(bad)
    assert check_pose(np.eye(4)).dtype == np.float64


def test_bundle_validates_poses():
    with pytest.raises(ValueError, match="expected 2 poses"):
        Bundle(0, [_frame(0), _frame(1)], np.eye(4)[None])
    nan = np.stack([np.eye(4), np.full((4, 4), np.nan)])
    with pytest.raises(ValueError, match=r"positions \[1\]"):
        Bundle(0, [_frame(0), _frame(1)], nan)
    b = Bundle(3, [_frame(5)], np.eye(4)[None])
    assert b.frame_indices == [5] and len(b) == 1
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        check_poses(np.eye(4))
