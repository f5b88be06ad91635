"""Helpers shared by the capture readers (Stray Scanner, Record3D, COLMAP).

Config checking (unknown keys, numbers that must be finite and positive), header-named
CSV tables, quaternion poses, the size rule that matches a phone's low-resolution depth
to its RGB, a frame-indexed video decoder (PyAV, the ``capture`` extra), LZFSE depth
decoding with a size cap, and a zip reader that refuses path traversal and zip bombs.
Every error names the file (and line or member) and what was expected.
"""

from __future__ import annotations

import json
import math
import re
import struct
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from livepose.core.errors import ConfigError, DataFormatError

EXTRA_HINT = "pip install 'livepose[capture]'"

# ----------------------------------------------------------------------------- config


def check_keys(c: dict, reader: str, allowed: Iterable[str]) -> None:
    """ConfigError naming any key of ``c`` not in ``allowed`` (and listing the valid ones)."""
    allowed = list(allowed)
    unknown = sorted(k for k in c if k not in allowed)
    if unknown:
        raise ConfigError(f"dataset={reader}: unknown key(s) {['dataset.' + k for k in unknown]}; valid keys: {sorted(allowed)}")


def number(c: dict, key: str, where: str, default: Optional[float], *, integer: bool = False,
           minimum: Optional[float] = None, positive: bool = True) -> Optional[float]:
    """``c[key]`` as a finite number (absent or null: ``default``); zero/negative refused when
    ``positive``, values below ``minimum`` refused. Never ``value or default``."""
    value = c.get(key)
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {value!r}")
    if integer and float(value) != int(value):
        raise ConfigError(f"{where}.{key}: expected an integer, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where}.{key}: expected a number > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}.{key}: expected a number >= {minimum}, got {value!r}")
    return int(value) if integer else float(value)


def choice(c: dict, key: str, where: str, options: Sequence[str], default: str) -> str:
    value = c.get(key)
    if value is None:
        return default
    if value not in options:
        raise ConfigError(f"{where}.{key}: expected one of {list(options)}, got {value!r}")
    return str(value)


def confidence_threshold(c: dict, where: str) -> int:
    """``min_confidence``: 0 (keep all depth), 1 (default: drop low), 2 (high only)."""
    value = int(number(c, "min_confidence", where, 1, integer=True, positive=False, minimum=0))
    if value > 2:
        raise ConfigError(f"{where}.min_confidence: expected 0, 1 or 2 (ARKit's confidence levels), got {value}")
    return value


def size_from_config(c: dict, where: str) -> Optional[tuple[int, int]]:
    """(height, width) when both are set, None when both are null; anything else refused."""
    h, w = c.get("height"), c.get("width")
    if h is None and w is None:
        return None
    if h is None or w is None:
        raise ConfigError(f"{where}.height and {where}.width must be set together (or both null), got {h!r} x {w!r}")
    return int(number(c, "height", where, None, integer=True)), int(number(c, "width", where, None, integer=True))


def resolve_path(value: Any, where: str) -> Path:
    """A path from the config: ``~`` expanded, relative to the cwd; ``???``/empty refused."""
    import os

    if value in (None, "", "???"):
        raise ConfigError(f"{where} is required")
    path = Path(os.path.expanduser(str(value)))
    if not path.is_absolute():
        path = Path.cwd() / path
    return path.resolve()


# ----------------------------------------------------------------------------- poses and tables


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions x y z w -> (N, 3, 3) rotations (normalised first)."""
    from livepose.core.datasets.tum import quat_to_matrix

    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def poses_from_quat(q_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) from (N, 4) quaternions x y z w and (N, 3) translations; NaN rows stay NaN."""
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    out = np.full((q.shape[0], 4, 4), np.nan)
    ok = np.isfinite(q).all(axis=1) & np.isfinite(t).all(axis=1)
    if ok.any():
        out[ok] = np.eye(4)
        out[ok, :3, :3] = quat_xyzw_to_matrix(q[ok])
        out[ok, :3, 3] = t[ok]
    return out


