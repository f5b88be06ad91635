"""Small file readers shared by the dataset readers.

Every function raises :class:`~livepose.core.errors.DataFormatError` naming the file
and what was expected, so a broken dataset folder is diagnosed from the message alone.
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
from PIL import Image

from livepose.core.errors import ConfigError, DataFormatError


def plain_config(cfg: Any) -> dict:
    """A dataset config node (DictConfig or dict) as a plain, resolved dict; ``???`` kept."""
    from omegaconf import OmegaConf

    if cfg is None:
        return {}
    if OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    return dict(cfg)


def resolve_root(cfg: Any, reader: str, key: str = "root") -> Path:
    """The dataset folder named by ``cfg[key]``; relative paths are taken from the cwd.

    A missing value (``???`` in the yaml) or a folder that does not exist is a
    :class:`ConfigError` naming ``dataset.<key>``.
    """
    value = plain_config(cfg).get(key)
    if value in (None, "", "???"):
        raise ConfigError(f"dataset={reader}: dataset.{key} is required (the folder of the scene), e.g. dataset.{key}=/data/scene")
    path = Path(os.path.expanduser(str(value)))
    if not path.is_absolute():
        path = Path.cwd() / path
    path = path.resolve()
    if not path.is_dir():
        raise ConfigError(f"dataset={reader}: dataset.{key}={value!r} is not a folder (resolved to {path})")
    return path


def require_file(path: Path, what: str) -> Path:
    """``path`` itself, or a DataFormatError saying which file is missing and why it is needed."""
    if not path.is_file():
        raise DataFormatError(f"{path}: missing file (expected {what})")
    return path


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise DataFormatError(f"{path}: missing folder (expected {what})")
    return path


def _parse_numbers(path: Path, text: str, lineno: int, line: str, expected: str) -> np.ndarray:
    try:
        return np.array([float(tok) for tok in line.replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise DataFormatError(f"{path}:{lineno}: expected {expected}, got non-numeric text {line.strip()[:80]!r}") from None


def read_matrix(path: Path, rows: int, cols: int, what: str, allow_nonfinite: bool = False) -> np.ndarray:
    """Read a whitespace-separated ``rows`` x ``cols`` matrix (e.g. K.txt, a 4x4 pose file).

    Blank lines are ignored; a ``rows*cols`` single line is also accepted. Extra
    trailing rows are rejected (a 4x4 file with 5 rows is almost always a wrong file).
    """
    require_file(path, what)
    text = path.read_text(errors="replace")
    values: list[float] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        values.extend(_parse_numbers(path, text, lineno, line, f"{what}: {rows}x{cols} numbers").tolist())
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != rows * cols:
        raise DataFormatError(f"{path}: expected {what} as {rows}x{cols} = {rows * cols} numbers, got {arr.size}")
    arr = arr.reshape(rows, cols)
    if not allow_nonfinite and not np.all(np.isfinite(arr)):
        raise DataFormatError(f"{path}: expected finite numbers in {what}, got {arr.tolist()}")
    return arr


def check_intrinsics(K: np.ndarray, path: Path) -> np.ndarray:
    """A plausible pinhole matrix: finite, positive focal lengths and [0, 0, 1] last row."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4, 4):
        K = K[:3, :3]
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DataFormatError(
            f"{path}: expected a pinhole intrinsics matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}"
        )
    return K


#: the widest and narrowest field of view (degrees, per image axis) a pinhole K may give for its image
FOV_RANGE_DEG = (1.0, 170.0)


def check_intrinsics_for_size(K: np.ndarray, hw: tuple[int, int], path: Path) -> np.ndarray:
    """K must be plausible for an image of ``hw`` (height, width) pixels.

    The field of view along each axis, 2 atan(size / 2f), must lie in :data:`FOV_RANGE_DEG`,
    and the principal point within the image extended by half its size on every side. A
    focal length of 1e-6 px (a 180 degree view) or a principal point 10 km off the image is
    a wrong file, not a camera.
    """
    h, w = hw
    fov = [math.degrees(2 * math.atan(size / (2 * f))) for size, f in ((w, K[0, 0]), (h, K[1, 1]))]
    lo, hi = FOV_RANGE_DEG
    if not all(lo <= v <= hi for v in fov):
        raise DataFormatError(f"{path}: the intrinsics give a {fov[0]:.3g} x {fov[1]:.3g} degree field of view for the "
                              f"{w}x{h} images (fx {K[0, 0]:.4g}, fy {K[1, 1]:.4g} px); expected {lo:g} to {hi:g} degrees")
    cx, cy = K[0, 2], K[1, 2]
    if not (-w / 2 <= cx <= 1.5 * w and -h / 2 <= cy <= 1.5 * h):
        raise DataFormatError(f"{path}: the principal point ({cx:.4g}, {cy:.4g}) lies far outside the {w}x{h} images")
    return K


