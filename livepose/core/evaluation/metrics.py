"""3D mesh metrics with the NeuralRecon convention (a leaf module: numpy, scipy, trimesh).

Both vertex sets are voxel-downsampled (2 cm by default), then

    acc     = mean over predicted points of the distance to the nearest GT point
    comp    = mean over GT points of the distance to the nearest predicted point
    chamfer = (acc + comp) / 2
    prec    = fraction of predicted points within ``threshold`` (5 cm) of the GT
    recall  = fraction of GT points within ``threshold`` of the prediction
    fscore  = 2 prec recall / (prec + recall)   (0 when prec + recall = 0)

Empty inputs never give NaN, and an empty ground truth never gives a score: with no GT
point there is nothing to be accurate or complete about, so every metric is None
(*unscored*), never "perfect" (see :data:`EMPTY_DISTANCE_M` and :func:`mesh_metrics`).
"""

from __future__ import annotations

import math
from typing import Any, Optional, Union

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["EMPTY_DISTANCE_M", "METRIC_KEYS", "as_points", "voxel_downsample", "nn_distances", "mesh_metrics"]

#: The distance reported when it is undefined because one side is empty: a predicted
#: mesh with no vertex is "1 m away" from the GT (and vice versa). Finite so that means
#: over checkpoints and JSON stay valid, large (20x the 5 cm threshold) so that an empty
#: prediction can never score well.
EMPTY_DISTANCE_M = 1.0

#: The keys :func:`mesh_metrics` returns, in table order.
METRIC_KEYS = ("acc", "comp", "chamfer", "prec", "recall", "fscore")

PointsLike = Union[np.ndarray, Any]  # (N, 3) array, trimesh.Trimesh or trimesh.PointCloud


def as_points(obj: PointsLike, what: str = "points") -> np.ndarray:
    """The (N, 3) float64 vertex array of a trimesh mesh / point cloud or an (N, 3) array.

    Raises ``ValueError`` naming ``what`` when the shape is wrong or a point is not finite.
    """
    verts = getattr(obj, "vertices", obj)
    arr = np.asarray(verts, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{what}: expected an (N, 3) array of points or a mesh, got shape {tuple(arr.shape)}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{what}: {int(bad.sum())} of {len(arr)} points are not finite (first at row {int(np.flatnonzero(bad)[0])})")
    return arr


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Replace the points of each occupied voxel by their centroid (Open3D's rule).

    Deterministic re-implementation of ``open3d.geometry.PointCloud.voxel_down_sample``:
    the grid origin is the points' minimum corner minus half a voxel, a point falls in
    voxel ``floor((p - origin) / voxel_size)``. The output is sorted by voxel index
    (Open3D's order is a hash order), so the same input always gives the same array.

    Args:
        points: (N, 3) float array, metres.
        voxel_size: edge length in metres; ``<= 0`` returns the points unchanged.
    Returns:
        (M, 3) float64 centroids, M <= N.
    """
    pts = np.asarray(points, dtype=np.float64)
    if voxel_size <= 0 or len(pts) == 0:
        return pts.reshape(-1, 3)
    origin = pts.min(axis=0) - 0.5 * voxel_size
    ijk = np.floor((pts - origin) / voxel_size).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    out = np.empty((len(counts), 3), dtype=np.float64)
    for c in range(3):
        out[:, c] = np.bincount(inverse, weights=pts[:, c], minlength=len(counts)) / counts
    return out


def nn_distances(source: np.ndarray, target: np.ndarray, workers: int = -1, bound: float = 0.0) -> np.ndarray:
    """(N,) Euclidean distance from each of ``source`` (N, 3) to its nearest ``target`` point.

    Exact. With ``bound > 0`` the tree is first searched only within ``bound`` (much
    faster when most points are close, as for two surfaces of one scene), then the
    points with no neighbour that close are searched again without a bound.
    """
    if len(source) == 0:
        return np.zeros((0,), dtype=np.float64)
    if len(target) == 0:
        return np.full((len(source),), np.inf)
    # an unbalanced tree (sliding midpoint) builds ~40% faster; nearest distances are the same
    tree = cKDTree(target, balanced_tree=False)
    if bound > 0:
        dist, _ = tree.query(source, k=1, workers=workers, distance_upper_bound=bound)
        far = ~np.isfinite(dist)
        if far.any():
            dist[far], _ = tree.query(source[far], k=1, workers=workers)
    else:
        dist, _ = tree.query(source, k=1, workers=workers)
    return np.asarray(dist, dtype=np.float64)


def _fscore(prec: float, recall: float) -> float:
    return 0.0 if prec + recall <= 0 else 2.0 * prec * recall / (prec + recall)


def mesh_metrics(
    pred: PointsLike,
    gt: PointsLike,
    threshold: float = 0.05,
    downsample: float = 0.02,
    workers: int = 1,
    with_counts: bool = False,
) -> dict[str, Optional[float]]:
    """Accuracy, completeness, Chamfer, precision, recall, F-score of ``pred`` against ``gt``.

    Args:
        pred, gt: ``trimesh.Trimesh`` (its vertices are used, as NeuralRecon reads the
            mesh as a point cloud), ``trimesh.PointCloud`` or (N, 3) arrays, metres.
        threshold: distance (m) under which a point counts as correct (prec / recall).
        downsample: voxel size (m) of :func:`voxel_downsample` applied to both sets;
            0 disables it.
        workers: cKDTree query threads (-1 = all cores; 1 by default, as the machines
            this runs on are shared).
        with_counts: also return ``n_pred_points`` and ``n_gt_points`` (after downsampling).

    Empty inputs (never NaN):
        - gt empty (pred empty or not): all six metrics are None: there is nothing to
          score against, so the result is *unscored* (the online evaluator counts such
          checkpoints apart, docs/evaluation.md);
        - only pred empty: acc = comp = chamfer = :data:`EMPTY_DISTANCE_M`,
          prec = recall = fscore = 0.
        Finite distances are never capped otherwise.
    """
    if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold: expected a positive finite distance in metres, got {threshold}")
    if not (isinstance(downsample, (int, float)) and math.isfinite(downsample) and downsample >= 0):
        raise ValueError(f"downsample: expected a finite voxel size >= 0 metres (0 = none), got {downsample}")
    p = voxel_downsample(as_points(pred, "pred"), downsample)
    g = voxel_downsample(as_points(gt, "gt"), downsample)
    counts = {"n_pred_points": int(len(p)), "n_gt_points": int(len(g))}
    if len(g) == 0:
        out: dict[str, Optional[float]] = {k: None for k in METRIC_KEYS}
    elif len(p) == 0:
        e = float(EMPTY_DISTANCE_M)
        out = dict(acc=e, comp=e, chamfer=e, prec=0.0, recall=0.0, fscore=0.0)
    else:
        bound = 2.0 * threshold  # a search radius only: the distances are exact
        d_acc = nn_distances(p, g, workers, bound)
        d_comp = nn_distances(g, p, workers, bound)
        acc = float(d_acc.mean())
        comp = float(d_comp.mean())
        prec = float((d_acc < threshold).mean())
        recall = float((d_comp < threshold).mean())
        out = dict(acc=acc, comp=comp, chamfer=0.5 * (acc + comp), prec=prec, recall=recall, fscore=_fscore(prec, recall))
    if with_counts:
        out.update(counts)
    return out