def check_unit_quaternions(q: np.ndarray, path: Path, lines: Sequence[int], order: str = "qx qy qz qw") -> None:
    """DataFormatError at the first finite quaternion whose norm is not 1 (+-1e-2)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    bad = np.isfinite(norm) & (np.abs(norm - 1.0) > 1e-2)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataFormatError(f"{path}:{lines[k]}: expected a unit quaternion {order}, got norm {norm[k]:.4f}")


def read_csv_table(path: Path, required: Sequence[str], what: str, optional: Sequence[str] = ()) -> tuple[dict[str, np.ndarray], list[int], list[str]]:
    """A comma-separated table with a header line naming its columns.

    Returns ({column: float64 values}, the 1-based line number of each row, the raw
    first-column strings). Column names are matched with surrounding spaces stripped;
    empty cells and ``nan`` are NaN. A row with a different number of cells, or a cell
    that is not a number, is an error naming the line.
    """
    from livepose.core.datasets.io import require_file

    require_file(path, what)
    text = path.read_text(errors="replace")
    lines = text.splitlines()
    header_at = next((k for k, ln in enumerate(lines) if ln.strip()), None)
    if header_at is None:
        raise DataFormatError(f"{path}: empty file (expected {what} with a header line {', '.join(required)})")
    names = [h.strip().lower() for h in lines[header_at].split(",")]
    missing = [r for r in required if r not in names]
    if missing:
        raise DataFormatError(f"{path}:{header_at + 1}: expected a header with columns {list(required)}, got {names} (missing {missing})")
    wanted = [n for n in [*required, *optional] if n in names]
    cols: dict[str, list[float]] = {n: [] for n in wanted}
    row_lines: list[int] = []
    first: list[str] = []
    for k in range(header_at + 1, len(lines)):
        line = lines[k]
        if not line.strip():
            continue
        cells = [s.strip() for s in line.split(",")]
        if len(cells) != len(names):
            raise DataFormatError(f"{path}:{k + 1}: expected {len(names)} comma-separated values ({', '.join(names)}), got {len(cells)}")
        for n in wanted:
            cell = cells[names.index(n)]
            try:
                cols[n].append(float(cell) if cell else float("nan"))
            except ValueError:
                raise DataFormatError(f"{path}:{k + 1}: column {n!r} is not a number: {cell[:40]!r}") from None
        row_lines.append(k + 1)
        first.append(cells[0])
    if not row_lines:
        raise DataFormatError(f"{path}: expected {what}: a header and at least one row, found no rows")
    return {n: np.asarray(v, dtype=np.float64) for n, v in cols.items()}, row_lines, first


# ----------------------------------------------------------------------------- sizes


def output_size(mode: str, rgb_hw: tuple[int, int], depth_hw: Optional[tuple[int, int]],
                requested: Optional[tuple[int, int]]) -> tuple[int, int]:
    """The size frames are delivered at.

    ``requested`` (dataset.height/width) wins; else ``resolution=depth`` gives the depth
    map's size (the RGB is resized to it, the RGB intrinsics scaled) and
    ``resolution=rgb`` the RGB size (depth and confidence upsampled nearest-neighbour,
    so no depth is invented between pixels). Without depth it is the RGB size.
    """
    if requested is not None:
        return tuple(requested)
    if mode == "depth" and depth_hw is not None:
        return tuple(depth_hw)
    return tuple(rgb_hw)


def fit_rgb(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    from livepose.core.datasets.io import resize_rgb

    return resize_rgb(image, hw)


def fit_nearest(values: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of a depth or confidence map (pixel centres aligned)."""
    from livepose.core.datasets.io import resize_depth

    return resize_depth(values, hw)


def read_image_checked(path_or_file: Any, where: str, expected_hw: Optional[tuple[int, int]], mode: str = "RGB") -> np.ndarray:
    """Decode an image after checking its header size (no decompression bomb gets decoded)."""
    from PIL import Image

    try:
        with Image.open(path_or_file) as im:
            w, h = im.size
            if expected_hw is not None and (h, w) != tuple(expected_hw):
                raise DataFormatError(f"{where}: expected a {expected_hw[1]}x{expected_hw[0]} image, got {w}x{h}")
            if h * w > 100_000_000:
                raise DataFormatError(f"{where}: a {w}x{h} image is larger than any capture (refused)")
            return np.asarray(im.convert(mode) if mode else im)
    except DataFormatError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise DataFormatError(f"{where}: expected a readable image, got {exc}") from None


# ----------------------------------------------------------------------------- LZFSE