def read_pose_lines(path: Path, n_expected: Optional[int], what: str, allow_nonfinite: bool = True) -> np.ndarray:
    """One row-major 4x4 (16 numbers) or 3x4 (12 numbers) camera-to-world per line.

    Returns (N, 4, 4). ``n_expected`` (the number of images) is checked.
    """
    require_file(path, what)
    poses = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        vals = _parse_numbers(path, "", lineno, line, "16 numbers (a row-major 4x4 camera-to-world matrix)")
        if vals.size == 12:
            vals = np.concatenate([vals, [0.0, 0.0, 0.0, 1.0]])
        if vals.size != 16:
            raise DataFormatError(
                f"{path}:{lineno}: expected 16 numbers (a row-major 4x4 camera-to-world matrix), got {vals.size}"
            )
        pose = vals.reshape(4, 4)
        if np.all(np.isfinite(pose)) and not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
            raise DataFormatError(f"{path}:{lineno}: expected last matrix row 0 0 0 1, got {pose[3].tolist()}")
        if not allow_nonfinite and not np.all(np.isfinite(pose)):
            raise DataFormatError(f"{path}:{lineno}: expected finite pose coefficients")
        check_rigid_pose(pose, f"{path}:{lineno}")
        poses.append(pose)
    arr = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if n_expected is not None and arr.shape[0] != n_expected:
        raise DataFormatError(f"{path}: expected {n_expected} poses (one per image), got {arr.shape[0]}")
    return arr


def read_pose_file(path: Path, what: str = "a 4x4 camera-to-world pose") -> np.ndarray:
    """One 4x4 pose in its own file (ScanNet pose/*.txt, 7-Scenes *.pose.txt).

    Non-finite entries (ScanNet writes -inf for lost tracking) are kept: they mean lost.
    """
    pose = read_matrix(path, 4, 4, what, allow_nonfinite=True)
    if np.all(np.isfinite(pose)) and not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise DataFormatError(f"{path}: expected {what} with last row 0 0 0 1, got {pose[3].tolist()}")
    check_rigid_pose(pose, str(path))
    return pose


def check_rigid_pose(pose: np.ndarray, where: str) -> None:
    """A finite camera-to-world pose must be a rigid motion of plausible size (lost, non-finite poses pass)."""
    from livepose.core.validation import MAX_TRANSLATION_M, far_translation, non_rigid, rigid_message

    stack = np.asarray(pose, dtype=np.float64).reshape(1, 4, 4)
    if non_rigid(stack)[0]:
        raise DataFormatError(f"{where}: the pose is not a camera-to-world rigid motion: {rigid_message(stack, 0)}")
    if far_translation(stack)[0]:
        raise DataFormatError(f"{where}: the pose's translation {stack[0, :3, 3].tolist()} is beyond {MAX_TRANSLATION_M:g} m")


@contextlib.contextmanager
def _decoding(path: Path, what: str) -> Iterator[None]:
    """Any failure to decode an image is a DataFormatError naming the file; so is a decompression bomb.

    PIL refuses images above ``Image.MAX_IMAGE_PIXELS`` x 2 with an error and warns above
    ``MAX_IMAGE_PIXELS`` (89 M pixels); both are refused here, so a hostile PNG cannot
    make a reader allocate gigabytes.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            yield
    except DataFormatError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise DataFormatError(f"{path}: refused as {what}: {exc}") from None
    except MemoryError:
        raise DataFormatError(f"{path}: refused as {what}: too large to decode") from None
    except Exception as exc:  # noqa: BLE001 - PIL raises OSError, ValueError, SyntaxError, struct.error, zlib errors ...
        raise DataFormatError(f"{path}: expected a readable {what}, got {type(exc).__name__}: {exc}") from None


def read_rgb(path: Path, expected_hw: Optional[tuple[int, int]] = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB; ``expected_hw`` (height, width) is checked when given."""
    require_file(path, "a colour image")
    with _decoding(path, "colour image"):
        with Image.open(path) as im:
            image = np.asarray(im.convert("RGB"))
    if expected_hw is not None and image.shape[:2] != tuple(expected_hw):
        raise DataFormatError(f"{path}: expected a {expected_hw[1]}x{expected_hw[0]} colour image like the first frame, "
                              f"got {image.shape[1]}x{image.shape[0]}")
    return image


