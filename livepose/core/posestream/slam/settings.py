"""The SLAM pose stream's settings (``configs/posestream/slam.yaml``), checked once."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

from livepose.core.errors import ConfigError

__all__ = ["SlamSettings", "settings_from_config", "ANCHORS", "STREAM_KEYS"]

ANCHORS = ("gt_first_frame", "identity")

#: config keys that belong to the stream wrapper, not to the SLAM algorithm (not in the cache key)
STREAM_KEYS = ("name", "cache", "cache_dir", "progress")


@dataclass(frozen=True)
class SlamSettings:
    """Every knob of :class:`~livepose.core.posestream.slam.system.SlamSystem` (docs/slam.md).

    The defaults are the ones measured on the hololens sample and the synthetic rooms.
    """

    # world frame: frame 0's ground-truth pose (so metrics compare) or the identity
    anchor: str = "gt_first_frame"
    # features (OpenCV ORB) and the robust rigid fit
    n_features: int = 1000
    max_width: int = 640  # wider frames are downscaled for features and dense odometry
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0
    ransac_threshold_m: float = 0.04
    ransac_iterations: int = 128
    min_inliers: int = 20
    # dense RGB-D odometry (Open3D) refining each frame-to-frame fit
    dense: bool = True
    dense_width: int = 160
    dense_max_correction_m: float = 0.05
    dense_max_correction_deg: float = 3.0
    # chunks (local optimisation) and keyframes
    chunk_size: int = 11
    local_pairs: int = 2  # fit every 2nd chunk frame (and the last) to the chunk's keyframe; 1: every frame, 0: none
    # keyframe candidates for loop closure, each bounded
    recent_keyframes: int = 2
    nearby_keyframes: int = 3
    nearby_radius_m: float = 2.0
    nearby_angle_deg: float = 60.0
    similar_keyframes: int = 3
    similar_min: float = 0.3
    loop_min_inliers: int = 30
    loop_prune_m: float = 0.1
    # issuing
    reissue_m: float = 0.01
    reissue_deg: float = 0.5
    # lost tracking
    recover_lost: int = 30  # lost frames kept to re-register when tracking resumes
    reinit_after: int = 30  # after this many lost frames in a row a new map segment starts (0: never)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_POSITIVE_INT = ("n_features", "max_width", "ransac_iterations", "min_inliers", "dense_width", "loop_min_inliers")
_NON_NEGATIVE_INT = ("local_pairs", "recent_keyframes", "nearby_keyframes", "similar_keyframes", "recover_lost", "reinit_after", "seed")
_POSITIVE_FLOAT = ("depth_max_m", "ransac_threshold_m", "dense_max_correction_m", "dense_max_correction_deg",
                   "nearby_radius_m", "nearby_angle_deg", "loop_prune_m")
_NON_NEGATIVE_FLOAT = ("depth_min_m", "reissue_m", "reissue_deg")
#: sanity bounds (a value above them is a typo, and would only make the SLAM crawl or exhaust memory)
_AT_MOST = {"ransac_iterations": 100_000, "n_features": 100_000, "chunk_size": 1000, "dense_width": 4096,
            "max_width": 16384, "recover_lost": 10_000}


def settings_from_config(cfg: Mapping[str, Any]) -> SlamSettings:
    """Check the composed ``posestream`` node (plain dict) and build the settings.

    Raises ConfigError naming the ``posestream.<key>`` at fault.
    """
    known = {f.name for f in fields(SlamSettings)}
    unknown = sorted(set(cfg) - known - set(STREAM_KEYS))
    if unknown:
        raise ConfigError(f"posestream=slam: unknown keys {unknown}; known: {sorted(known | set(STREAM_KEYS))}")
    values: dict[str, Any] = {}
    for f in fields(SlamSettings):
        if f.name not in cfg or cfg[f.name] is None:
            continue
        v = cfg[f.name]
        key = f"posestream.{f.name}"
        if f.name == "anchor":
            if v not in ANCHORS:
                raise ConfigError(f"{key}: expected one of {list(ANCHORS)}, got {v!r}")
        elif f.type in ("bool", bool):
            if not isinstance(v, bool):
                raise ConfigError(f"{key}: expected true or false, got {v!r}")
        elif f.name in _POSITIVE_INT or f.name in _NON_NEGATIVE_INT or f.name == "chunk_size":
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{key}: expected an integer, got {v!r}")
            low = 1 if f.name in _POSITIVE_INT else 2 if f.name == "chunk_size" else 0
            if v < low:
                raise ConfigError(f"{key}: expected an integer >= {low}, got {v}")
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or v in (float("inf"), float("-inf")):
                raise ConfigError(f"{key}: expected a finite number, got {v!r}")
            v = float(v)
            if f.name in _POSITIVE_FLOAT and v <= 0:
                raise ConfigError(f"{key}: expected a number > 0, got {v}")
            if f.name in _NON_NEGATIVE_FLOAT and v < 0:
                raise ConfigError(f"{key}: expected a number >= 0, got {v}")
        values[f.name] = v
    s = SlamSettings(**values)
    if s.depth_min_m >= s.depth_max_m:
        raise ConfigError(f"posestream.depth_min_m ({s.depth_min_m}) must be below posestream.depth_max_m ({s.depth_max_m})")
    for key, most in _AT_MOST.items():
        if getattr(s, key) > most:
            raise ConfigError(f"posestream.{key}: expected at most {most}, got {getattr(s, key)}")
    if s.similar_min > 1.0:
        raise ConfigError(f"posestream.similar_min: a correlation, expected at most 1, got {s.similar_min}")
    return s