_LZFSE_END, _LZFSE_RAW, _LZFSE_V1, _LZFSE_V2, _LZFSE_LZVN = b"bvx$", b"bvx-", b"bvx1", b"bvx2", b"bvxn"


def lzfse_raw_size(data: bytes, where: str) -> int:
    """The decoded size an LZFSE stream declares, from its block headers (nothing decoded).

    This is what bounds memory before decoding: a stream declaring more than expected
    (a decompression bomb, or a wrong file) is refused without being expanded.
    """
    pos, total = 0, 0
    n = len(data)
    while True:
        if pos + 4 > n:
            raise DataFormatError(f"{where}: truncated LZFSE stream (no end-of-stream block)")
        magic = data[pos:pos + 4]
        if magic == _LZFSE_END:
            return total
        if magic == _LZFSE_RAW:
            if pos + 8 > n:
                raise DataFormatError(f"{where}: truncated LZFSE block header")
            raw = struct.unpack_from("<I", data, pos + 4)[0]
            size = 8 + raw
        elif magic == _LZFSE_LZVN:
            if pos + 12 > n:
                raise DataFormatError(f"{where}: truncated LZFSE block header")
            raw, payload = struct.unpack_from("<II", data, pos + 4)
            size = 12 + payload
        elif magic == _LZFSE_V2:
            if pos + 32 > n:
                raise DataFormatError(f"{where}: truncated LZFSE block header")
            raw = struct.unpack_from("<I", data, pos + 4)[0]
            f0, f1, f2 = struct.unpack_from("<QQQ", data, pos + 8)
            literal_payload = (f0 >> 20) & 0xFFFFF
            lmd_payload = (f1 >> 40) & 0xFFFFF
            header = f2 & 0xFFFFFFFF
            size = header + literal_payload + lmd_payload
            if header < 32:
                raise DataFormatError(f"{where}: corrupt LZFSE block header (header size {header})")
        elif magic == _LZFSE_V1:
            raise DataFormatError(f"{where}: LZFSE v1 blocks (uncompressed tables) are not supported; expected a stream written by an LZFSE encoder")
        else:
            raise DataFormatError(f"{where}: expected an LZFSE stream (blocks starting 'bvx'), got bytes {magic!r} at offset {pos}")
        total += raw
        pos += size


def lzfse_decode(data: bytes, expected_bytes: int, where: str) -> bytes:
    """Decode an LZFSE stream that must expand to exactly ``expected_bytes``."""
    declared = lzfse_raw_size(data, where)
    if declared != expected_bytes:
        raise DataFormatError(f"{where}: expected an LZFSE stream of {expected_bytes} bytes (the metadata's depth size), it declares {declared}")
    try:
        import lzfse
    except ImportError:
        raise ConfigError(f"{where}: reading LZFSE-compressed depth needs the lzfse package: {EXTRA_HINT}") from None
    try:
        out = lzfse.decompress(data)
    except Exception as exc:  # noqa: BLE001 - the binding raises its own lzfse.error
        raise DataFormatError(f"{where}: corrupt LZFSE stream ({type(exc).__name__} {exc})") from None
    if len(out) != expected_bytes:
        raise DataFormatError(f"{where}: LZFSE stream decoded to {len(out)} bytes, expected {expected_bytes}")
    return out


# ----------------------------------------------------------------------------- zip archives

#: members larger than this (uncompressed, as the archive's directory declares) are refused
MAX_MEMBER_BYTES = 256 << 20
#: a member that would expand more than this many times (and past 1 MiB) is refused as a zip bomb
MAX_RATIO = 200.0
MAX_MEMBERS = 5_000_000


def _unsafe_member(name: str) -> bool:
    if not name or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return True
    parts = re.split(r"[\\/]+", name)
    return any(p == ".." for p in parts)


