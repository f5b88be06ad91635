"""The dataset contract: frames in capture order, read lazily."""

from __future__ import annotations

import abc
from typing import Iterator, Optional

import numpy as np

from livepose.core.interfaces import Frame


class Dataset(abc.ABC):
    """One scene (sequence) of a dataset.

    Frames are indexed 0..N-1 in capture order; pose streams refer to these indices.
    Implementations read images on demand in :meth:`frame` (never all up front).
    """

    #: registry name of the reader (``dvmvs``, ``scannet`` ...)
    name: str = ""
    #: scene identifier, written to metrics.json
    scene: str = ""

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @abc.abstractmethod
    def frame(self, index: int) -> Frame:
        """Read frame ``index`` (0-based, capture order): RGB uint8 (H, W, 3), depth in
        metres float32 (H, W) with 0 = invalid (or None), intrinsics (3, 3) for that size,
        ground-truth pose (4, 4 camera-to-world, metres, OpenCV axes; non-finite = invalid)."""

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        """Depth (H, W) float32 metres (0 = invalid; None without depth) and the (3, 3)
        intrinsics of frame ``index``: what :meth:`frame` returns for them.

        For readers that need no colour (the live ground truth): a dataset may override
        it to skip decoding the RGB image; this default reads the whole frame.
        """
        f = self.frame(index)
        return f.depth, f.intrinsics

    @property
    @abc.abstractmethod
    def gt_poses(self) -> np.ndarray:
        """(N, 4, 4) ground-truth camera-to-world poses, non-finite rows where unknown.

        Cheap: read without decoding images (pose streams are simulated from it).
        """

    @property
    def has_depth(self) -> bool:
        """True when frames carry depth (needed by rgbd and the live ground truth)."""
        return True

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of every frame."""
        f = self.frame(0)
        return f.height, f.width

    def gt_mesh(self):  # -> Optional[trimesh.Trimesh]
        """The full ground-truth mesh when the dataset has one (synthetic does), else None."""
        return None

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.name} scene {self.scene!r}: frame {index} out of range 0..{len(self) - 1}")
        return self.frame(index)

    def describe(self) -> str:
        h, w = self.image_size
        return f"{self.name}:{self.scene} ({len(self)} frames, {w}x{h})"


class PreloadedDataset(Dataset):
    """A dataset whose poses and image size are read when it is opened (every reader here).

    Subclasses set ``self._poses`` ((N, 4, 4) camera-to-world, NaN rows where unknown)
    and ``self._hw`` ((height, width) of every frame) in ``__init__``; the frame count is
    the number of poses, which each reader checks against its image list.
    """

    _poses: np.ndarray
    _hw: tuple[int, int]

    def __len__(self) -> int:
        return int(self._poses.shape[0])

    @property
    def gt_poses(self) -> np.ndarray:
        return self._poses.copy()

    @property
    def image_size(self) -> tuple[int, int]:
        return self._hw


def intrinsics_for_size(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """Scale a (3, 3) pinhole matrix from image size ``src_hw`` to ``dst_hw`` (height, width)."""
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def optional_gt(poses: Optional[np.ndarray], n: int) -> np.ndarray:
    if poses is None:
        return np.full((n, 4, 4), np.nan)
    return poses
