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


def dataset_specs() -> list:
    """The core datasets' :class:`~livepose.core.specs.DatasetSpec` list."""
    from livepose.core.specs import DatasetSpec

    return [
        DatasetSpec("synthetic", "procedural textured rooms rendered with Open3D raycasting: exact depth, poses, mesh", _open_synthetic),
        DatasetSpec("dvmvs", "DeepVideoMVS scene folder: K.txt, poses.txt, images/*.png, depth/*.png (mm)", _open_dvmvs),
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
