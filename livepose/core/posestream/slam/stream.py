"""``posestream=slam``: the SLAM system as an online pose stream of a dataset.

Step t reads frame t (RGB + depth), gives it to the :class:`SlamSystem` and returns what
the SLAM issued at t. The last step stores the whole stream in the cache (see
:mod:`.cache`); a stream found there is replayed step by step instead, estimate for
estimate identical, with the timing figures of the run that computed it.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream.online import OnlinePoseStream
from livepose.core.posestream.slam.settings import SlamSettings, settings_from_config

__all__ = ["SlamStream", "make_slam", "DEFAULT_CACHE_DIR"]

log = logging.getLogger("livepose.slam")

DEFAULT_CACHE_DIR = "~/.cache/livepose/slam"


def _anchor(dataset: Any, settings: SlamSettings) -> np.ndarray:
    """Frame 0's ground-truth pose (anchor=gt_first_frame) or the identity: the only ground truth the SLAM reads."""
    if settings.anchor == "identity":
        return np.eye(4)
    gt0 = np.asarray(dataset.gt_poses[0], dtype=np.float64)
    if gt0.shape != (4, 4) or not np.isfinite(gt0).all():
        raise ConfigError(
            f"posestream.anchor=gt_first_frame: {dataset.describe()} has no valid ground-truth pose for frame 0; "
            "use posestream.anchor=identity"
        )
    return gt0


class SlamStream(OnlinePoseStream):
    """The SLAM pose stream of one dataset (computed, or replayed from the cache).

    Args:
        dataset: a :class:`~livepose.core.datasets.base.Dataset` with depth.
        settings: the SLAM's knobs.
        cache_dir: where computed streams are stored and looked up; None disables the cache.
    """

    def __init__(self, dataset: Any, settings: SlamSettings, cache_dir: Optional[Path] = None):
        super().__init__(len(dataset), {"posestream": "slam", "settings": settings.to_dict()})
        self.dataset = dataset
        self.settings = settings
        self.anchor = _anchor(dataset, settings)
        self.cache_dir = cache_dir
        self.cache_file: Optional[Path] = None
        self._key: Optional[dict] = None
        self._replay: Optional[dict[int, dict[int, np.ndarray]]] = None
        self.system = None
        self.read_s = 0.0
        self.slam_s = 0.0
        self.cpu_s = 0.0
        if cache_dir is not None:
            from livepose.core.posestream.slam.cache import cache_key, cache_path, load_cached

            self._key = cache_key(dataset, settings.to_dict())
            self.cache_file = cache_path(cache_dir, self._key)
            hit = load_cached(self.cache_file, self._key)
            if hit is not None:
                stream, meta = hit
                self._replay = {}
                for t, poses in stream.events():
                    self._replay[t] = poses
                self.meta.update(meta, cache="hit", cache_file=str(self.cache_file))
                log.info("posestream=slam: replaying %s", self.cache_file)
        if self._replay is None:
            from livepose.core.posestream.slam.system import SlamSystem

            self.system = SlamSystem(settings, self.anchor)
            self.meta["cache"] = "computed" if cache_dir is not None else "off"

    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def status(self) -> dict[str, Any]:
        """Figures for a progress bar: loop closures accepted, frames lost (no ground truth involved)."""
        if self.system is None:
            return {"loops": self.meta.get("n_loops", 0), "lost": self.meta.get("n_lost", 0), "cache": "hit"}
        st = self.system.stats()
        return {"loops": st["n_loops"], "lost": st["n_lost"]}

    def _compute(self, t: int) -> dict[int, np.ndarray]:
        if self._replay is not None:
            return self._replay.get(t, {})
        w0, c0 = time.perf_counter(), time.process_time()
        frame = self.dataset[t]
        w1 = time.perf_counter()
        if frame.depth is None:
            raise DataFormatError(f"posestream=slam: {self.dataset.describe()} frame {t} ({frame.name}) has no depth image")
        depth = np.asarray(frame.depth, dtype=np.float32)
        if depth.shape != frame.image.shape[:2]:
            raise DataFormatError(
                f"posestream=slam: {self.dataset.describe()} frame {t} ({frame.name}): depth {depth.shape[1]}x{depth.shape[0]} "
                f"is not the size of the colour image {frame.width}x{frame.height}"
            )
        out = self.system.process(t, frame.image, depth, frame.intrinsics, last=(t == self._n_total - 1))
        w2 = time.perf_counter()
        self.read_s += w1 - w0
        self.slam_s += w2 - w1
        self.cpu_s += time.process_time() - c0
        return out

    def _completed(self) -> None:
        if self.system is not None:
            self._finish()

    def _finish(self) -> None:
        """Record the run's figures in meta and store the stream in the cache."""
        n = max(self._n_total, 1)
        self.meta.update(self.system.stats())
        self.meta.update(
            ms_per_frame=1000.0 * (self.read_s + self.slam_s) / n,
            ms_per_frame_slam=1000.0 * self.slam_s / n,
            ms_per_frame_read=1000.0 * self.read_s / n,
            cpu_ms_per_frame=1000.0 * self.cpu_s / n,
            load_avg_1m=os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        )
        log.info(
            "posestream=slam on %s: %.1f ms/frame (%.1f reading frames), %d loop closures, %d frames lost, %d keyframes",
            self.dataset.describe(), self.meta["ms_per_frame"], self.meta["ms_per_frame_read"],
            self.meta["n_loops"], self.meta["n_lost"], self.meta["n_keyframes"],
        )
        if self.cache_file is not None and self._key is not None:
            from livepose.core.posestream.slam.cache import store_cached

            keep = {k: v for k, v in self.meta.items() if k not in ("cache", "cache_file")}
            path = store_cached(self.cache_file, self._key, self.issued_so_far(), keep)
            if path is not None:
                self.meta["cache_file"] = str(path)


def make_slam(cfg: Any, dataset: Any) -> SlamStream:
    """``posestream=slam``: the online SLAM on ``dataset`` (which must have depth)."""
    from livepose.core.datasets.io import plain_config

    c = plain_config(cfg)
    settings = settings_from_config(c)
    if not getattr(dataset, "has_depth", False):
        raise ConfigError(f"posestream=slam needs depth images, but dataset {dataset.describe()} has none (an RGB-D dataset is needed)")
    if len(dataset) < 1:
        raise ConfigError(f"posestream=slam: dataset {dataset.describe()} has no frames")
    use_cache = c.get("cache", True)
    if not isinstance(use_cache, bool):
        raise ConfigError(f"posestream.cache: expected true or false, got {use_cache!r}")
    cache_dir = None
    if use_cache:
        value = c.get("cache_dir") or DEFAULT_CACHE_DIR
        cache_dir = Path(os.path.expanduser(str(value)))
        if not cache_dir.is_absolute():
            cache_dir = Path.cwd() / cache_dir
    return SlamStream(dataset, settings, cache_dir)
