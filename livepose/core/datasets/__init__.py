"""Dataset readers (``dataset=``): frames in capture order, read lazily.

Each reader is registered as a :class:`~livepose.core.specs.DatasetSpec` by the core
plugin; a third-party plugin adds its own through ``register_datasets``.
"""

from __future__ import annotations

from typing import Any

from livepose.core.datasets.base import Dataset

__all__ = ["Dataset", "dataset_specs", "open_dataset"]


def _open_dvmvs(cfg: Any) -> Dataset:
    from livepose.core.datasets.dvmvs import open_dvmvs

    return open_dvmvs(cfg)


def _open_synthetic(cfg: Any) -> Dataset:
    from livepose.core.datasets.synthetic import open_synthetic

    return open_synthetic(cfg)


def _open_scannet(cfg: Any) -> Dataset:
    from livepose.core.datasets.scannet import open_scannet

    return open_scannet(cfg)


def _open_tum(cfg: Any) -> Dataset:
    from livepose.core.datasets.tum import open_tum

    return open_tum(cfg)


def _open_sevenscenes(cfg: Any) -> Dataset:
    from livepose.core.datasets.sevenscenes import open_sevenscenes

    return open_sevenscenes(cfg)


def dataset_specs() -> list:
    """The core datasets' :class:`~livepose.core.specs.DatasetSpec` list."""
    from livepose.core.specs import DatasetSpec

    return [
        DatasetSpec("synthetic", "procedural textured rooms rendered with Open3D raycasting: exact depth, poses, mesh", _open_synthetic),
        DatasetSpec("dvmvs", "DeepVideoMVS scene folder: K.txt, poses.txt, images/*.png, depth/*.png (mm)", _open_dvmvs),
        DatasetSpec("scannet", "ScanNet SensReader export: color/*.jpg, depth/*.png (mm), pose/*.txt (-inf = lost), intrinsic/", _open_scannet),
        DatasetSpec("tum", "TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt (timestamps associated, depth / 5000)", _open_tum),
        DatasetSpec("sevenscenes", "7-Scenes (tsdf-fusion layout): frame-XXXXXX.color/.depth/.pose, camera-intrinsics.txt", _open_sevenscenes),
    ]


def open_dataset(cfg: Any) -> Dataset:
    """Open the dataset that the composed ``dataset`` config node names (``cfg.name``)."""
    from livepose.core.config import get
    from livepose.core.errors import ConfigError
    from livepose.core.plugins import get_dataset

    name = get(cfg, "name")
    if not name:
        raise ConfigError("dataset.name is missing: pick one with dataset=<name>")
    return get_dataset(str(name)).open(cfg)
