"""Training scenes from any registered dataset, as resized, cached frames.

The harness is fed by methods; this module gives them the common part: open a list of
scenes from dataset config nodes (``{name: synthetic, seed: 3}``, ``{name: dvmvs,
root: DIR}`` ...), read each frame once at the training resolution (intrinsics scaled
with it) and keep it in memory, and split scenes into train / validation.
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np

from livepose.core.datasets.base import Dataset, intrinsics_for_size
from livepose.core.datasets.io import resize_depth, resize_rgb
from livepose.core.errors import ConfigError
from livepose.core.interfaces import pose_is_valid

__all__ = ["TrainFrame", "SceneCache", "open_scenes", "scene_configs", "split_scenes", "expand_splits", "FrameBudget",
           "frame_budget"]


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


class FrameBudget:
    """The bytes of decoded training frames kept in memory, over every :class:`SceneCache` (least recently used out).

    WHY: the CPU recipes keep every frame of a few small scenes; ScanNet's 1,201 training
    scenes at 256x320 would need some 300 GB. Beyond the budget the least recently used
    frames are dropped and decoded again when asked for (the same values: training is
    unchanged, only slower). ``limit_bytes=None``: keep everything.
    """

    def __init__(self, limit_bytes: Optional[int] = None) -> None:
        self.limit_bytes = limit_bytes
        self.bytes = 0
        self._order: "OrderedDict[tuple[int, int], tuple[SceneCache, int]]" = OrderedDict()

    def touch(self, cache: "SceneCache", index: int, nbytes: int, new: bool) -> None:
        key = (id(cache), index)
        if new:
            self.bytes += nbytes
            self._order[key] = (cache, nbytes)
        else:
            self._order.move_to_end(key)
        while self.limit_bytes is not None and self.bytes > self.limit_bytes and len(self._order) > 1:
            (_, old_index), (old_cache, old_bytes) = self._order.popitem(last=False)
            old_cache._cache.pop(old_index, None)
            self.bytes -= old_bytes


_BUDGET = FrameBudget(None)


@contextlib.contextmanager
def frame_budget(megabytes: Optional[float]) -> Iterator[FrameBudget]:
    """Inside: the SceneCaches made keep at most ``megabytes`` of decoded frames (None = no limit)."""
    global _BUDGET
    import math

    if megabytes is not None and (isinstance(megabytes, bool) or not isinstance(megabytes, (int, float))
                                  or not math.isfinite(megabytes) or not megabytes > 0):
        raise ConfigError(f"data.cache_mb: expected a number > 0 or null, got {megabytes!r}")
    previous = _BUDGET
    _BUDGET = FrameBudget(None if megabytes is None else int(float(megabytes) * 2**20))
    try:
        yield _BUDGET
    finally:
        _BUDGET = previous


class SceneCache:
    """Frames of one dataset at ``size`` = (h, w), decoded on first use and then kept.

    Only frames with a finite ground-truth pose and depth are usable (``valid_indices``).
    What is kept is bounded by the :func:`frame_budget` in force when the cache was made
    (``data.cache_mb`` of ``livepose train``).
    """

    def __init__(self, dataset: Dataset, size: tuple[int, int], stride: int = 1) -> None:
        self.dataset = dataset
        self.size = (int(size[0]), int(size[1]))
        poses = np.asarray(dataset.gt_poses, dtype=np.float64)
        self.poses = poses
        self.valid_indices = [i for i in range(0, len(dataset), max(1, int(stride))) if pose_is_valid(poses[i])]
        self._cache: dict[int, TrainFrame] = {}
        self._budget = _BUDGET

    @property
    def name(self) -> str:
        return f"{self.dataset.name}:{self.dataset.scene}"

    def __len__(self) -> int:
        return len(self.valid_indices)

    def frame(self, index: int) -> TrainFrame:
        """The frame with dataset index ``index`` (not a position in ``valid_indices``)."""
        hit = self._cache.get(index)
        if hit is not None:
            self._budget.touch(self, index, 0, new=False)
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
        self._budget.touch(self, index, out.image.nbytes + out.depth.nbytes, new=True)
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


def split_scenes(node: Any, key: str) -> list[dict]:
    """Dataset configs of every scene of a split: ``{file, root, dataset}`` -> ``[{**dataset, root: root/scene, scene}]``.

    ``file`` is a split file (one scene folder name a line, see ``livepose split``) or a
    shipped split's name; ``root`` the folder holding the scenes (each must be a folder
    under it); ``dataset`` the reader's node (``{name: scannet}``, default). ``key`` names
    the node in errors (``data.train_split``).
    """
    from pathlib import Path

    from livepose.core.commands.split import read_split, split_path
    from livepose.core.config import to_plain

    value = to_plain(node)
    if value is None:
        return []
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: expected {{file: SPLIT, root: DIR, dataset: {{name: scannet}}}}, got {value!r:.80}")
    unknown = sorted(set(value) - {"file", "root", "dataset"})
    if unknown:
        raise ConfigError(f"{key}: unknown key(s) {', '.join(unknown)}; valid keys: dataset, file, root")
    if not value.get("file") or not value.get("root"):
        raise ConfigError(f"{key}: needs file (a split file or a shipped split's name) and root (the folder of the scenes)")
    dataset = dict(value.get("dataset") or {"name": "scannet"})
    if "name" not in dataset:
        raise ConfigError(f"{key}.dataset: expected a dataset node with a name (e.g. {{name: scannet}}), got {dataset!r}")
    root = Path(str(value["root"]))
    names = read_split(split_path(str(value["file"])), root)
    return [{**dataset, "root": str(root / name), "scene": name} for name in names]


def expand_splits(cfg: Any) -> Any:
    """``cfg`` with ``data.train_split`` / ``data.val_split`` appended to ``data.train_scenes`` / ``val_scenes``.

    The recipes read only the scene lists, so a split works for every method. Returns
    ``cfg`` itself when neither split is set, else a copy.
    """
    from omegaconf import OmegaConf

    from livepose.core.config import get

    extra = {which: split_scenes(get(cfg, f"data.{which}_split"), f"data.{which}_split") for which in ("train", "val")}
    if not any(extra.values()):
        return cfg
    import copy

    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True)) if OmegaConf.is_config(cfg) else copy.deepcopy(dict(cfg))
    for which, scenes in extra.items():
        if scenes:
            listed = scene_configs(get(out, f"data.{which}_scenes"))
            if OmegaConf.is_config(out):
                OmegaConf.update(out, f"data.{which}_scenes", listed + scenes, merge=False)
            else:
                out.setdefault("data", {})[f"{which}_scenes"] = listed + scenes
    return out
