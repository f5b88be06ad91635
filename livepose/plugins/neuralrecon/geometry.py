"""Fragment geometry: where a fragment's volume lies, back-projection, live GT TSDF.

Poses are 4x4 camera-to-world matrices in metres with OpenCV camera axes. The global
grid is world-aligned with its origin at the world origin (the original sets
``vol_origin`` to 0 at test time), so a finest-level voxel index ``ijk`` has its
corner/sample point at ``ijk * voxel_size``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["view_frustum_corners", "place_fragment_volume", "back_project", "fuse_tsdf_at"]


def view_frustum_corners(intrinsics: np.ndarray, pose: np.ndarray, size: tuple[int, int], max_depth: float) -> np.ndarray:
    """(5, 3) world points: the camera centre and the 4 image corners at ``max_depth``.

    ``size`` is (height, width); ``pose`` camera-to-world (metres, OpenCV axes).
    """
    h, w = size
    pix = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64)
    rays = (np.linalg.inv(intrinsics) @ pix.T).T * max_depth
    cam = np.concatenate([np.zeros((1, 3)), rays], 0)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def place_fragment_volume(intrinsics: np.ndarray, poses: np.ndarray, size: tuple[int, int], n_vox: int,
                          voxel_size: float, max_depth: float = 3.0, z_placement: str = "centre",
                          floor_z: float = -0.2) -> np.ndarray:
    """The fragment volume's origin as an integer finest-grid index (3,), as NeuralRecon places it.

    The bounds are the union of the views' frustums (to ``max_depth``); the centre's x, y
    are rounded to a multiple of 8 voxels and the volume spans ``n_vox`` voxels around
    them. In z the original (ScanNet, z up, floor at 0) starts the volume at
    ``floor_z`` (floored to 8 voxels): ``z_placement="floor"``. For scenes whose floor
    is not at z = 0 ``"centre"`` centres z like x and y.

    Args:
        intrinsics: (3, 3) or (N, 3, 3); poses: (N, 4, 4) camera-to-world.
    """
    k = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (len(poses), 3, 3))
    pts = np.concatenate([view_frustum_corners(k[i], poses[i], size, max_depth) for i in range(len(poses))], 0)
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2 / voxel_size
    origin = np.zeros(3, dtype=np.int64)
    origin[:2] = (np.round(centre[:2] / 8.0) * 8).astype(np.int64) - n_vox // 2
    if z_placement == "floor":
        origin[2] = int(np.floor(floor_z / voxel_size / 8.0) * 8)
    elif z_placement == "centre":
        origin[2] = int(np.round(centre[2] / 8.0) * 8) - n_vox // 2
    else:
        raise ValueError(f"z_placement must be 'floor' or 'centre', got {z_placement!r}")
    return origin


def back_project(points: torch.Tensor, features: torch.Tensor, proj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean multi-view feature of each 3D point, plus the normalised depth channel.

    Args:
        points: (P, 3) world points (metres).
        features: (V, C, h, w) feature maps of the V views.
        proj: (V, 3, 4) world -> feature-pixel projections (K_scaled @ inv(pose)[:3]).

    Returns:
        volume (P, C + 1): mean feature over the views that see the point, then the mean
        view depth normalised as (z - mean) / (||z - mean||_2 + 1e-5) over seen points
        (0 where unseen); count (P,): number of views that see the point.
    """
    v, c, h, w = features.shape
    hom = torch.cat([points, torch.ones_like(points[:, :1])], 1)
    cam = torch.einsum("vij,pj->vpi", proj, hom)
    z = cam[..., 2]
    px = cam[..., 0] / z.clamp_min(1e-6)
    py = cam[..., 1] / z.clamp_min(1e-6)
    gx = 2 * px / (w - 1) - 1
    gy = 2 * py / (h - 1) - 1
    mask = (gx.abs() <= 1) & (gy.abs() <= 1) & (z > 0)
    grid = torch.stack([gx, gy], -1).unsqueeze(1)  # (V, 1, P, 2)
    sampled = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[:, :, 0]
    sampled = sampled * mask[:, None, :]
    count = mask.sum(0)
    denom = count.clamp_min(1).to(features.dtype)
    mean_feat = (sampled.sum(0) / denom).t()
    mean_z = (z * mask).sum(0) / denom
    seen = mean_z > 0
    z_norm = torch.zeros_like(mean_z)
    if bool(seen.any()):
        m = mean_z[seen].mean()
        z_norm[seen] = (mean_z[seen] - m) / (torch.linalg.norm(mean_z[seen] - m) + 1e-5)
    return torch.cat([mean_feat, z_norm[:, None]], 1), count


