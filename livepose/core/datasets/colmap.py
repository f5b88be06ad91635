"""COLMAP reconstructions (``dataset=colmap``): poses and intrinsics from structure-from-motion.

Layout of ``root`` (a COLMAP project folder)::

    images/...            the images, named as in the model (sub-folders allowed)
    sparse/0/cameras.txt  CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]     (or cameras.bin)
    sparse/0/images.txt   two lines per image: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME,
                          then its 2D points (ignored; the line may be empty)  (or images.bin)

``dataset.model`` names the model folder (default: the first of ``sparse/0``, ``sparse``
and ``root`` that has a model); text files are read when present, else the binary ones
(``dataset.model_format=text|binary`` forces one). Frames are the registered images in
natural name order (``frame2`` before ``frame10``); images COLMAP did not register are not
frames.

Conventions: COLMAP stores world-to-camera (x_cam = R(q) x_world + t, quaternion
qw qx qy qz), OpenCV camera axes, and puts the centre of the top-left pixel at
(0.5, 0.5); livepose puts it at (0, 0), so 0.5 is subtracted from cx and cy. SfM has no
metric scale: ``dataset.scale`` multiplies every translation (measure one distance in the
scene and divide), and the learned methods, which need metres, are only meaningful once
it is set.

Camera models: ``SIMPLE_PINHOLE`` and ``PINHOLE`` as they are; ``SIMPLE_RADIAL``,
``RADIAL``, ``OPENCV`` and ``FULL_OPENCV`` are undistorted when a frame is read (each
output pixel of the pinhole image with the model's fx, fy, cx, cy samples the distorted
image bilinearly where the model maps it; pixels that map outside are black), unless
``dataset.undistort=false``, which refuses them. Fisheye models (``OPENCV_FISHEYE``, ``FOV``,
``SIMPLE_RADIAL_FISHEYE``, ``RADIAL_FISHEYE``, ``THIN_PRISM_FISHEYE``) are refused: run
``colmap image_undistorter`` first (it writes a PINHOLE model). There is no depth:
monocular methods run on it (``eval.enabled=false``: there is no ground truth to score).
"""

from __future__ import annotations

import re
import struct
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.datasets.base import PreloadedDataset, intrinsics_for_size
from livepose.core.datasets.capture import check_keys, choice, fit_rgb, number, poses_from_quat, read_image_checked, size_from_config
from livepose.core.datasets.conventions import PoseConvention, to_livepose
from livepose.core.datasets.io import image_size_of, plain_config, require_dir, resolve_root
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Frame

KEYS = ("name", "root", "scene", "model", "model_format", "images", "scale", "undistort", "height", "width")

