"""Writers that re-export a livepose dataset as the capture formats people have.

Each writes what the app / tool writes, in its own conventions, so reading it back
through livepose's reader tests the conversion:

* Stray Scanner: ``rgb.mp4`` (H.264 via PyAV), ``depth/NNNNNN.png`` (uint16 mm, at
  1/``depth_factor`` of the RGB size, nearest-neighbour), ``confidence/``,
  ``camera_matrix.csv``, ``odometry.csv``. The app writes ARKit's camera transform
  (OpenGL axes) times q_AC (180 deg about x) -- which is the OpenCV-axes rotation --
  and so does :func:`write_strayscanner`.
* Record3D: a zip (``.r3d``) with ``metadata`` (K column-major, poses qx qy qz qw tx ty
  tz of ARKit's OpenGL-axes camera-to-world), ``rgbd/N.jpg``, ``rgbd/N.depth`` (LZFSE
  float32 metres), ``rgbd/N.conf``.
* COLMAP: ``sparse/0/cameras.txt`` (PINHOLE, principal point +0.5: COLMAP's pixel
  centres) and ``images.txt`` (world-to-camera QW QX QY QZ TX TY TZ, two lines per
  image), or the binary ``.bin`` pair; ``images/`` links to the source images.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from PIL import Image

OPENGL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def downsample_nearest(a: np.ndarray, factor: int) -> np.ndarray:
    """The samples livepose's nearest-neighbour resize takes: pixel centres aligned."""
    o = factor // 2
    return np.ascontiguousarray(a[o::factor, o::factor])


def encode_mp4(path: Path, images: Sequence[np.ndarray], fps: int = 30, crf: int = 12, gop: int = 12) -> Path:
    import av

    h, w = images[0].shape[:2]
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf), "g": str(gop), "preset": "ultrafast"}
        for img in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def write_strayscanner(root: Path, images: Sequence[np.ndarray], depths: Sequence[np.ndarray], poses: np.ndarray,
                       K: np.ndarray, depth_factor: int = 2, fps: int = 30, confidence: Optional[Sequence[np.ndarray]] = None,
                       per_frame_intrinsics: bool = False) -> Path:
    """A Stray Scanner folder from RGB images, depth in metres (RGB size) and livepose poses."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    (root / "confidence").mkdir(exist_ok=True)
    encode_mp4(root / "rgb.mp4", images, fps=fps)
    for i, d in enumerate(depths):
        small = downsample_nearest(np.asarray(d, dtype=np.float64), depth_factor)
        Image.fromarray(np.round(small * 1000.0).astype(np.uint16)).save(root / "depth" / f"{i:06d}.png", compress_level=1)
        conf = (np.where(small > 0, 2, 0) if confidence is None else confidence[i]).astype(np.uint8)
        Image.fromarray(conf).save(root / "confidence" / f"{i:06d}.png", compress_level=1)
    (root / "camera_matrix.csv").write_text("\n".join(", ".join(f"{v:.10g}" for v in row) for row in K) + "\n")
    q_AC = np.diag([1.0, -1.0, -1.0])  # the app's 180 deg about x
    head = "timestamp, frame, x, y, z, qx, qy, qz, qw" + (", fx, fy, cx, cy" if per_frame_intrinsics else "")
    rows = [head]
    for i, P in enumerate(np.asarray(poses)):
        if not np.isfinite(P).all():
            rows.append(f"{i / fps:.6f}, {i:06d}, nan, nan, nan, nan, nan, nan, nan")
            continue
        T_arkit = P @ OPENGL_FLIP  # ARKit's camera transform: OpenGL camera axes
        q = quat_xyzw(T_arkit[:3, :3] @ q_AC)  # what OdometryEncoder.swift writes
        t = T_arkit[:3, 3]
        row = f"{i / fps:.6f}, {i:06d}, {t[0]:.9f}, {t[1]:.9f}, {t[2]:.9f}, {q[0]:.9f}, {q[1]:.9f}, {q[2]:.9f}, {q[3]:.9f}"
        if per_frame_intrinsics:
            row += f", {K[0, 0]:.6f}, {K[1, 1]:.6f}, {K[0, 2]:.6f}, {K[1, 2]:.6f}"
        rows.append(row)
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    return root


def record3d_members(images: Sequence[np.ndarray], depths: Sequence[np.ndarray], poses: np.ndarray, K: np.ndarray,
                     depth_factor: int = 2, fps: int = 30, confidence: bool = True) -> dict[str, bytes]:
    """{member name: bytes} of a Record3D export."""
    import lzfse

    h, w = images[0].shape[:2]
    small0 = downsample_nearest(np.asarray(depths[0]), depth_factor)
    dh, dw = small0.shape
    meta_poses = []
    for P in np.asarray(poses):
        G = P @ OPENGL_FLIP  # ARKit camera-to-world, OpenGL camera axes
        q = quat_xyzw(G[:3, :3])
        meta_poses.append([*map(float, q), *map(float, G[:3, 3])])
    meta = {"w": w, "h": h, "dw": dw, "dh": dh, "fps": fps, "K": [float(v) for v in np.asarray(K).T.reshape(-1)],
            "poses": meta_poses, "initPose": meta_poses[0], "cameraType": 1}
    out = {"metadata": json.dumps(meta).encode()}
    for i, (img, d) in enumerate(zip(images, depths)):
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=95)
        out[f"rgbd/{i}.jpg"] = buf.getvalue()
        small = downsample_nearest(np.asarray(d, dtype=np.float32), depth_factor).astype("<f4")
        small = np.where(small > 0, small, np.float32(np.nan)).astype("<f4")
        out[f"rgbd/{i}.depth"] = lzfse.compress(small.tobytes())
        if confidence:
            out[f"rgbd/{i}.conf"] = lzfse.compress(np.where(np.isfinite(small), 2, 0).astype(np.uint8).tobytes())
    return out


def write_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def write_folder(root: Path, members: dict[str, bytes]) -> Path:
    for name, data in members.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return root


def _w2c(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's (q wxyz, t) of a livepose camera-to-world."""
    R, c = P[:3, :3], P[:3, 3]
    Rw = R.T
    q = quat_xyzw(Rw)
    return np.array([q[3], q[0], q[1], q[2]]), -Rw @ c


