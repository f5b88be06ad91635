"""Trajectory accuracy of a pose stream against ground truth (``posestream write``, ``bench slam``).

The ATE is the RMS distance of camera centres after the rigid alignment (rotation and
translation, no scale: Horn / Umeyama) of the estimates to the ground truth. Two
trajectories are scored: each frame's *initial* estimate (the one issued at its own
frame, what tracking alone gave) and its *final* one (the last estimate issued).
"""

from __future__ import annotations

import numpy as np

from livepose.core.posestream.stream import PoseStream

__all__ = ["ate_rmse", "first_estimates", "final_estimates", "trajectory_summary"]


def _align(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimising sum |R a + t - b|^2 over (N, 3) points."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((a - ma).T @ (b - mb))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    return R, mb - R @ ma


def ate_rmse(estimates: np.ndarray, ground_truth: np.ndarray) -> tuple[float, int]:
    """(ATE metres, frames used) of (N, 4, 4) estimates against (N, 4, 4) ground truth.

    Frames whose estimate or ground truth is non-finite are left out; (nan, n) with fewer than 3.
    """
    E = np.asarray(estimates, dtype=np.float64)
    G = np.asarray(ground_truth, dtype=np.float64)
    ok = np.isfinite(E).all(axis=(1, 2)) & np.isfinite(G).all(axis=(1, 2))
    n = int(ok.sum())
    if n < 3:
        return float("nan"), n
    a, b = E[ok, :3, 3], G[ok, :3, 3]
    R, t = _align(a, b)
    r = a @ R.T + t - b
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), n


def first_estimates(stream: PoseStream, n_frames: int) -> np.ndarray:
    """(n_frames, 4, 4): each frame's estimate issued at its own frame (NaN where none)."""
    out = np.full((n_frames, 4, 4), np.nan)
    own = np.flatnonzero((stream.issued == stream.frame) & (stream.frame < n_frames))
    # the first of a frame's own-time estimates wins (file order within one issuing index)
    frames, first = np.unique(stream.frame[own], return_index=True)
    out[frames] = stream.poses[own[first]]
    return out


def final_estimates(stream: PoseStream, n_frames: int) -> np.ndarray:
    """(n_frames, 4, 4): each frame's last estimate (NaN where none)."""
    if len(stream) == 0:
        return np.full((n_frames, 4, 4), np.nan)
    return stream.poses_at(int(stream.issued.max()), n_frames)


def trajectory_summary(stream: PoseStream, ground_truth: np.ndarray) -> dict:
    """ate_initial_m, ate_final_m (None without 3 frames of ground truth), frames used, frames with a valid final pose."""
    gt = np.asarray(ground_truth, dtype=np.float64)
    n = gt.shape[0]
    first, final = first_estimates(stream, n), final_estimates(stream, n)
    ate0, n0 = ate_rmse(first, gt)
    ate1, n1 = ate_rmse(final, gt)
    return {
        "ate_initial_m": None if not np.isfinite(ate0) else ate0,
        "ate_final_m": None if not np.isfinite(ate1) else ate1,
        "ate_frames_initial": n0,
        "ate_frames_final": n1,
        "frac_valid_final": float(np.isfinite(final).all(axis=(1, 2)).mean()) if n else 0.0,
    }
