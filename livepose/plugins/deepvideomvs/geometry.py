"""Camera geometry of FusionNet: depth planes, plane-sweep cost volume, depth-based warps.

All poses are 4x4 camera-to-world matrices (metres, OpenCV axes). Intrinsics are
(B, 3, 3) for the resolution of the tensor they are used with. The numerical quirks of
the original (pixel normalisation ``(x - W/2) / (W/2)`` with ``align_corners=True`` in
the cost volume, the farthest-point splat of the previous depth) are kept on purpose:
the published weights were trained with them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "depth_planes",
    "scale_intrinsics",
    "pixel_grid",
    "plane_sweep_cost_volume",
    "fused_cost_volume",
    "warp_by_depth",
    "splat_previous_depth",
    "pose_distance",
    "consistent_views",
]


def depth_planes(n_planes: int, min_depth: float, max_depth: float) -> np.ndarray:
    """(n_planes,) depths uniform in inverse depth, from ``max_depth`` (plane 0) to ``min_depth``."""
    if n_planes < 2 or not 0 < min_depth < max_depth:
        raise ValueError(f"need n_planes >= 2 and 0 < min_depth < max_depth, got {n_planes}, {min_depth}, {max_depth}")
    step = (1.0 / min_depth - 1.0 / max_depth) / (n_planes - 1)
    return 1.0 / (1.0 / max_depth + np.arange(n_planes) * step)


def scale_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3, 3) intrinsics for an image resized by (sx, sy) (anisotropic, as DVMVS does without crop)."""
    k = np.array(intrinsics, dtype=np.float64, copy=True)
    k[0, :] *= sx
    k[1, :] *= sy
    return k


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, H*W) homogeneous pixel coordinates (u = column, v = row), row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)])


def plane_sweep_cost_volume(
    ref_features: torch.Tensor,
    meas_features: torch.Tensor,
    ref_pose: torch.Tensor,
    meas_pose: torch.Tensor,
    intrinsics: torch.Tensor,
    planes: Sequence[float],
    dot_product: bool = True,
    chunk_planes: int = 16,
) -> torch.Tensor:
    """Cost of each fronto-parallel plane of the reference view against one measurement view.

    Args:
        ref_features, meas_features: (B, C, H, W) maps at the resolution of ``intrinsics``.
        ref_pose, meas_pose: (B, 4, 4) camera-to-world.
        intrinsics: (B, 3, 3) for (H, W).
        planes: the plane depths in metres.
        dot_product: mean feature dot product (FusionNet); else the sum of absolute
            differences (the plain photometric baseline).

    Returns:
        (B, len(planes), H, W) costs; a pixel that warps outside the measurement view
        sees zeros (``padding_mode='zeros'``).
    """
    b, c, h, w = ref_features.shape
    grid = pixel_grid(h, w, device=ref_features.device, dtype=ref_features.dtype).expand(b, 3, h * w)
    extrinsic = torch.linalg.inv(meas_pose) @ ref_pose  # reference camera -> measurement camera
    rot, trans = extrinsic[:, :3, :3], extrinsic[:, :3, 3:]
    k_rot_kinv_uv = (intrinsics @ rot @ torch.linalg.inv(intrinsics) @ grid)[:, None]  # (B, 1, 3, HW)
    k_t = (intrinsics @ trans)[:, None]  # (B, 1, 3, 1)
    half_w, half_h = w / 2.0, h / 2.0
    planes_t = torch.as_tensor(list(planes), dtype=ref_features.dtype, device=ref_features.device)
    costs = []
    # planes in chunks: one grid_sample per chunk is much faster than one per plane
    for chunk in torch.split(planes_t, chunk_planes):
        d = chunk.numel()
        warp = k_rot_kinv_uv + k_t / chunk.view(1, d, 1, 1)  # (B, d, 3, HW)
        xy = warp[:, :, :2] / (warp[:, :, 2:3] + 1e-8)
        gx = (xy[:, :, 0] - half_w) / half_w
        gy = (xy[:, :, 1] - half_h) / half_h
        sample = torch.stack([gx, gy], dim=-1).reshape(b, d * h, w, 2)
        warped = F.grid_sample(meas_features, sample, mode="bilinear", padding_mode="zeros", align_corners=True)
        warped = warped.view(b, c, d, h, w)
        if dot_product:
            costs.append((ref_features[:, :, None] * warped).sum(dim=1) / c)
        else:
            costs.append((ref_features[:, :, None] - warped).abs().sum(dim=1))
    return torch.cat(costs, dim=1)