class SafeArchive:
    """Read-only access to the members of a zip (or of a folder laid out the same way).

    Opening checks every member name: an absolute path or a ``..`` component refuses the
    whole archive (nothing is ever extracted, but a capture with such names is not a
    capture). Reading a member checks the size the archive declares against ``max_bytes``
    and the compression ratio before anything is decompressed (Python's zip reader never
    returns more than the declared size). The zip is opened lazily per process and
    guarded by a lock, so the reader can be pickled and shared by threads.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.is_zip = self.path.is_file()
        self._lock = threading.Lock()
        self._zip: Optional[zipfile.ZipFile] = None
        if self.is_zip:
            try:
                with zipfile.ZipFile(self.path) as z:
                    infos = z.infolist()
            except (zipfile.BadZipFile, OSError, ValueError) as exc:
                raise DataFormatError(f"{self.path}: expected a zip archive (a Record3D .r3d file is one), got {exc}") from None
            if len(infos) > MAX_MEMBERS:
                raise DataFormatError(f"{self.path}: {len(infos)} members is more than any capture has (refused)")
            for info in infos:
                if _unsafe_member(info.filename):
                    raise DataFormatError(
                        f"{self.path}: refusing member {info.filename!r}: a path outside the archive "
                        f"(absolute or with '..'); a capture's members are relative names like rgbd/0.jpg"
                    )
            self._infos = {i.filename: i for i in infos if not i.is_dir()}
        else:
            self._infos = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_zip"] = None
        state["_lock"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def where(self, name: str) -> str:
        return f"{self.path}:{name}" if self.is_zip else str(self.path / name)

    def names(self) -> list[str]:
        if self.is_zip:
            return list(self._infos)
        out = []
        for p in self.path.rglob("*"):
            if p.is_file():
                out.append(p.relative_to(self.path).as_posix())
        return out

    def exists(self, name: str) -> bool:
        if self.is_zip:
            return name in self._infos
        return (self.path / name).is_file()

    def size(self, name: str) -> int:
        if self.is_zip:
            return int(self._infos[name].file_size)
        return int((self.path / name).stat().st_size)

    def read(self, name: str, max_bytes: int = MAX_MEMBER_BYTES, what: str = "a member") -> bytes:
        """The bytes of member ``name``; DataFormatError when missing, too large or corrupt."""
        if _unsafe_member(name) or PurePosixPath(name).is_absolute():
            raise DataFormatError(f"{self.path}: refusing to read {name!r} (a path outside the capture)")
        if not self.exists(name):
            raise DataFormatError(f"{self.where(name)}: missing (expected {what})")
        size = self.size(name)
        if size > max_bytes:
            raise DataFormatError(f"{self.where(name)}: {size} bytes is more than {max_bytes} allowed for {what} (refused)")
        if not self.is_zip:
            return (self.path / name).read_bytes()
        info = self._infos[name]
        if size > (1 << 20) and size > MAX_RATIO * max(info.compress_size, 1):
            raise DataFormatError(
                f"{self.where(name)}: would expand {size / max(info.compress_size, 1):.0f} times "
                f"({info.compress_size} -> {size} bytes): refused as a zip bomb"
            )
        with self._lock:
            try:
                if self._zip is None:
                    self._zip = zipfile.ZipFile(self.path)
                with self._zip.open(info) as fh:
                    data = fh.read(max_bytes + 1)
            except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, RuntimeError) as exc:
                raise DataFormatError(f"{self.where(name)}: cannot read it from the archive: {exc}") from None
        if len(data) != size:
            raise DataFormatError(f"{self.where(name)}: read {len(data)} bytes, the archive declares {size} (corrupt)")
        return data

    def read_json(self, name: str, what: str, max_bytes: int = 64 << 20) -> Any:
        data = self.read(name, max_bytes, what)
        try:
            return json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"{self.where(name)}: expected {what} as JSON, got {exc}") from None
        except RecursionError:
            raise DataFormatError(f"{self.where(name)}: expected {what} as JSON, got nesting too deep to parse") from None


# ----------------------------------------------------------------------------- video


def _import_av(where: str):
    try:
        import av
    except ImportError:
        raise ConfigError(f"{where}: decoding the video needs PyAV: {EXTRA_HINT}") from None
    return av


class VideoFrames:
    """Frame-indexed, lazy access to the frames of a video file (PyAV).

    Opening demuxes the packets once (no decoding) to learn every frame's presentation
    timestamp and where the keyframes are; frame i is the i-th timestamp in presentation
    order. Reading frame i decodes forward from the current position when i lies ahead
    in the same stretch, else seeks to the last keyframe at or before it, so a long
    capture never sits in memory: only the decoder's state and a few recent frames do.
    """

    def __init__(self, path: Path, cache_frames: int = 4) -> None:
        self.path = Path(path)
        from livepose.core.datasets.io import require_file

        require_file(self.path, "the RGB video")
        av = _import_av(str(self.path))
        try:
            with av.open(str(self.path)) as container:
                if not container.streams.video:
                    raise DataFormatError(f"{self.path}: expected a video stream, found none")
                stream = container.streams.video[0]
                self.height = int(stream.codec_context.height)
                self.width = int(stream.codec_context.width)
                self.time_base = stream.time_base
                rate = stream.average_rate
                self.fps = float(rate) if rate else None
                pts, keys = [], []
                for packet in container.demux(stream):
                    if packet.size == 0:  # the flush packet at the end
                        continue
                    if packet.pts is None:
                        raise DataFormatError(f"{self.path}: a video packet has no timestamp; expected an mp4/mov file")
                    pts.append(int(packet.pts))
                    if packet.is_keyframe:
                        keys.append(int(packet.pts))
        except DataFormatError:
            raise
        except (av.error.FFmpegError, OSError, ValueError) as exc:
            raise DataFormatError(f"{self.path}: cannot read the video (truncated or not a video?): {exc}") from None
        if not pts:
            raise DataFormatError(f"{self.path}: the video has no frames (truncated?)")
        if self.height <= 0 or self.width <= 0:
            raise DataFormatError(f"{self.path}: the video stream has no frame size")
        self._pts = np.array(sorted(pts), dtype=np.int64)
        if np.unique(self._pts).size != self._pts.size:
            raise DataFormatError(f"{self.path}: two video frames share a timestamp; cannot index the frames")
        self._keys = np.array(sorted(keys) if keys else [int(self._pts[0])], dtype=np.int64)
        self._cache_frames = int(cache_frames)
        self._reset()

    def _reset(self) -> None:
        self._lock = threading.Lock()
        self._container = None
        self._decoder = None
        self._last_pts: Optional[int] = None
        self._cache: OrderedDict = OrderedDict()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("_lock", "_container", "_decoder", "_cache", "_stream"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset()

    def __len__(self) -> int:
        return int(self._pts.size)

    def close(self) -> None:
        with self._lock:
            if self._container is not None:
                self._container.close()
            self._container, self._decoder, self._last_pts = None, None, None

    def _open(self):
        av = _import_av(str(self.path))
        self._container = av.open(str(self.path))
        self._stream = self._container.streams.video[0]
        self._stream.thread_type = "AUTO"

    def _seek(self, key_pts: int) -> None:
        self._container.seek(int(key_pts), stream=self._stream, backward=True, any_frame=False)
        self._decoder = self._container.decode(self._stream)
        self._last_pts = None

    def read(self, index: int, size: Optional[tuple[int, int]] = None) -> np.ndarray:
        """Frame ``index`` as (H, W, 3) uint8 RGB, resized to ``size`` (height, width) if given."""
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: frame {index} out of range 0..{len(self) - 1}")
        key = (index, size)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit.copy()
            image = self._decode(index, size)
            self._cache[key] = image
            while len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
            return image.copy()

    def _decode(self, index: int, size: Optional[tuple[int, int]]) -> np.ndarray:
        av = _import_av(str(self.path))
        target = int(self._pts[index])
        key_pts = int(self._keys[max(int(np.searchsorted(self._keys, target, side="right")) - 1, 0)])
        try:
            if self._container is None:
                self._open()
            ahead = self._last_pts is not None and target > self._last_pts and key_pts <= self._last_pts
            if self._decoder is None or not ahead:
                self._seek(key_pts)
            for frame in self._decoder:
                if frame.pts is None:
                    continue
                self._last_pts = int(frame.pts)
                if frame.pts == target:
                    if size is not None and tuple(size) != (frame.height, frame.width):
                        return frame.to_ndarray(format="rgb24", width=int(size[1]), height=int(size[0]), interpolation="AREA")
                    return frame.to_ndarray(format="rgb24")
                if frame.pts > target:
                    break
        except (av.error.FFmpegError, OSError, ValueError) as exc:
            self._decoder = None
            raise DataFormatError(f"{self.path}: cannot decode frame {index} (timestamp {target}): {exc}") from None
        self._decoder = None
        raise DataFormatError(
            f"{self.path}: frame {index} (timestamp {target}) could not be decoded: the video ends or breaks before it "
            f"(truncated file?)"
        )
