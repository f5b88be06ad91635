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


def _open_strayscanner(cfg: Any) -> Dataset:
    from livepose.core.datasets.strayscanner import open_strayscanner

    return open_strayscanner(cfg)


def _open_record3d(cfg: Any) -> Dataset:
    from livepose.core.datasets.record3d import open_record3d

    return open_record3d(cfg)


def _open_colmap(cfg: Any) -> Dataset:
    from livepose.core.datasets.colmap import open_colmap

    return open_colmap(cfg)


def dataset_specs() -> list:
    """The core datasets' :class:`~livepose.core.specs.DatasetSpec` list."""
    from livepose.core.specs import DatasetSpec

    return [
        DatasetSpec("synthetic", "procedural textured rooms rendered with Open3D raycasting: exact depth, poses, mesh", _open_synthetic),
        DatasetSpec("dvmvs", "DeepVideoMVS scene folder: K.txt, poses.txt, images/*.png, depth/*.png (mm)", _open_dvmvs),
        DatasetSpec("scannet", "ScanNet SensReader export: color/*.jpg, depth/*.png (mm), pose/*.txt (-inf = lost), intrinsic/", _open_scannet),
        DatasetSpec("tum", "TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt (timestamps associated, depth / 5000)", _open_tum),
        DatasetSpec("sevenscenes", "7-Scenes (tsdf-fusion layout): frame-XXXXXX.color/.depth/.pose, camera-intrinsics.txt", _open_sevenscenes),
        DatasetSpec("strayscanner", "Stray Scanner (iPhone LiDAR): rgb.mp4, depth/*.png (mm), confidence/, camera_matrix.csv, odometry.csv", _open_strayscanner),
        DatasetSpec("record3d", "Record3D (iPhone LiDAR) .r3d export or its folder: metadata JSON, rgbd/N.jpg, N.depth (LZFSE)", _open_record3d),
        DatasetSpec("colmap", "COLMAP model (sparse/0 cameras + images, .txt or .bin) and images/; no depth; dataset.scale", _open_colmap),
    ]


def open_dataset(cfg: Any, check_conventions: bool = True) -> Dataset:
    """Open the dataset that the composed ``dataset`` config node names (``cfg.name``).

    A ``poses`` node (``convention: c2w | w2c``, ``axes: opencv | opengl``, ``scale``;
    null = the format's own) is taken out before the reader sees it and re-reads the
    poses in that convention (:mod:`livepose.core.datasets.conventions`). Then the poses
    are checked: a warning with the numbers when they look world-to-camera, OpenGL-axed,
    upside down or in millimetres.
    """
    from livepose.core.config import get
    from livepose.core.datasets.conventions import apply_pose_override, check_dataset
    from livepose.core.errors import ConfigError
    from livepose.core.plugins import get_dataset

    name = get(cfg, "name")
    if not name:
        raise ConfigError("dataset.name is missing: pick one with dataset=<name>")
    reader_cfg, poses_node = _split_poses_node(cfg)
    dataset = apply_pose_override(get_dataset(str(name)).open(reader_cfg), poses_node)
    if check_conventions:
        check_dataset(dataset)
    return dataset


def _split_poses_node(cfg: Any) -> tuple[Any, Any]:
    """(the config without its ``poses`` key, the ``poses`` node or None); DictConfigs stay DictConfigs."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        if "poses" not in cfg:
            return cfg, None
        node = OmegaConf.to_container(cfg.poses, resolve=True) if OmegaConf.is_config(cfg.poses) else cfg.poses
        return OmegaConf.masked_copy(cfg, [k for k in cfg.keys() if k != "poses"]), node
    if isinstance(cfg, dict) and "poses" in cfg:
        rest = dict(cfg)
        return rest, rest.pop("poses")
    return cfg, None
