"""The plain baseline FusionNet must beat: photometric plane sweep, winner-take-all.

Same planes and measurement frames as the network, no learning: the cost of a plane is
the sum of absolute RGB differences to each warped measurement image, averaged over the
measurement frames and box-filtered over a small window; each pixel takes the plane of
least cost. Pixels no measurement frame sees keep depth 0 (invalid). Computed on the
device of ``ref_image``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import plane_sweep_cost_volume

__all__ = ["plane_sweep_depth"]


def plane_sweep_depth(
    ref_image: torch.Tensor,
    meas_images: Sequence[torch.Tensor],
    ref_pose: torch.Tensor,
    meas_poses: Sequence[torch.Tensor],
    intrinsics: torch.Tensor,
    planes: Sequence[float],
    window: int = 7,
) -> torch.Tensor:
    """Winner-take-all depth (B, H, W) of the reference view, on ``ref_image``'s device.

    Args:
        ref_image, meas_images: (B, 3, H, W) images (any consistent normalisation).
        ref_pose, meas_poses: (B, 4, 4) camera-to-world.
        intrinsics: (B, 3, 3) at (H, W).
        planes: candidate depths, metres.
        window: odd box-filter size for cost aggregation.
    """
    if not meas_images:
        raise ValueError("plane_sweep_depth needs at least one measurement image")
    b, _, h, w = ref_image.shape
    total = torch.zeros(b, len(planes), h, w, dtype=ref_image.dtype, device=ref_image.device)
    seen = torch.zeros_like(total)
    ones = torch.ones_like(ref_image[:, :1])
    for image, pose in zip(meas_images, meas_poses):
        cost = plane_sweep_cost_volume(ref_image, image, ref_pose, pose, intrinsics, planes, dot_product=False)
        # where the warp falls outside, the zeros padding gives |ref|: mask those out
        inside = plane_sweep_cost_volume(ones, torch.ones_like(image[:, :1]), ref_pose, pose, intrinsics, planes, dot_product=True)
        inside = (inside > 0.999).to(cost.dtype)
        total += cost * inside
        seen += inside
    mean_cost = torch.where(seen > 0, total / seen.clamp(min=1), torch.full_like(total, float("inf")))
    if window > 1:
        finite = torch.isfinite(mean_cost)
        filled = torch.where(finite, mean_cost, torch.zeros_like(mean_cost))
        num = F.avg_pool2d(filled, window, stride=1, padding=window // 2, count_include_pad=False)
        den = F.avg_pool2d(finite.to(filled.dtype), window, stride=1, padding=window // 2, count_include_pad=False)
        mean_cost = torch.where(den > 0.5, num / den.clamp(min=1e-6), torch.full_like(num, float("inf")))
    best = torch.argmin(mean_cost, dim=1)
    depth = torch.as_tensor(np.asarray(planes, dtype=np.float32), device=best.device)[best]
    valid = torch.isfinite(mean_cost.min(dim=1).values)
    return torch.where(valid, depth, torch.zeros_like(depth))
