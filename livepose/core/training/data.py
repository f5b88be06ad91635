"""Training scenes from any registered dataset, as resized, cached frames.

The harness is fed by methods; this module gives them the common part: open a list of
scenes from dataset config nodes (``{name: synthetic, seed: 3}``, ``{name: dvmvs,
root: DIR}`` ...), read each frame once at the training resolution (intrinsics scaled
with it) and keep it in memory, and split scenes into train / validation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from livepose.core.datasets.base import Dataset, intrinsics_for_size
from livepose.core.datasets.io import resize_depth, resize_rgb
from livepose.core.errors import ConfigError
from livepose.core.interfaces import pose_is_valid

__all__ = ["TrainFrame", "SceneCache", "open_scenes", "scene_configs"]


@dataclass
class TrainFrame:
    """One frame at training resolution.

    Attributes:
        image: (h, w, 3) uint8 RGB. depth: (h, w) float32 metres, 0 = invalid.
        intrinsics: (3, 3) for (h, w). pose: (4, 4) ground-truth camera-to-world
            (metres, OpenCV axes). index: the frame's index in its dataset.
    """

    image: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    pose: np.ndarray
    index: int


class SceneCache:
    """Frames of one dataset at ``size`` = (h, w), decoded on first use and then kept.

    Only frames with a finite ground-truth pose and depth are usable (``valid_indices``).
    """

    def __init__(self, dataset: Dataset, size: tuple[int, int], stride: int = 1) -> None:
        self.dataset = dataset
        self.size = (int(size[0]), int(size[1]))
        poses = np.asarray(dataset.gt_poses, dtype=np.float64)
        self.poses = poses
        self.valid_indices = [i for i in range(0, len(dataset), max(1, int(stride))) if pose_is_valid(poses[i])]
        self._cache: dict[int, TrainFrame] = {}

    @property
    def name(self) -> str:
        return f"{self.dataset.name}:{self.dataset.scene}"

    def __len__(self) -> int:
        return len(self.valid_indices)

    def frame(self, index: int) -> TrainFrame:
        """The frame with dataset index ``index`` (not a position in ``valid_indices``)."""
        hit = self._cache.get(index)
        if hit is not None:
            return hit
        f = self.dataset.frame(index)
        if f.depth is None:
            raise ConfigError(f"{self.name}: frame {index} ({f.name}) has no depth; training needs depth")
        src = (f.height, f.width)
        image = resize_rgb(f.image, self.size)
        depth = resize_depth(np.asarray(f.depth, dtype=np.float32), self.size)
        k = intrinsics_for_size(f.intrinsics, src, self.size)
        out = TrainFrame(image, depth.astype(np.float32), k, self.poses[index].copy(), index)
        self._cache[index] = out
        return out


def scene_configs(node: Any) -> list[dict]:
    """A list of dataset config dicts from ``train.data.train_scenes`` / ``val_scenes``."""
    from livepose.core.config import to_plain

    value = to_plain(node)
    if value is None:
        return []
    if isinstance(value, Mapping):
        value = [value]
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise ConfigError(f"train.data scenes: expected a list of dataset configs, got {value!r}")
    out = []
    for i, item in enumerate(value):
        if not isinstance(item, Mapping) or "name" not in item:
            raise ConfigError(f"train.data scenes[{i}]: expected a dataset config with a 'name' (e.g. {{name: synthetic}}), got {item!r}")
        out.append(dict(item))
    return out


def open_scenes(configs: Sequence[Mapping[str, Any]], size: tuple[int, int], stride: int = 1,
                max_frames: Optional[int] = None) -> list[SceneCache]:
    """Open each dataset config through the dataset registry and wrap it in a :class:`SceneCache`."""
    from livepose.core.datasets import open_dataset

    scenes = []
    for cfg in configs:
        cache = SceneCache(open_dataset(dict(cfg)), size, stride)
        if max_frames:
            cache.valid_indices = cache.valid_indices[: int(max_frames)]
        if len(cache) < 2:
            raise ConfigError(f"training scene {cfg}: needs at least 2 frames with valid poses, has {len(cache)}")
        scenes.append(cache)
    return scenes