#: model id -> (name, number of parameters), as COLMAP numbers them
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
N_PARAMS = {name: n for name, n in CAMERA_MODELS.values()}
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class Camera:
    """One COLMAP camera: its model, size and parameters, and the pinhole part livepose uses."""

    def __init__(self, camera_id: int, model: str, width: int, height: int, params: np.ndarray, where: str):
        self.id, self.model, self.width, self.height = camera_id, model, int(width), int(height)
        self.params = np.asarray(params, dtype=np.float64)
        if model not in N_PARAMS:
            raise DataFormatError(f"{where}: camera {camera_id}: unknown camera model {model!r}; expected one of {sorted(N_PARAMS)}")
        if self.params.size != N_PARAMS[model]:
            raise DataFormatError(f"{where}: camera {camera_id}: model {model} takes {N_PARAMS[model]} parameters, got {self.params.size}")
        if not np.isfinite(self.params).all() or self.width <= 0 or self.height <= 0:
            raise DataFormatError(f"{where}: camera {camera_id}: expected a positive size and finite parameters, got {width}x{height} {self.params.tolist()}")
        p = self.params
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[:4]
        if fx <= 0 or fy <= 0:
            raise DataFormatError(f"{where}: camera {camera_id}: expected positive focal lengths, got {fx}, {fy}")
        # COLMAP: centre of the top-left pixel at (0.5, 0.5); livepose: at (0, 0)
        self.K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        self._maps: Optional[tuple[np.ndarray, np.ndarray]] = None

    @property
    def hw(self) -> tuple[int, int]:
        return self.height, self.width

    @property
    def distorted(self) -> bool:
        return self.model not in PINHOLE_MODELS

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted image coordinates -> distorted ones (COLMAP's formulas)."""
        p = self.params
        r2 = x * x + y * y
        if self.model == "SIMPLE_RADIAL":
            radial = 1.0 + p[3] * r2
            return x * radial, y * radial
        if self.model == "RADIAL":
            radial = 1.0 + p[3] * r2 + p[4] * r2 * r2
            return x * radial, y * radial
        if self.model in ("OPENCV", "FULL_OPENCV"):
            k1, k2, p1, p2 = p[4:8]
            if self.model == "OPENCV":
                radial = 1.0 + k1 * r2 + k2 * r2 * r2
            else:
                k3, k4, k5, k6 = p[8:12]
                radial = (1.0 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1.0 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
            xy = x * y
            return x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
        return x, y

    def undistort(self, image: np.ndarray) -> np.ndarray:
        """The pinhole image (same size and K) of a distorted one: bilinear, black outside."""
        if not self.distorted:
            return image
        if self._maps is None:
            K = self.K
            v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
            xd, yd = self.distort((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
            self._maps = ((K[1, 1] * yd + K[1, 2]).astype(np.float32), (K[0, 0] * xd + K[0, 2]).astype(np.float32))
        from scipy.ndimage import map_coordinates

        rows, cols = self._maps
        out = np.empty_like(image)
        for ch in range(image.shape[2]):
            out[..., ch] = np.clip(map_coordinates(image[..., ch].astype(np.float32), [rows, cols], order=1, mode="constant", cval=0.0) + 0.5, 0, 255).astype(np.uint8)
        return out


# ----------------------------------------------------------------------------- text model


def _data_lines(path: Path) -> list[tuple[int, str]]:
    return [(k + 1, ln) for k, ln in enumerate(path.read_text(errors="replace").splitlines())]


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def read_cameras_text(path: Path) -> dict[int, Camera]:
    cams: dict[int, Camera] = {}
    for lineno, line in _data_lines(path):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split()
        if len(f) < 4:
            raise DataFormatError(f"{path}:{lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {s[:80]!r}")
        try:
            cid, w, h = int(f[0]), int(f[2]), int(f[3])
            params = np.array([float(x) for x in f[4:]])
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: expected integers CAMERA_ID WIDTH HEIGHT and numeric PARAMS, got {s[:80]!r}") from None
        cams[cid] = Camera(cid, f[1], w, h, params, f"{path}:{lineno}")
    if not cams:
        raise DataFormatError(f"{path}: expected at least one camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[])")
    return cams


def read_images_text(path: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str, str]]:
    """[(image_id, q wxyz, t, camera_id, name, 'file:line')], two lines per image (the second may be empty)."""
    out = []
    lines = _data_lines(path)
    k = 0
    while k < len(lines):
        lineno, line = lines[k]
        s = line.strip()
        if not s or s.startswith("#"):  # comments, and blank lines between images
            k += 1
            continue
        f = s.split()
        if len(f) < 10:
            raise DataFormatError(f"{path}:{lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {len(f)} fields: {s[:80]!r}")
        try:
            iid = int(f[0])
            q = np.array([float(x) for x in f[1:5]])
            t = np.array([float(x) for x in f[5:8]])
            cid = int(f[8])
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME with numbers, got {s[:80]!r}") from None
        name = " ".join(f[9:])
        out.append((iid, q, t, cid, name, f"{path}:{lineno}"))
        if k + 1 < len(lines):
            nxt = lines[k + 1][1].split()
            if nxt and not _is_number(nxt[-1]):
                raise DataFormatError(
                    f"{path}:{lines[k + 1][0]}: expected the POINTS2D line of image {iid} (X Y POINT3D_ID ...; an empty "
                    f"line when it has none): images.txt has two lines per image"
                )
        k += 2
    if not out:
        raise DataFormatError(f"{path}: expected image lines (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME), found none")
    return out


# ----------------------------------------------------------------------------- binary model


class _Reader:
    def __init__(self, path: Path):
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise DataFormatError(f"{self.path}: truncated at byte {self.pos} (reading {what}; file has {len(self.data)} bytes)")
        vals = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return vals

    def skip(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise DataFormatError(f"{self.path}: truncated at byte {self.pos} (skipping {what}: {n} bytes; file has {len(self.data)} bytes)")
        self.pos += n

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise DataFormatError(f"{self.path}: truncated at byte {self.pos} (reading {what}: no terminating NUL)")
        raw = self.data[self.pos:end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise DataFormatError(f"{self.path}: {what} at byte {self.pos} is not UTF-8") from None


def read_cameras_binary(path: Path) -> dict[int, Camera]:
    r = _Reader(path)
    (n,) = r.take("<Q", "the camera count")
    if n > len(r.data) // 24:
        raise DataFormatError(f"{path}: declares {n} cameras, more than the file can hold")
    cams: dict[int, Camera] = {}
    for k in range(n):
        cid, model_id, w, h = r.take("<iiQQ", f"camera {k}")
        if model_id not in CAMERA_MODELS:
            raise DataFormatError(f"{path}: camera {cid}: unknown camera model id {model_id}; expected 0..10 (COLMAP's models)")
        name, n_params = CAMERA_MODELS[model_id]
        params = np.array(r.take("<" + "d" * n_params, f"camera {cid}'s parameters"))
        cams[cid] = Camera(cid, name, w, h, params, str(path))
    if not cams:
        raise DataFormatError(f"{path}: expected at least one camera")
    return cams


def read_images_binary(path: Path) -> list[tuple[int, np.ndarray, np.ndarray, int, str, str]]:
    r = _Reader(path)
    (n,) = r.take("<Q", "the image count")
    if n > len(r.data) // 64:
        raise DataFormatError(f"{path}: declares {n} images, more than the file can hold")
    out = []
    for k in range(n):
        vals = r.take("<idddddddi", f"image {k}")
        name = r.cstring(f"image {vals[0]}'s name")
        (n_points,) = r.take("<Q", f"image {vals[0]}'s point count")
        r.skip(24 * n_points if n_points < (1 << 40) else -1, f"image {vals[0]}'s 2D points")
        out.append((int(vals[0]), np.array(vals[1:5]), np.array(vals[5:8]), int(vals[8]), name, f"{path} (image {vals[0]})"))
    if not out:
        raise DataFormatError(f"{path}: expected at least one registered image")
    return out


# ----------------------------------------------------------------------------- dataset


def natural_key(name: str) -> list:
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


def find_model(root: Path, model: Optional[str], fmt: str) -> tuple[Path, str]:
    """(model folder, 'text' | 'binary')."""
    if model:
        folder = Path(model)
        folder = folder if folder.is_absolute() else root / folder
        candidates = [folder]
    else:
        candidates = [root / "sparse" / "0", root / "sparse", root]
    for folder in candidates:
        has_text = (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file()
        has_bin = (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file()
        if fmt == "text" and has_text or fmt == "binary" and has_bin:
            return folder, fmt
        if fmt == "auto" and (has_text or has_bin):
            return folder, "text" if has_text else "binary"
    files = "cameras.txt + images.txt" if fmt == "text" else "cameras.bin + images.bin" if fmt == "binary" else "cameras.txt + images.txt (or .bin)"
    raise DataFormatError(f"{candidates[0]}: missing COLMAP model (expected {files} in {', '.join(str(c) for c in candidates)})")


class ColmapDataset(PreloadedDataset):
    """A COLMAP reconstruction: registered images in natural name order, no depth."""

    name = "colmap"
    native_pose_convention = PoseConvention("w2c", "opencv")

    def __init__(self, root: Path, model: Optional[str] = None, model_format: str = "auto", images: str = "images",
                 scale: float = 1.0, undistort: bool = True, size: Optional[tuple[int, int]] = None, scene: str = ""):
        self.root = Path(root)
        self.scene = scene or self.root.name
        self.scale = float(scale)
        folder, fmt = find_model(self.root, model, model_format)
        self.model_dir = folder
        if fmt == "text":
            cams_path, imgs_path = folder / "cameras.txt", folder / "images.txt"
            cams, imgs = read_cameras_text(cams_path), read_images_text(imgs_path)
        else:
            cams_path, imgs_path = folder / "cameras.bin", folder / "images.bin"
            cams, imgs = read_cameras_binary(cams_path), read_images_binary(imgs_path)
        for cam in cams.values():
            if cam.model not in PINHOLE_MODELS and (cam.model not in DISTORTED_MODELS or not undistort):
                why = ("dataset.undistort=false refuses distorted models" if cam.model in DISTORTED_MODELS
                       else "fisheye models are not supported")
                raise DataFormatError(
                    f"{cams_path}: camera {cam.id} uses the {cam.model} model ({why}); supported: "
                    f"{', '.join(PINHOLE_MODELS + DISTORTED_MODELS)}; run `colmap image_undistorter` to get a PINHOLE model"
                )
        image_dir = require_dir(self.root / images, "the images the COLMAP model names (dataset.images)")
        imgs = sorted(imgs, key=lambda im: natural_key(im[4]))
        names = [im[4] for im in imgs]
        if len(set(names)) != len(names):
            dup = next(nm for nm in names if names.count(nm) > 1)
            raise DataFormatError(f"{imgs_path}: image {dup!r} is registered twice")
        self._cams: list[Camera] = []
        self._paths: list[Path] = []
        for iid, q, t, cid, name, where in imgs:
            if cid not in cams:
                raise DataFormatError(f"{where}: image {iid} refers to camera {cid}, which {cams_path.name} does not define (cameras: {sorted(cams)[:5]})")
            norm = float(np.linalg.norm(q))
            if not np.isfinite(q).all() or not np.isfinite(t).all() or abs(norm - 1.0) > 1e-2:
                raise DataFormatError(f"{where}: expected a finite pose with a unit quaternion QW QX QY QZ, got norm {norm:.4f}")
            if Path(name).is_absolute() or ".." in re.split(r"[\\/]+", name):
                raise DataFormatError(f"{where}: image name {name!r} points outside {image_dir}")
            self._cams.append(cams[cid])
            self._paths.append(image_dir / name)
        missing = [p for p in self._paths if not p.is_file()]
        if missing:
            raise DataFormatError(f"{missing[0]}: missing image (named in {imgs_path}; {len(missing)} of {len(self._paths)} missing)")
        first_hw = image_size_of(self._paths[0])
        if first_hw != self._cams[0].hw:
            raise DataFormatError(
                f"{self._paths[0]}: a {first_hw[1]}x{first_hw[0]} image, but camera {self._cams[0].id} in {cams_path.name} is "
                f"{self._cams[0].width}x{self._cams[0].height}: the model is for other images (or they were resized)"
            )
        self.image_names = names
        q_wxyz = np.stack([im[1] for im in imgs])
        t = np.stack([im[2] for im in imgs])
        w2c = poses_from_quat(q_wxyz[:, [1, 2, 3, 0]], t)
        self._poses = to_livepose(w2c, self.native_pose_convention)
        self._poses[:, :3, 3] *= self.scale
        sizes = sorted({c.hw for c in self._cams})
        if size is None and len(sizes) > 1:
            raise ConfigError(f"dataset=colmap: the cameras have different sizes {[f'{w}x{h}' for h, w in sizes]}; set dataset.height and dataset.width to bring every frame to one")
        self._hw = tuple(size) if size is not None else sizes[0]

    @property
    def has_depth(self) -> bool:
        return False

    def frame(self, index: int) -> Frame:
        cam, path = self._cams[index], self._paths[index]
        image = cam.undistort(read_image_checked(path, str(path), cam.hw))
        return Frame(index=index, image=fit_rgb(image, self._hw), intrinsics=intrinsics_for_size(cam.K, cam.hw, self._hw),
                     depth=None, gt_pose=self._poses[index].copy(), name=Path(self.image_names[index]).stem)

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        cam = self._cams[index]
        return None, intrinsics_for_size(cam.K, cam.hw, self._hw)


def open_colmap(cfg: Any) -> ColmapDataset:
    """``dataset=colmap``: root (required), model, model_format, images, scale, undistort, height/width."""
    c = plain_config(cfg)
    check_keys(c, "colmap", KEYS)
    undistort = c.get("undistort", True)
    if undistort is None:
        undistort = True
    if not isinstance(undistort, bool):
        raise ConfigError(f"dataset.undistort: expected true or false, got {undistort!r}")
    images = c.get("images") or "images"
    return ColmapDataset(
        resolve_root(c, "colmap"),
        model=c.get("model") or None,
        model_format=choice(c, "model_format", "dataset", ("auto", "text", "binary"), "auto"),
        images=str(images),
        scale=number(c, "scale", "dataset", 1.0),
        undistort=undistort,
        size=size_from_config(c, "dataset"),
        scene=str(c.get("scene") or ""),
    )