def _misses_box(corners_cam: np.ndarray, k: np.ndarray, shape: tuple, trunc: float, max_depth: float) -> bool:
    """True when the view's frustum (1 pixel wider, to max_depth + trunc) misses the points' box: (8, 3) corners in camera coordinates.

    Each frustum bound is linear in the camera coordinates, so a box whose eight corners are
    all outside one bound has no point inside: the exact, conservative cull of a view.
    """
    x, y, z = corners_cam.T
    h, w = shape
    bounds = (z - 1e-6, max_depth + trunc - z,
              k[0, 0] * x + (k[0, 2] + 1.0) * z, (w + 1.0 - k[0, 2]) * z - k[0, 0] * x,
              k[1, 1] * y + (k[1, 2] + 1.0) * z, (h + 1.0 - k[1, 2]) * z - k[1, 1] * y)
    return any(bool(np.all(b < 0)) for b in bounds)


def fuse_tsdf_at(points: np.ndarray, depths: list[np.ndarray], intrinsics: list[np.ndarray], poses: np.ndarray,
                 trunc: float, max_depth: float = 3.0) -> np.ndarray:
    """Live ground-truth TSDF (normalised by ``trunc``) at world ``points`` (P, 3).

    NeuralRecon's GT fusion rule (``tools/tsdf_fusion/fusion.py``): per view, nearest
    depth pixel, observed when depth > 0 and depth - z >= -trunc, sdf = min(1, (depth - z)/trunc),
    running average with weight 1 (free space is averaged in). Unobserved points are 1.
    Depths in metres, 0 = invalid; values beyond ``max_depth`` are ignored.
    """
    p = np.asarray(points, dtype=np.float64)
    total = np.zeros(len(p))
    weight = np.zeros(len(p))
    if len(p) == 0:
        return np.ones(0, dtype=np.float32)
    lo, hi = p.min(0), p.max(0)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(8, 3)
    for depth, k, pose in zip(depths, intrinsics, poses):
        world_to_cam = np.linalg.inv(pose)
        if _misses_box(corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3], k, depth.shape, trunc, max_depth):
            continue  # no point can be observed: skipping it changes nothing (the live target's many far frames)
        cam = p @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        z = cam[:, 2]
        ok = z > 1e-6
        u = np.full(len(p), -1, dtype=np.int64)
        vv = np.full(len(p), -1, dtype=np.int64)
        u[ok] = np.round(k[0, 0] * cam[ok, 0] / z[ok] + k[0, 2]).astype(np.int64)
        vv[ok] = np.round(k[1, 1] * cam[ok, 1] / z[ok] + k[1, 2]).astype(np.int64)
        h, w = depth.shape
        ok &= (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
        d = np.zeros(len(p))
        d[ok] = depth[vv[ok], u[ok]]
        ok &= (d > 0) & (d <= max_depth)
        diff = d - z
        ok &= diff >= -trunc
        sdf = np.minimum(1.0, diff / trunc)
        total[ok] += sdf[ok]
        weight[ok] += 1
    out = np.ones(len(p))
    seen = weight > 0
    out[seen] = total[seen] / weight[seen]
    return out.astype(np.float32)
