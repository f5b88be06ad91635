"""Per-frame depth errors as DeepVideoMVS computes them (``dvmvs/errors.py``).

A pixel counts when ``min_depth <= gt <= max_depth`` (0.5 m and infinity in the
original's result files) and the prediction is positive; figures are means over those
pixels. Frames are then averaged with ``nanmean`` (:func:`mean_depth_errors`).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

__all__ = ["DEPTH_METRICS", "depth_errors", "mean_depth_errors"]

DEPTH_METRICS = (
    "abs_error",
    "abs_rel",
    "abs_inv",
    "sq_rel",
    "rmse",
    "delta_125",
    "delta_125_2",
    "delta_125_3",
)


def depth_errors(pred: np.ndarray, gt: np.ndarray, min_depth: float = 0.5, max_depth: float = np.inf) -> dict[str, float]:
    """Errors of one predicted depth map (H, W, metres) against ground truth of the same size.

    Returns NaN figures (and ``valid_pixels`` 0) when no pixel is valid.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_errors: prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt >= min_depth) & (gt <= max_depth) & np.isfinite(pred) & (pred > 0)
    n = int(valid.sum())
    if n == 0:
        return {**{k: float("nan") for k in DEPTH_METRICS}, "valid_pixels": 0.0}
    p, g = pred[valid], gt[valid]
    diff = p - g
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_error": float(np.mean(np.abs(diff))),
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "abs_inv": float(np.mean(np.abs(1.0 / g - 1.0 / p))),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "delta_125": float(np.mean(ratio < 1.25)),
        "delta_125_2": float(np.mean(ratio < 1.25**2)),
        "delta_125_3": float(np.mean(ratio < 1.25**3)),
        "valid_pixels": float(n),
    }


def mean_depth_errors(per_frame: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """``nanmean`` over frames of each figure; ``frames`` = how many frames had valid pixels."""
    rows = list(per_frame)
    out: dict[str, float] = {}
    for key in DEPTH_METRICS:
        vals = np.array([r.get(key, np.nan) for r in rows], dtype=np.float64)
        out[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    out["frames"] = float(sum(1 for r in rows if r.get("valid_pixels", 0) > 0))
    return out
