"""Rigid geometry for the SLAM pose stream: back-projection, Kabsch fits, RANSAC, SE(3) helpers.

Everything is numpy only (no OpenCV), so the robust fit is testable on its own. A
transform ``T`` maps points of a *source* camera into a *target* camera:
``x_target = T[:3, :3] @ x_source + T[:3, 3]``; with camera-to-world poses,
``T = inv(P_target) @ P_source``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = [
    "RigidFit",
    "backproject",
    "rigid_fit",
    "ransac_rigid",
    "invert",
    "relative_motion",
]


def backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of pixels ``uv`` (N, 2) at depths ``z`` (N,) metres (OpenCV axes)."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1)


def _kabsch(src: np.ndarray, dst: np.ndarray, w: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Batched weighted Kabsch: src, dst (B, n, 3), w (B, n) or None -> R (B, 3, 3), t (B, 3)."""
    if w is None:
        w = np.ones(src.shape[:2])
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    mu_s = np.einsum("bn,bni->bi", w, src)
    mu_d = np.einsum("bn,bni->bi", w, dst)
    H = np.einsum("bn,bni,bnj->bij", w, src - mu_s[:, None], dst - mu_d[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    Ut = np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", V, Ut)))
    d[d == 0] = 1.0
    V[:, :, 2] *= d[:, None]  # the proper rotation closest to the SVD's (no reflection)
    R = np.einsum("bij,bjk->bik", V, Ut)
    t = mu_d - np.einsum("bij,bj->bi", R, mu_s)
    return R, t


def rigid_fit(src: np.ndarray, dst: np.ndarray, weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(4, 4) rigid transform (rotation + translation, no scale) minimising sum w |T src - dst|^2.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 and not all on one line.
        weights: optional (N,) non-negative weights.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"rigid_fit: expected two (N>=3, 3) point arrays of one shape, got {src.shape} and {dst.shape}")
    w = None if weights is None else np.asarray(weights, dtype=np.float64)[None]
    R, t = _kabsch(src[None], dst[None], w)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[0], t[0]
    return T


@dataclass
class RigidFit:
    """The result of :func:`ransac_rigid`.

    Attributes:
        transform: (4, 4) source-to-target rigid transform, refit on the inliers.
        inliers: (N,) bool, the correspondences within the threshold of ``transform``.
        rmse: root mean square 3D residual of the inliers (metres).
    """

    transform: np.ndarray
    inliers: np.ndarray
    rmse: float

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: np.ndarray | float,
    iterations: int = 128,
    rng: Optional[np.random.Generator] = None,
    min_inliers: int = 3,
    refinements: int = 3,
    max_iterations: int = 1024,
    score_subset: Optional[int] = None,
) -> Optional[RigidFit]:
    """Robust rigid fit of ``src`` to ``dst`` (N, 3): RANSAC over 3-point samples, then Kabsch
    refits on the inliers.

    Args:
        threshold: inlier distance in metres, a scalar or per correspondence (N,) (depth
            noise grows with distance, so far points may get a looser one).
        iterations: random minimal samples per batch, scored at once (vectorised); more
            batches are drawn, up to ``max_iterations`` samples, while the best inlier
            ratio w so far leaves under 99 % confidence (n >= log(0.01) / log(1 - w^3)).
        rng: the sample generator (a fixed seed makes the fit reproducible).
        min_inliers: below this many inliers the fit fails (returns None).
        refinements: inlier re-selection + weighted refit rounds after the best sample;
            inliers are weighted by 1 / threshold^2 (their expected noise).
        max_iterations: the cap on samples.
        score_subset: score the hypotheses on this many random correspondences only (the
            final inliers still come from all): much cheaper, and as good when most
            matches are right (frame to frame); leave None for low inlier ratios.

    Returns:
        a :class:`RigidFit`, or None when there are fewer than ``min_inliers`` (or 3)
        correspondences that agree.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = src.shape[0]
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"ransac_rigid: expected two (N, 3) point arrays of one shape, got {src.shape} and {dst.shape}")
    if n < max(3, min_inliers):
        return None
    thr = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (n,))
    thr2 = np.square(thr)
    rng = rng if rng is not None else np.random.default_rng(0)
    sub = rng.permutation(n)[:score_subset] if score_subset is not None and n > score_subset else np.arange(n)
    src_s, dst_s, thr2_s = src[sub], dst[sub], thr2[sub]
    m = sub.size
    best_count, best_R, best_t = -1, None, None
    done = 0
    while done < max_iterations:
        idx = rng.integers(0, n, (iterations, 3))  # repeated indices are degenerate, dropped below
        done += iterations
        S, D = src[idx], dst[idx]
        # degenerate samples (nearly collinear or too close) cannot fix a rotation
        area = np.linalg.norm(np.cross(S[:, 1] - S[:, 0], S[:, 2] - S[:, 0]), axis=1)
        good = area > 1e-4
        if good.any():
            R, t = _kabsch(S[good], D[good], None)
            # squared residuals of every hypothesis on every correspondence, (B, N); element-wise on
            # purpose: a threaded BLAS call costs more than it saves at these sizes
            residual = np.zeros((R.shape[0], m))
            for k in range(3):
                c = R[:, k, 0, None] * src_s[None, :, 0] + R[:, k, 1, None] * src_s[None, :, 1] + R[:, k, 2, None] * src_s[None, :, 2]
                c += t[:, k, None]
                c -= dst_s[None, :, k]
                c *= c
                residual += c
            counts = (residual < thr2_s[None]).sum(axis=1)
            k = int(np.argmax(counts))
            if counts[k] > best_count:
                best_count, best_R, best_t = int(counts[k]), R[k], t[k]
        # enough samples for a 99 % chance of one all-inlier sample at the best inlier ratio so far?
        w = max(best_count, 0) / m
        if w >= 1.0 or (best_count * n / m >= max(3, min_inliers) and done >= np.log(0.01) / np.log(1.0 - w ** 3)):
            break
    if best_R is None:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = best_R, best_t
    inliers = np.square(src @ best_R.T + best_t - dst).sum(axis=1) < thr2
    weights = 1.0 / np.square(np.maximum(thr, 1e-6))
    for _ in range(max(1, refinements)):
        if inliers.sum() < 3:
            return None
        T = rigid_fit(src[inliers], dst[inliers], weights[inliers])
        r = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
        new = r < thr
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < max(3, min_inliers):
        return None
    r = np.linalg.norm(src[inliers] @ T[:3, :3].T + T[:3, 3] - dst[inliers], axis=1)
    return RigidFit(transform=T, inliers=inliers, rmse=float(np.sqrt(np.mean(r ** 2))))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform (or an (N, 4, 4) stack)."""
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_motion(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation degrees) between two (4, 4) poses or transforms."""
    D = invert(A) @ B
    c = (np.trace(D[:3, :3]) - 1.0) / 2.0
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def view_agreement(src_depth: np.ndarray, dst_depth: np.ndarray, src_gray: np.ndarray, dst_gray: np.ndarray,
                   K: np.ndarray, T: np.ndarray, step: int = 2, tolerance_m: float = 0.03,
                   tolerance_rel: float = 0.03) -> tuple[float, float, float]:
    """How well two RGB-D views agree under the rigid transform T (src camera -> dst camera).

    Every ``step``-th valid src pixel is back-projected, moved by T and projected into dst;
    where it lands on a valid dst depth it *overlaps*, and it *agrees* when the two depths
    differ by less than ``tolerance_m + tolerance_rel * z``. The grey values of the
    overlapping pixels are compared too (normalised cross-correlation): geometry alone
    cannot tell a slide along a wall or a corridor, the image can. Both views share ``K``.

    Returns:
        (agreeing / overlapping, overlapping / valid src pixels, grey NCC over the overlap);
        zeros without overlap.
    """
    h, w = src_depth.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = src_depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    if not ok.any():
        return 0.0, 0.0, 0.0
    u, v, z = u[ok], v[ok], z[ok].astype(np.float64)
    p = backproject(np.stack([u, v], axis=1), z, K) @ T[:3, :3].T + T[:3, 3]
    front = p[:, 2] > 1e-6
    zq = np.where(front, p[:, 2], 1.0)
    uq = np.round(K[0, 0] * p[:, 0] / zq + K[0, 2]).astype(np.int64)
    vq = np.round(K[1, 1] * p[:, 1] / zq + K[1, 2]).astype(np.int64)
    inside = front & (uq >= 0) & (uq < dst_depth.shape[1]) & (vq >= 0) & (vq < dst_depth.shape[0])
    zd = np.zeros(len(z))
    zd[inside] = dst_depth[vq[inside], uq[inside]]
    overlap = inside & np.isfinite(zd) & (zd > 0)
    n_overlap = int(overlap.sum())
    if n_overlap < 16:
        return 0.0, 0.0, 0.0
    agree = np.abs(zd[overlap] - p[overlap, 2]) < tolerance_m + tolerance_rel * p[overlap, 2]
    a = src_gray[v[overlap], u[overlap]].astype(np.float64)
    b = dst_gray[vq[overlap], uq[overlap]].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    ncc = float((a * b).sum() / max(np.sqrt((a * a).sum() * (b * b).sum()), 1e-12))
    return float(agree.mean()), n_overlap / len(z), ncc
