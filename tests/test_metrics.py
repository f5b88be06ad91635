"""Mesh metrics on hand-made point sets whose answers are worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from livepose.core.evaluation.metrics import EMPTY_DISTANCE_M, METRIC_KEYS, mesh_metrics, voxel_downsample


def _pts(*rows):
    return np.array(rows, dtype=np.float64)


def test_each_metric_on_a_two_point_pair():
    # pred (0,0,0),(1,0,0); gt 3 cm above the first, 10 cm above the second:
    # every nearest neighbour is the point straight above / below.
    pred = _pts((0, 0, 0), (1, 0, 0))
    gt = _pts((0, 0, 0.03), (1, 0, 0.10))
    m = mesh_metrics(pred, gt, threshold=0.05, downsample=0)
    assert m["acc"] == pytest.approx(0.065)
    assert m["comp"] == pytest.approx(0.065)
    assert m["chamfer"] == pytest.approx(0.065)
    assert m["prec"] == pytest.approx(0.5)
    assert m["recall"] == pytest.approx(0.5)
    assert m["fscore"] == pytest.approx(0.5)


def test_asymmetric_sets_separate_acc_from_comp_and_prec_from_recall():
    # one predicted point on the first of two GT points 1 m apart
    pred = _pts((0, 0, 0))
    gt = _pts((0, 0, 0), (0, 0, 1))
    m = mesh_metrics(pred, gt, threshold=0.05, downsample=0)
    assert m["acc"] == pytest.approx(0.0)
    assert m["comp"] == pytest.approx(0.5)
    assert m["chamfer"] == pytest.approx(0.25)
    assert m["prec"] == pytest.approx(1.0)
    assert m["recall"] == pytest.approx(0.5)
    assert m["fscore"] == pytest.approx(2 * 1.0 * 0.5 / 1.5)
    # swapping the roles swaps acc/comp and prec/recall
    s = mesh_metrics(gt, pred, threshold=0.05, downsample=0)
    assert (s["acc"], s["comp"], s["prec"], s["recall"]) == pytest.approx((0.5, 0.0, 0.5, 1.0))


def test_threshold_is_strict_and_configurable():
    pred = _pts((0, 0, 0), (5, 0, 0))
    gt = _pts((0, 0, 0.04), (5, 0, 0.08))
    assert mesh_metrics(pred, gt, threshold=0.05, downsample=0)["prec"] == pytest.approx(0.5)
    assert mesh_metrics(pred, gt, threshold=0.1, downsample=0)["prec"] == pytest.approx(1.0)
    assert mesh_metrics(pred, gt, threshold=0.04, downsample=0)["prec"] == pytest.approx(0.0)  # d < t, strictly


def test_downsampling_removes_the_weight_of_duplicated_points():
    # 99 copies of a correct point and one point 1 m off: without downsampling the
    # copies dominate; at 2 cm they collapse to one point, so prec = 1/2.
    pred = np.vstack([np.zeros((99, 3)), _pts((1, 0, 0))])
    gt = _pts((0, 0, 0))
    assert mesh_metrics(pred, gt, downsample=0)["prec"] == pytest.approx(0.99)
    assert mesh_metrics(pred, gt, downsample=0.02)["prec"] == pytest.approx(0.5)
    assert mesh_metrics(pred, gt, downsample=0.02, with_counts=True)["n_pred_points"] == 2


def test_voxel_downsample_takes_the_centroid_per_voxel():
    # origin = min - 0.5 voxel = -0.05 with 0.1 m voxels: x in [-0.05, 0.05) is voxel 0
    pts = _pts((0, 0, 0), (0.04, 0, 0), (0.2, 0, 0), (0.22, 0.02, 0))
    out = voxel_downsample(pts, 0.1)
    assert out == pytest.approx(_pts((0.02, 0, 0), (0.21, 0.01, 0)))


def test_voxel_downsample_matches_open3d_and_is_deterministic():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, size=(3000, 3))
    mine = voxel_downsample(pts, 0.2)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    theirs = np.asarray(pc.voxel_down_sample(0.2).points)
    assert mine.shape == theirs.shape
    key = lambda a: a[np.lexsort(np.round(a, 9).T[::-1])]  # noqa: E731 (sort rows for a set comparison)
    assert key(mine) == pytest.approx(key(theirs), abs=1e-9)
    assert np.array_equal(voxel_downsample(pts, 0.2), mine)  # same input, same array
    perm = rng.permutation(len(pts))  # input order changes only the summation order
    assert np.allclose(voxel_downsample(pts[perm], 0.2), mine, atol=1e-12)


def test_meshes_are_scored_by_their_vertices():
    box = trimesh.creation.box(extents=(1, 1, 1))
    shifted = box.copy()
    shifted.apply_translation((0, 0, 0.03))
    m = mesh_metrics(shifted, box, downsample=0)
    # each corner moved 3 cm along z; its nearest box corner is the same corner
    assert m["acc"] == pytest.approx(0.03)
    assert m["fscore"] == pytest.approx(1.0)


def test_identical_sets_are_perfect():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2, size=(500, 3))
    m = mesh_metrics(pts, pts.copy())
    assert (m["acc"], m["comp"], m["chamfer"]) == (0.0, 0.0, 0.0)
    assert (m["prec"], m["recall"], m["fscore"]) == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(
    "pred,gt,expected",
    [
        (np.zeros((0, 3)), np.ones((4, 3)), dict(acc=EMPTY_DISTANCE_M, comp=EMPTY_DISTANCE_M, chamfer=EMPTY_DISTANCE_M, prec=0.0, recall=0.0, fscore=0.0)),
        (trimesh.Trimesh(), trimesh.creation.box(), dict(acc=EMPTY_DISTANCE_M, comp=EMPTY_DISTANCE_M, chamfer=EMPTY_DISTANCE_M, prec=0.0, recall=0.0, fscore=0.0)),
    ],
    ids=["pred-empty", "empty-trimesh"],
)
def test_empty_inputs_give_the_documented_values(pred, gt, expected):
    m = mesh_metrics(pred, gt)
    assert set(m) == set(METRIC_KEYS)
    assert all(math.isfinite(v) for v in m.values())
    assert m == pytest.approx(expected)


@pytest.mark.parametrize("pred", [np.zeros((0, 3)), np.ones((4, 3))], ids=["both-empty", "gt-empty"])
def test_an_empty_ground_truth_is_not_scored(pred):
    """Nothing to score against: every metric None, never the 'perfect' F-score 1 of two empty sets."""
    m = mesh_metrics(pred, np.zeros((0, 3)), with_counts=True)
    assert {k: m[k] for k in METRIC_KEYS} == dict.fromkeys(METRIC_KEYS)
    assert m["n_gt_points"] == 0


@pytest.mark.parametrize("kwargs", [dict(threshold=float("nan")), dict(threshold=float("inf")), dict(threshold=0.0),
                                    dict(downsample=float("nan")), dict(downsample=float("inf")), dict(downsample=-0.01)])
def test_non_finite_or_negative_options_are_refused(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        mesh_metrics(np.ones((4, 3)), np.ones((4, 3)), **kwargs)


def test_disjoint_sets_give_zero_fscore_not_nan():
    m = mesh_metrics(_pts((0, 0, 0)), _pts((3, 0, 0)), downsample=0)
    assert m["fscore"] == 0.0 and m["acc"] == pytest.approx(3.0)


@pytest.mark.parametrize("bad", [np.zeros((3, 2)), np.zeros((2, 3, 1)), _pts((0, 0, np.nan))])
def test_bad_point_arrays_are_rejected_naming_the_side(bad):
    with pytest.raises(ValueError, match="pred"):
        mesh_metrics(bad, _pts((0, 0, 0)))


def test_nonpositive_threshold_is_rejected():
    with pytest.raises(ValueError, match="threshold"):
        mesh_metrics(_pts((0, 0, 0)), _pts((0, 0, 0)), threshold=0)


def test_the_bounded_search_gives_exact_distances():
    from livepose.core.evaluation.metrics import nn_distances

    rng = np.random.default_rng(1)
    target = rng.uniform(0, 1, size=(400, 3))
    source = np.vstack([target[:200] + 0.01, rng.uniform(3, 4, size=(50, 3))])  # near and far points
    exact = nn_distances(source, target)
    assert np.array_equal(nn_distances(source, target, bound=0.05), exact)
    assert exact.max() > 1.0
