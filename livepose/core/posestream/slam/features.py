"""Sparse features of one RGB-D frame (OpenCV ORB) and their matching.

A frame's keypoints are kept only where the depth is valid and smooth (no depth edge in
the 3x3 neighbourhood), so each one is a 3D point in its camera. A small blurry image
(PTAM's relocaliser descriptor) serves as the frame's global descriptor for finding
visually similar keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from livepose.core.errors import ConfigError
from livepose.core.posestream.slam.geometry import backproject

__all__ = ["FrameFeatures", "FeatureExtractor", "match_features", "require_cv2"]

#: side of the small blurry image (width; the height follows the aspect ratio)
THUMB_WIDTH = 40
#: frames narrower than this (after downscaling) get ORB settings for small images
SMALL_WIDTH = 400


def require_cv2() -> Any:
    """``import cv2``, or a ConfigError naming the extra that installs it."""
    try:
        import cv2
    except ImportError as exc:
        raise ConfigError(
            f"posestream=slam needs OpenCV, which is not installed ({exc}): pip install 'livepose[slam]'"
        ) from None
    return cv2


@dataclass
class FrameFeatures:
    """What the SLAM keeps of one frame.

    Attributes:
        index: the frame's index in the dataset.
        uv: (N, 2) float32 keypoint pixels (at the tracking resolution).
        descriptors: (N, 32) uint8 ORB descriptors.
        points: (N, 3) float64 keypoints back-projected into the camera (metres).
        thumb: (h, w) float32 zero-mean, unit-norm small blurry image.
        depth_valid: fraction of pixels with a valid depth.
    """

    index: int
    uv: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    thumb: np.ndarray
    depth_valid: float
    response: Optional[np.ndarray] = None  # (N,) corner strength (ORB's Harris score)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def similarity(self, other: "FrameFeatures") -> float:
        """Normalised cross-correlation of the small blurry images (1 = identical)."""
        if self.thumb.shape != other.thumb.shape:
            return -1.0
        return float(np.sum(self.thumb * other.thumb))


class FeatureExtractor:
    """ORB keypoints with depth, for frames of one size.

    Args:
        n_features: ORB's keypoint budget.
        max_width: frames wider than this are downscaled for feature extraction (speed).
        depth_min, depth_max: keypoints with depth outside this range (metres) are dropped.
        depth_edge: relative depth spread in the 3x3 neighbourhood above which a keypoint
            lies on a depth edge and is dropped.
    """

    def __init__(self, n_features: int = 600, max_width: int = 640, depth_min: float = 0.1, depth_max: float = 6.0,
                 depth_edge: float = 0.05):
        cv2 = require_cv2()
        self._cv2 = cv2
        self.n_features = int(n_features)
        self._orb: dict[bool, Any] = {}
        self.max_width = int(max_width)
        self.depth_min, self.depth_max, self.depth_edge = float(depth_min), float(depth_max), float(depth_edge)

    def orb_for(self, width: int) -> Any:
        """ORB for frames of this width: below SMALL_WIDTH pixels, a smaller patch, fewer pyramid
        levels and a lower corner threshold (else a 160-pixel frame keeps a few dozen keypoints)."""
        small = width < SMALL_WIDTH
        if small not in self._orb:
            patch, levels, fast = (15, 4, 10) if small else (31, 8, 20)
            self._orb[small] = self._cv2.ORB_create(nfeatures=self.n_features, scaleFactor=1.2, nlevels=levels,
                                                    edgeThreshold=patch, patchSize=patch, fastThreshold=fast)
        return self._orb[small]

    def scale_for(self, width: int) -> float:
        """The factor frames of this width are resized by (<= 1)."""
        return min(1.0, self.max_width / float(width))

    def extract(self, index: int, image: np.ndarray, depth: np.ndarray, K: np.ndarray) -> FrameFeatures:
        """Features of one frame: RGB uint8 (H, W, 3), depth (H, W) metres (0 = invalid), K (3, 3)."""
        cv2 = self._cv2
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) if image.ndim == 3 else np.asarray(image, np.uint8)
        depth = np.asarray(depth, dtype=np.float32)
        s = self.scale_for(gray.shape[1])
        if s < 1.0:
            size = (max(8, int(round(gray.shape[1] * s))), max(8, int(round(gray.shape[0] * s))))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            K = K.copy()
            K[0, :] *= size[0] / image.shape[1]
            K[1, :] *= size[1] / image.shape[0]
        valid_depth = np.isfinite(depth) & (depth > self.depth_min) & (depth < self.depth_max)
        d = np.where(valid_depth, depth, 0.0).astype(np.float32)
        kernel = np.ones((5, 5), np.uint8)
        hi = cv2.dilate(d, kernel)
        lo = cv2.erode(np.where(valid_depth, d, np.float32(1e9)).astype(np.float32), kernel)
        # only look for keypoints where a depth is near: the budget is not spent on the sky or holes
        mask = (hi > 0).astype(np.uint8) * 255
        keypoints, descriptors = self.orb_for(gray.shape[1]).detectAndCompute(gray, mask)
        if descriptors is None or not keypoints:
            uv = np.zeros((0, 2), np.float32)
            descriptors = np.zeros((0, 32), np.uint8)
            response = np.zeros(0, np.float32)
        else:
            uv = np.array([k.pt for k in keypoints], dtype=np.float32)
            response = np.array([k.response for k in keypoints], dtype=np.float32)
        z = np.zeros(len(uv), np.float32)
        keep = np.zeros(len(uv), bool)
        if len(uv):
            px = np.clip(np.round(uv).astype(np.int64), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
            zc, zh, zl = d[px[:, 1], px[:, 0]], hi[px[:, 1], px[:, 0]], lo[px[:, 1], px[:, 0]]
            # a keypoint in a small depth hole (sensor grid lines) takes its smooth neighbourhood's depth
            z = np.where(zc > 0, zc, 0.5 * (zh + zl))
            keep = (zh > 0) & (zh - zl < self.depth_edge * np.maximum(z, 1e-6))
        uv, descriptors, z, response = uv[keep], descriptors[keep], z[keep], response[keep]
        thumb_h = max(2, int(round(THUMB_WIDTH * gray.shape[0] / gray.shape[1])))
        thumb = cv2.resize(gray, (THUMB_WIDTH, thumb_h), interpolation=cv2.INTER_AREA).astype(np.float32)
        thumb = cv2.GaussianBlur(thumb, (0, 0), 1.0)
        thumb -= thumb.mean()
        thumb /= max(float(np.linalg.norm(thumb)), 1e-6)
        return FrameFeatures(
            index=int(index), uv=uv, descriptors=np.ascontiguousarray(descriptors), points=backproject(uv, z, K),
            thumb=thumb, depth_valid=float(valid_depth.mean()), response=response,
        )


_MATCHER: dict[str, Any] = {}


def match_features(a: FrameFeatures, b: FrameFeatures, max_distance: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Each of a's descriptors to its nearest of b's (Hamming), if within ``max_distance``:
    (ia, ib) index arrays of equal length.

    No cross-check: it doubles the cost and the RANSAC fit removes the wrong matches anyway
    (measured on the hololens sample: the same accuracy).
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cv2 = require_cv2()
    matcher = _MATCHER.get("bf")
    if matcher is None:
        matcher = _MATCHER["bf"] = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    matches = matcher.match(a.descriptors, b.descriptors)
    if not matches:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    m = np.array([(x.queryIdx, x.trainIdx, x.distance) for x in matches], dtype=np.float64)
    keep = m[:, 2] <= max_distance
    return m[keep, 0].astype(np.int64), m[keep, 1].astype(np.int64)
