"""The SLAM stream cache: a computed stream, stored as data, keyed on what made it.

A sweep (``livepose run -m posestream=slam strategy=a,b,c``) runs the SLAM once: the
first job stores the stream, the others replay it. The key holds the dataset's identity
(reader, scene, root folder and a fingerprint of its files, frame count, image size,
intrinsics, depth scale, a hash of the ground-truth poses the anchor may read), every
SLAM setting, the livepose version and :data:`ALGORITHM_VERSION`. A file is an ``.npz``
of plain arrays (issued, frame, poses) and two JSON strings (key, meta), read with
``allow_pickle=False``: data only, never code. A file that does not match its key, or
does not parse, is ignored (and replaced when the stream is computed again).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.posestream.stream import PoseStream

__all__ = ["ALGORITHM_VERSION", "cache_key", "cache_path", "load_cached", "store_cached", "dataset_identity"]

log = logging.getLogger("livepose.slam")

#: bumped whenever the SLAM's output for the same settings changes
ALGORITHM_VERSION = 2
CACHE_FORMAT = "livepose-slam-cache-1"
#: files fingerprinted below a dataset root (stat only: size and modification time)
MAX_FINGERPRINT_FILES = 200_000


def _fingerprint_tree(root: Path) -> Optional[str]:
    """sha256 over (relative path, size, mtime) of the files under root, two levels deep."""
    if not root.is_dir():
        return None
    h = hashlib.sha256()
    count = 0
    for top, dirs, files in os.walk(root):
        depth = len(Path(top).relative_to(root).parts)
        if depth >= 2:
            dirs[:] = []
        dirs.sort()
        for name in sorted(files):
            p = Path(top) / name
            try:
                st = p.stat()
            except OSError:
                continue
            h.update(f"{p.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
            count += 1
            if count >= MAX_FINGERPRINT_FILES:
                return h.hexdigest() + f"+{count}"
    return h.hexdigest()


def dataset_identity(dataset: Any) -> dict[str, Any]:
    """What tells one dataset (and its data files) from another, as JSON values."""
    ident: dict[str, Any] = {
        "reader": f"{type(dataset).__module__}.{type(dataset).__qualname__}",
        "name": str(getattr(dataset, "name", "")),
        "scene": str(getattr(dataset, "scene", "")),
        "describe": dataset.describe(),
        "n_frames": len(dataset),
        "image_size": list(dataset.image_size),
    }
    root = getattr(dataset, "root", None)
    if root is not None:
        root = Path(root).expanduser().resolve()
        ident["root"] = str(root)
        ident["files"] = _fingerprint_tree(root)
    for attr in ("depth_scale", "seed", "fps", "scene_index"):
        value = getattr(dataset, attr, None)
        if isinstance(value, (int, float, str)):
            ident[attr] = value
    gt = np.ascontiguousarray(dataset.gt_poses, dtype=np.float64)
    ident["gt_sha256"] = hashlib.sha256(gt.tobytes()).hexdigest()
    _, K = dataset.depth(0)
    ident["intrinsics"] = np.asarray(K, dtype=np.float64).round(9).tolist()
    return ident


def cache_key(dataset: Any, settings: dict[str, Any]) -> dict[str, Any]:
    """The full key (JSON values) of a SLAM stream of ``dataset`` with ``settings``."""
    from livepose import __version__

    return {
        "format": CACHE_FORMAT,
        "livepose": __version__,
        "algorithm": ALGORITHM_VERSION,
        "settings": dict(sorted(settings.items())),
        "dataset": dataset_identity(dataset),
    }


def _key_text(key: dict[str, Any]) -> str:
    return json.dumps(key, sort_keys=True, separators=(",", ":"))


def cache_path(cache_dir: Path, key: dict[str, Any]) -> Path:
    """``<cache_dir>/<scene>-<hash of the key>.npz``."""
    digest = hashlib.sha256(_key_text(key).encode()).hexdigest()[:32]
    scene = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(key["dataset"].get("scene", "")))[:40]
    return Path(cache_dir) / f"{scene or 'scene'}-{digest}.npz"


def load_cached(path: Path, key: dict[str, Any]) -> Optional[tuple[PoseStream, dict[str, Any]]]:
    """The stream stored at ``path`` for exactly ``key``, with its meta; None if absent or unusable."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            stored_key = str(z["key"][()])
            meta = json.loads(str(z["meta"][()]))
            issued, frame, poses = z["issued"], z["frame"], z["poses"]
        if stored_key != _key_text(key):
            log.warning("%s: cached stream made with other settings or data; computing it again", path)
            return None
        m = issued.shape[0] if issued.ndim == 1 else -1
        if (issued.dtype != np.int64 or frame.dtype != np.int64 or poses.dtype != np.float64 or m < 0
                or frame.shape != (m,) or poses.shape != (m, 4, 4) or not isinstance(meta, dict)):
            raise ValueError("unexpected array shapes or types")
        n = int(key["dataset"]["n_frames"])
        if m and (issued.min() < 0 or issued.max() >= n or frame.min() < 0 or np.any(frame > issued)
                  or np.any(np.diff(issued) < 0)):
            raise ValueError("estimates out of order or out of range")
    except Exception as exc:  # noqa: BLE001 - a damaged cache file is ignored, never trusted
        log.warning("%s: unreadable SLAM cache file (%s); computing the stream again", path, exc)
        return None
    return PoseStream(issued=issued, frame=frame, poses=poses, meta=meta), meta


def store_cached(path: Path, key: dict[str, Any], stream: PoseStream, meta: dict[str, Any]) -> Optional[Path]:
    """Write the stream atomically (a temporary file, then a rename); None if the folder is not writable."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp, issued=np.asarray(stream.issued, np.int64), frame=np.asarray(stream.frame, np.int64),
            poses=np.asarray(stream.poses, np.float64), key=np.array(_key_text(key)),
            meta=np.array(json.dumps(meta, sort_keys=True, default=str)),
        )
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("cannot write the SLAM cache file %s (%s); the stream is not cached", path, exc)
        return None
    return path