def fused_cost_volume(
    ref_features: torch.Tensor,
    meas_features: Sequence[torch.Tensor],
    ref_pose: torch.Tensor,
    meas_poses: Sequence[torch.Tensor],
    intrinsics: torch.Tensor,
    planes: Sequence[float],
    dot_product: bool = True,
) -> torch.Tensor:
    """The mean of :func:`plane_sweep_cost_volume` over the measurement views: (B, D, H, W)."""
    if len(meas_features) == 0 or len(meas_features) != len(meas_poses):
        raise ValueError(f"need >= 1 measurement view with one pose each, got {len(meas_features)} and {len(meas_poses)}")
    total = None
    for feat, pose in zip(meas_features, meas_poses):
        cost = plane_sweep_cost_volume(ref_features, feat, ref_pose, pose, intrinsics, planes, dot_product)
        total = cost if total is None else total + cost
    return total / len(meas_features)


def warp_by_depth(source: torch.Tensor, target_depth: torch.Tensor, target_to_source: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Resample ``source`` into the target view using the target's depth (the LSTM hidden-state warp).

    Args:
        source: (B, C, H, W) map in the source view.
        target_depth: (B, 1, H, W) depth of the target view, metres.
        target_to_source: (B, 4, 4) rigid transform from target camera to source camera
            coordinates (``inv(T_wc_source) @ T_wc_target``).
        intrinsics: (B, 3, 3) for (H, W).

    Returns:
        (B, C, H, W); bilinear with ``align_corners=True`` and pixel normalisation
        ``2 x / (W - 1) - 1`` (kornia's), zeros outside.
    """
    b, _, h, w = target_depth.shape
    grid = pixel_grid(h, w, device=source.device, dtype=source.dtype).expand(b, 3, h * w)
    rays = torch.linalg.inv(intrinsics) @ grid  # (B, 3, HW)
    points = rays * target_depth.reshape(b, 1, h * w)
    points = target_to_source[:, :3, :3] @ points + target_to_source[:, :3, 3:]
    z = torch.relu(points[:, 2:3])
    proj = intrinsics @ points
    denom = torch.where(z.abs() > 1e-8, z, torch.ones_like(z))
    uv = proj[:, :2] / denom
    u = 2.0 * uv[:, 0] / max(w - 1, 1) - 1.0
    v = 2.0 * uv[:, 1] / max(h - 1, 1) - 1.0
    sample = torch.stack([u, v], dim=-1).reshape(b, h, w, 2)
    return F.grid_sample(source, sample, mode="bilinear", padding_mode="zeros", align_corners=True)


def splat_previous_depth(
    previous_depth: torch.Tensor, previous_to_current: torch.Tensor, full_intrinsics: torch.Tensor, half_intrinsics: torch.Tensor
) -> torch.Tensor:
    """Forward-warp the previous keyframe's depth into the current view at half resolution.

    The original's test-time estimate: back-project the previous full-resolution
    prediction, move it into the current camera, round to half-resolution pixels and
    keep, per pixel, the FARTHEST point (z sorted descending, first occurrence wins).

    Args:
        previous_depth: (B, 1, H, W) metres.
        previous_to_current: (B, 4, 4) ``inv(T_wc_current) @ T_wc_previous``.
        full_intrinsics: (B, 3, 3) for (H, W); half_intrinsics: for (H/2, W/2).

    Returns:
        (B, 1, H/2, W/2) depth in the current view, 0 where nothing landed.
    """
    b, _, h, w = previous_depth.shape
    hh, hw = h // 2, w // 2
    grid = pixel_grid(h, w, device=previous_depth.device, dtype=previous_depth.dtype).expand(b, 3, h * w)
    points = (torch.linalg.inv(full_intrinsics) @ grid) * previous_depth.reshape(b, 1, h * w)
    points = previous_to_current[:, :3, :3] @ points + previous_to_current[:, :3, 3:]
    out = torch.zeros(b, 1, hh, hw, dtype=previous_depth.dtype, device=previous_depth.device)
    for i in range(b):
        z = torch.relu(points[i, 2])
        order = torch.argsort(z, descending=True, stable=True)
        p = points[i][:, order]
        z = z[order]
        proj = half_intrinsics[i] @ p
        denom = torch.where(proj[2].abs() > 1e-8, proj[2], torch.ones_like(proj[2]))
        col = torch.round(proj[0] / denom).long()
        row = torch.round(proj[1] / denom).long()
        ok = (col >= 0) & (row >= 0) & (col < hw) & (row < hh)
        flat = (row * hw + col)[ok]
        zs = z[ok]
        if flat.numel() == 0:
            continue
        _, first = np.unique(flat.cpu().numpy(), return_index=True)
        first_t = torch.from_numpy(first).to(flat.device)
        out[i, 0].view(-1)[flat[first_t]] = zs[first_t]
    return out


def consistent_views(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    pose: np.ndarray,
    others: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    rel_tol: float,
) -> np.ndarray:
    """Per pixel, how many other depth maps agree with this one (multi-view geometric check).

    A pixel's 3D point is moved into each other view; it agrees there when it lands on a
    pixel with depth whose value matches the point's depth within ``rel_tol`` (relative).

    Args:
        depth: (h, w) metres, 0 = none.
        intrinsics: (3, 3) for (h, w); pose: (4, 4) camera-to-world.
        others: (depth (h', w'), K (3, 3), camera-to-world pose (4, 4)) of the other views.
        rel_tol: e.g. 0.1 = 10 %.

    Returns:
        (h, w) int32 counts in 0 .. len(others).
    """
    h, w = depth.shape
    count = np.zeros((h, w), np.int32)
    vv, uu = np.mgrid[0:h, 0:w]
    rays = np.linalg.inv(np.asarray(intrinsics, np.float64)) @ np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)])
    points = rays * depth.reshape(1, -1).astype(np.float64)
    world = np.asarray(pose, np.float64)[:3, :3] @ points + np.asarray(pose, np.float64)[:3, 3:]
    for other_depth, other_k, other_pose in others:
        oh, ow = other_depth.shape
        to_cam = np.linalg.inv(np.asarray(other_pose, np.float64))
        cam = to_cam[:3, :3] @ world + to_cam[:3, 3:]
        z = cam[2]
        proj = np.asarray(other_k, np.float64) @ cam
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(proj[0] / z)
            v = np.round(proj[1] / z)
        ok = (depth.ravel() > 0) & (z > 1e-6) & (u >= 0) & (v >= 0) & (u < ow) & (v < oh)
        seen = np.zeros(h * w, np.float64)
        seen[ok] = other_depth[v[ok].astype(np.int64), u[ok].astype(np.int64)]
        agree = ok & (seen > 0) & (np.abs(z - seen) <= rel_tol * seen)
        count += agree.reshape(h, w).astype(np.int32)
    return count


def pose_distance(reference_pose: np.ndarray, measurement_pose: np.ndarray) -> tuple[float, float, float]:
    """DVMVS's pose distance between two camera-to-world poses: (combined, rotation, translation).

    ``rel = inv(T_ref) @ T_meas``; rotation measure ``sqrt(2 (1 - min(3, tr R) / 3))``,
    translation ``||t||`` (metres), combined ``sqrt(t^2 + R^2)``.
    """
    rel = np.linalg.inv(np.asarray(reference_pose, dtype=np.float64)) @ np.asarray(measurement_pose, dtype=np.float64)
    trace = min(3.0, float(np.trace(rel[:3, :3])))
    r_measure = float(np.sqrt(max(0.0, 2.0 * (1.0 - trace / 3.0))))
    t_measure = float(np.linalg.norm(rel[:3, 3]))
    return float(np.sqrt(t_measure**2 + r_measure**2)), r_measure, t_measure
