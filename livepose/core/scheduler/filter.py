"""The update filter's settings (``filter=``) and the pose distances it uses.

All poses are 4x4 camera-to-world matrices in metres with OpenCV camera axes; a pose
with a non-finite coefficient means SLAM lost tracking for that frame.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional

import numpy as np

from livepose.core.errors import ConfigError

__all__ = ["FilterConfig", "centre_distance", "rotation_angle", "view_distance"]


@dataclass(frozen=True)
class FilterConfig:
    """When a frame becomes a keyframe, when keyframes form a bundle, when a bundle is updated.

    Attributes:
        keyframe_translation_m: a frame is a keyframe when its camera centre moved at
            least this far from the previous keyframe's ...
        keyframe_rotation_deg: ... or its viewing direction turned at least this much.
        bundle_size: keyframes per bundle; a bundle is integrated when it is full.
        update_threshold_m: a bundle is updated once the summed per-view distance between
            the poses it was integrated with and the current estimates reaches this.
        rotation_weight_m_per_rad: metres charged per radian of rotation change in that
            distance (0 = camera centres only, as in the paper).
        max_updates_per_step: at most this many updates are applied per time step (largest
            distance first), the others wait for a later step; ``None`` = no limit.
    """

    keyframe_translation_m: float = 0.1
    keyframe_rotation_deg: float = 15.0
    bundle_size: int = 9
    update_threshold_m: float = 0.45
    rotation_weight_m_per_rad: float = 0.0
    max_updates_per_step: Optional[int] = None

    def __post_init__(self) -> None:
        def bad(field: str, expected: str) -> ConfigError:
            return ConfigError(f"filter.{field}: expected {expected}, got {getattr(self, field)!r}")

        for name in ("keyframe_translation_m", "keyframe_rotation_deg", "update_threshold_m", "rotation_weight_m_per_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise bad(name, "a finite number >= 0")
        if isinstance(self.bundle_size, bool) or not isinstance(self.bundle_size, int) or self.bundle_size < 1:
            raise bad("bundle_size", "an integer >= 1")
        cap = self.max_updates_per_step
        if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 0):
            raise bad("max_updates_per_step", "null (no limit) or an integer >= 0")

    @classmethod
    def from_cfg(cls, cfg: Any) -> "FilterConfig":
        """Build from a ``filter`` config node, a plain dict or a FilterConfig.

        Unknown keys are an error (a misspelled setting would silently keep its default).
        """
        if cfg is None:
            return cls()
        if isinstance(cfg, FilterConfig):
            return cfg
        from livepose.core.config import to_plain

        plain = to_plain(cfg)
        if not isinstance(plain, Mapping):
            raise ConfigError(f"filter: expected a mapping of settings, got {plain!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(plain) - known - {"name"})
        if unknown:
            raise ConfigError(f"filter: unknown setting(s) {unknown}; known settings: {sorted(known)}")
        return cls(**{k: v for k, v in plain.items() if k in known})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def centre_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance in metres between the camera centres of two camera-to-world poses (4, 4)."""
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in radians of the relative rotation between two camera-to-world poses (4, 4)."""
    rel = a[:3, :3].T @ b[:3, :3]
    cos = (np.trace(rel) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, cos))))


def view_distance(a: np.ndarray, b: np.ndarray, rotation_weight_m_per_rad: float = 0.0) -> float:
    """One view's update distance: centre distance (m) + weight * rotation angle (rad)."""
    d = centre_distance(a, b)
    if rotation_weight_m_per_rad:
        d += rotation_weight_m_per_rad * rotation_angle(a, b)
    return d
