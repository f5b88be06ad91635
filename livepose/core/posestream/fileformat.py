"""The LivePose pose-stream text format: one pose estimate per line, 14 numbers.

::

    <issued> <frame> r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2

``issued`` is the index of the frame at which the SLAM system issued the estimate,
``frame`` the frame it refers to (``frame <= issued``), then the 3x4 camera-to-world
matrix (metres, OpenCV camera axes) row-major. Non-finite coefficients (``nan``,
``inf``) mean tracking was lost for that frame; a finite 3x3 block must be a rotation
(orthonormal within :data:`~livepose.core.validation.ROTATION_TOLERANCE`, det +1) and
the translation within :data:`~livepose.core.validation.MAX_TRANSLATION_M`. Indices are
integers in 0 .. 2^53 - 1. Lines end in LF, CRLF or CR. Blank lines and ``#`` comment
lines are ignored; a file with no estimate at all is refused. Estimates issued at the same index form one update event; at time t the pose
of frame f is the last estimate for f issued at or before t (file order breaks ties).

The reader parses the whole buffer with numpy (a few million lines in seconds) and only
falls back to a line-by-line scan to name the first bad line in its error message.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Union

import numba
import numpy as np

from livepose.core.errors import DataFormatError
from livepose.core.posestream.stream import PoseStream

N_FIELDS = 14
_CHUNK_BYTES = 32 << 20


PathLike = Union[str, os.PathLike]


@numba.njit(cache=True, nogil=True)
def _tokens_per_line(buf: np.ndarray) -> np.ndarray:
    """Number of whitespace-separated tokens on each line of ``buf`` (uint8 bytes), one pass."""
    n_lines = 0
    for i in range(buf.size):
        if buf[i] == 10:
            n_lines += 1
    if buf.size and buf[buf.size - 1] != 10:
        n_lines += 1
    counts = np.zeros(n_lines, dtype=np.int64)
    line = 0
    in_token = False
    for i in range(buf.size):
        c = buf[i]
        space = c == 32 or (9 <= c <= 13)
        if not space and not in_token:
            counts[line] += 1
        in_token = not space
        if c == 10:
            line += 1
    return counts


def _describe_line(path: Path, lineno: int, line: str) -> str:
    """The error message for one bad line (wrong field count or a non-number)."""
    fields = line.split()
    if len(fields) != N_FIELDS:
        return (
            f"{path}:{lineno}: expected {N_FIELDS} numbers (issued frame, frame, 12 coefficients of the 3x4 "
            f"camera-to-world matrix), got {len(fields)} fields"
        )
    for k, tok in enumerate(fields):
        try:
            float(tok)
        except ValueError:
            return f"{path}:{lineno}: field {k + 1} is not a number: {tok[:40]!r}"
    return f"{path}:{lineno}: cannot parse {line.strip()[:80]!r}"


def _scan_for_bad_line(path: Path, text: str, first_lineno: int) -> DataFormatError:
    """Slow path: walk the lines of a chunk that failed the fast parse, name the first bad one."""
    for k, line in enumerate(text.split("\n")):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        ok = len(fields) == N_FIELDS
        if ok:
            try:
                [float(t) for t in fields]
            except ValueError:
                ok = False
        if not ok:
            return DataFormatError(_describe_line(path, first_lineno + k, line))
    return DataFormatError(f"{path}: could not be parsed as a LivePose pose stream")


def _parse_chunk(path: Path, raw: bytes, first_lineno: int) -> tuple[np.ndarray, np.ndarray]:
    """Parse one chunk of whole lines: (rows (n, 14) float64, 1-based line number of each row)."""
    if b"#" in raw:  # comment lines: blank them out so line numbers stay right
        lines = raw.split(b"\n")
        raw = b"\n".join(b"" if ln.lstrip().startswith(b"#") else ln for ln in lines)
    buf = np.frombuffer(raw, dtype=np.uint8)
    counts = _tokens_per_line(buf)
    bad = np.flatnonzero((counts != 0) & (counts != N_FIELDS))
    text = raw.decode("utf-8", errors="replace")
    if not counts.any():  # only blank and comment lines
        return np.zeros((0, N_FIELDS)), np.zeros(0, dtype=np.int64)
    if bad.size:
        k = int(bad[0])
        return_line = text.split("\n")[k]
        raise DataFormatError(_describe_line(path, first_lineno + k, return_line))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            values = np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            raise _scan_for_bad_line(path, text, first_lineno) from None
    rows_lines = np.flatnonzero(counts == N_FIELDS) + first_lineno
    if values.size != rows_lines.size * N_FIELDS:
        raise _scan_for_bad_line(path, text, first_lineno)
    return values.reshape(-1, N_FIELDS), rows_lines


def read_posestream(path: PathLike) -> PoseStream:
    """Read a LivePose pose-stream file into a :class:`PoseStream` (sorted by issuing index,
    file order kept within one index).

    Raises :class:`DataFormatError` with ``file:line`` for a wrong field count, a
    non-number, a negative or non-integer index, or an estimate for a frame after its
    issuing frame.
    """
    path = Path(path)
    if not path.is_file():
        if path.is_dir():
            raise DataFormatError(f"{path}: is a folder; expected a LivePose pose-stream file ({N_FIELDS} numbers per line)")
        raise DataFormatError(f"{path}: missing pose-stream file (expected LivePose format, {N_FIELDS} numbers per line)")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the pose-stream file ({exc.strerror or exc})") from None
    if b"\r" in data:  # CRLF (Windows) and CR-only (classic Mac) line endings: one line each
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    parts, lines = [], []
    pos, lineno = 0, 1
    while pos < len(data):
        end = min(pos + _CHUNK_BYTES, len(data))
        if end < len(data):
            nl = data.rfind(b"\n", pos, end)
            end = nl + 1 if nl >= pos else (data.find(b"\n", end) + 1 or len(data))
        chunk = data[pos:end]
        rows, row_lines = _parse_chunk(path, chunk, lineno)
        parts.append(rows)
        lines.append(row_lines)
        lineno += chunk.count(b"\n")
        pos = end
    rows = np.concatenate(parts) if parts else np.zeros((0, N_FIELDS))
    row_lines = np.concatenate(lines) if lines else np.zeros(0, dtype=np.int64)
    if rows.shape[0] == 0:
        what = "is empty" if not data.strip() else "holds no pose estimate (only blank or comment lines)"
        raise DataFormatError(f"{path}: {what}; expected LivePose estimates, {N_FIELDS} numbers per line "
                              "(issued frame, frame, 3x4 camera-to-world row-major)")
    return _rows_to_stream(path, rows, row_lines)


#: the largest index the reader accepts: every integer up to it is exact in the float64 parse
MAX_INDEX = 2**53 - 1


def _rows_to_stream(path: Path, rows: np.ndarray, row_lines: np.ndarray) -> PoseStream:
    idx = rows[:, :2]
    for col, what in ((0, "issuing frame index"), (1, "frame index")):
        v = idx[:, col]
        bad = ~np.isfinite(v) | (v != np.round(v))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataFormatError(f"{path}:{row_lines[k]}: field {col + 1} ({what}) must be a non-negative integer, got {float(v[k])!r}")
        neg = v < 0
        if neg.any():
            k = int(np.flatnonzero(neg)[0])
            raise DataFormatError(f"{path}:{row_lines[k]}: field {col + 1} ({what}) must be a non-negative integer, got {int(v[k])}")
        huge = v > MAX_INDEX
        if huge.any():
            k = int(np.flatnonzero(huge)[0])
            raise DataFormatError(f"{path}:{row_lines[k]}: field {col + 1} ({what}) is {float(v[k]):.6g}, beyond the largest "
                                  f"index this reader takes exactly (2^53 - 1)")
    issued = idx[:, 0].astype(np.int64)
    frame = idx[:, 1].astype(np.int64)
    future = frame > issued
    if future.any():
        k = int(np.flatnonzero(future)[0])
        raise DataFormatError(
            f"{path}:{row_lines[k]}: an estimate for frame {frame[k]} issued at frame {issued[k]}: "
            f"expected frame <= issuing frame (a SLAM system cannot estimate a future frame)"
        )
    poses = np.zeros((rows.shape[0], 4, 4))
    poses[:, :3, :] = rows[:, 2:].reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    _check_rigid(path, poses, row_lines)
    meta = {"file": str(path)}
    if issued.size and np.any(np.diff(issued) < 0):
        order = np.argsort(issued, kind="stable")
        issued, frame, poses = issued[order], frame[order], poses[order]
        meta["sorted"] = True
    return PoseStream(issued=issued, frame=frame, poses=poses, meta=meta)


def _check_rigid(path: Path, poses: np.ndarray, row_lines: np.ndarray) -> None:
    """A finite estimate must be a rigid motion of a plausible size (file:line of the first that is not)."""
    from livepose.core.validation import MAX_TRANSLATION_M, far_translation, non_rigid, rigid_message

    bad = non_rigid(poses)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataFormatError(f"{path}:{row_lines[k]}: the estimate is not a camera-to-world rigid motion: {rigid_message(poses, k)}")
    far = far_translation(poses)
    if far.any():
        k = int(np.flatnonzero(far)[0])
        raise DataFormatError(f"{path}:{row_lines[k]}: translation {poses[k, :3, 3].tolist()} is beyond {MAX_TRANSLATION_M:g} m "
                              "from the origin (a corrupt estimate; use nan for a lost frame)")


def format_rows(stream: PoseStream) -> np.ndarray:
    """(M, 14) float64 rows of ``stream`` as the file stores them."""
    rows = np.empty((len(stream), N_FIELDS))
    rows[:, 0] = stream.issued
    rows[:, 1] = stream.frame
    rows[:, 2:] = np.asarray(stream.poses)[:, :3, :].reshape(-1, 12)
    return rows


def write_posestream(path: PathLike, stream: PoseStream, header: str = "") -> Path:
    """Write ``stream`` in the LivePose format; floats as ``%.17g`` so reading it back is exact.

    ``header`` lines are written as ``#`` comments. Written to a temporary file first,
    then renamed: a full disk never leaves a truncated stream.
    """
    from livepose.core.atomic import ensure_dir, replacing

    path = Path(path)
    if path.is_dir():
        from livepose.core.errors import OutputError

        raise OutputError(f"{path}: is a folder; expected the name of the pose-stream file to write")
    ensure_dir(path.parent)
    with replacing(path) as tmp:
        _write_rows(tmp, stream, header)
    return path


def _write_rows(path: Path, stream: PoseStream, header: str) -> None:
    issued = np.asarray(stream.issued, dtype=np.int64)
    frame = np.asarray(stream.frame, dtype=np.int64)
    coeffs = np.asarray(stream.poses, dtype=np.float64)[:, :3, :].reshape(-1, 12)
    line_fmt = "%d %d" + " %.17g" * 12 + "\n"
    with open(path, "w", encoding="ascii") as fh:
        for line in header.splitlines():
            fh.write(f"# {line}\n")
        step = 50_000
        for s in range(0, issued.size, step):
            e = min(s + step, issued.size)
            flat = np.empty((e - s, N_FIELDS), dtype=object)
            flat[:, 0] = issued[s:e].tolist()
            flat[:, 1] = frame[s:e].tolist()
            flat[:, 2:] = coeffs[s:e].tolist()
            fh.write((line_fmt * (e - s)) % tuple(flat.ravel().tolist()))