def write_colmap(root: Path, image_paths: Sequence[Path], poses: np.ndarray, K: np.ndarray, hw: tuple[int, int],
                 binary: bool = False, model: str = "PINHOLE", extra_params: Sequence[float] = (), link: bool = True) -> Path:
    """A COLMAP project: images/ (links or copies) and sparse/0 (text or binary)."""
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    names = []
    for p in image_paths:
        dst = root / "images" / Path(p).name
        if not dst.exists():
            if link:
                os.symlink(Path(p).resolve(), dst)
            else:
                dst.write_bytes(Path(p).read_bytes())
        names.append(dst.name)
    h, w = hw
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5  # COLMAP: pixel centres at +0.5
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        params = [fx, cx, cy, *extra_params]
    else:
        params = [fx, fy, cx, cy, *extra_params]
    model_ids = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5, "FULL_OPENCV": 6}
    entries = [(k + 1, *_w2c(P), name) for k, (P, name) in enumerate(zip(np.asarray(poses), names))]
    if not binary:
        (model_dir / "cameras.txt").write_text(
            "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"1 {model} {w} {h} " + " ".join(f"{v:.17g}" for v in params) + "\n")
        lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
        for iid, q, t, name in entries[::-1]:  # COLMAP does not sort by name
            lines.append(f"{iid} " + " ".join(f"{v:.17g}" for v in [*q, *t]) + f" 1 {name}")
            lines.append("" if iid % 2 else "10.5 20.5 -1 30.25 40.75 7")
        (model_dir / "images.txt").write_text("\n".join(lines) + "\n")
    else:
        with open(model_dir / "cameras.bin", "wb") as fh:
            fh.write(struct.pack("<Q", 1))
            fh.write(struct.pack("<iiQQ", 1, model_ids[model], w, h))
            fh.write(struct.pack("<" + "d" * len(params), *params))
        with open(model_dir / "images.bin", "wb") as fh:
            fh.write(struct.pack("<Q", len(entries)))
            for iid, q, t, name in entries:
                fh.write(struct.pack("<idddddddi", iid, *q, *t, 1))
                fh.write(name.encode() + b"\x00")
                pts = [(1.5, 2.5, -1)] * (iid % 3)
                fh.write(struct.pack("<Q", len(pts)))
                for x, y, pid in pts:
                    fh.write(struct.pack("<ddq", x, y, pid))
    return root


def dataset_arrays(ds, n: Optional[int] = None) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray]:
    """(images, depths (metres), poses, K) of the first ``n`` frames of a livepose dataset."""
    n = len(ds) if n is None else min(n, len(ds))
    frames = [ds[i] for i in range(n)]
    return [f.image for f in frames], [f.depth for f in frames], ds.gt_poses[:n], frames[0].intrinsics


def write_dvmvs(root: Path, images: Sequence[np.ndarray], depths: Sequence[np.ndarray], poses_txt: np.ndarray, K: np.ndarray) -> Path:
    """A DeepVideoMVS folder whose poses.txt holds ``poses_txt`` as given (any convention)."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    for i, (img, d) in enumerate(zip(images, depths)):
        Image.fromarray(img).save(root / "images" / f"{i:05d}.png")
        Image.fromarray(np.round(np.asarray(d, dtype=np.float64) * 1000).astype(np.uint16)).save(root / "depth" / f"{i:05d}.png")
    np.savetxt(root / "poses.txt", np.asarray(poses_txt).reshape(-1, 16), fmt="%.17g")
    np.savetxt(root / "K.txt", K, fmt="%.17g")
    return root


def write_tum_trajectory(path: Path, stamps: Sequence[float], poses: np.ndarray) -> Path:
    """``timestamp tx ty tz qx qy qz qw`` lines (the poses as given)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, P in zip(stamps, np.asarray(poses)):
        q = quat_xyzw(P[:3, :3])
        lines.append(f"{t:.6f} " + " ".join(f"{v:.12g}" for v in [*P[:3, 3], *q]))
    path.write_text("\n".join(lines) + "\n")
    return path