#: PIL modes of 16-bit single-channel PNGs (some writers give 32-bit "I" with 16-bit values)
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")


def check_depth_scale(value: Any, key: str = "dataset.depth_scale") -> float:
    """A depth scale (PNG units per metre) must be a finite number > 0; ConfigError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{key}: expected the depth PNG's units per metre, a finite number > 0 (1000 for millimetres), got {value!r}")
    return float(value)


def read_depth_png(path: Path, scale: float, invalid: Optional[int] = None, expected_hw: Optional[tuple[int, int]] = None) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit PNG of ``scale`` units per metre; 0 = invalid.

    An 8-bit, colour or multi-channel PNG is refused (8 bits cannot hold metric depth: a
    millimetre PNG of 8 bits would end at 25 cm), and so is a size other than
    ``expected_hw`` (height, width) when given: depth is never resized silently.
    """
    require_file(path, "a 16-bit depth PNG")
    check_depth_scale(scale)
    with _decoding(path, "16-bit depth PNG"):
        with Image.open(path) as im:
            mode = im.mode
            if mode not in _DEPTH_MODES:
                raise DataFormatError(f"{path}: expected a single-channel 16-bit depth PNG, got PIL mode {mode!r}"
                                      + (" (8 bits per pixel cannot hold metric depth)" if mode in ("L", "P", "1", "LA") else ""))
            raw = np.asarray(im)
    if raw.ndim != 2:
        raise DataFormatError(f"{path}: expected a single-channel 16-bit depth PNG, got shape {raw.shape}")
    if expected_hw is not None and raw.shape != tuple(expected_hw):
        raise DataFormatError(f"{path}: expected a {expected_hw[1]}x{expected_hw[0]} depth image (the size of the frame's "
                              f"colour image), got {raw.shape[1]}x{raw.shape[0]}; depth is not resized silently")
    if raw.dtype.kind == "i" and (raw.min(initial=0) < 0 or raw.max(initial=0) > 65535):
        raise DataFormatError(f"{path}: expected 16-bit depth values 0..65535, got {int(raw.min())}..{int(raw.max())}")
    raw = raw.astype(np.uint32)
    depth = raw.astype(np.float32) / np.float32(scale)
    if invalid is not None:
        depth[raw == invalid] = 0.0
    return depth


def resize_rgb(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if image.shape[:2] == tuple(hw):
        return image
    return np.asarray(Image.fromarray(image).resize((hw[1], hw[0]), Image.BILINEAR))


def resize_depth(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize, so no depth is invented across edges."""
    if depth.shape[:2] == tuple(hw):
        return depth
    h, w = depth.shape
    ys = np.minimum(((np.arange(hw[0]) + 0.5) * h / hw[0]).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(hw[1]) + 0.5) * w / hw[1]).astype(np.int64), w - 1)
    return np.ascontiguousarray(depth[ys[:, None], xs[None, :]])


def image_size_of(path: Path) -> tuple[int, int]:
    """(height, width) from the file header, without decoding."""
    require_file(path, "an image")
    with _decoding(path, "image"):
        with Image.open(path) as im:
            w, h = im.size
    return h, w


def requested_size(cfg: Any) -> Optional[tuple[int, int]]:
    """``(dataset.height, dataset.width)`` when both are set, None for the native size."""
    from livepose.core.config import get

    h = get(cfg, "height")
    w = get(cfg, "width")
    if h is None and w is None:
        return None
    try:
        hw = (int(h), int(w))
    except (TypeError, ValueError):
        hw = (0, 0)
    if hw[0] <= 0 or hw[1] <= 0:
        raise ConfigError(f"dataset.height and dataset.width must both be positive integers (or both null), got {h!r} x {w!r}")
    return hw
