"""Output files written atomically: a temporary file beside the target, then ``os.replace``.

WHY: a full disk, a kill or a crash while a file is written must never leave a
truncated mesh or metrics.json where a complete one (or none) was. Every failure to
write is an :class:`~livepose.core.errors.OutputError` naming the file, and the
temporary file is removed.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator, Union

from livepose.core.errors import OutputError

__all__ = ["replacing", "write_text", "ensure_dir", "output_error"]

PathLike = Union[str, os.PathLike]


def output_error(path: PathLike, exc: OSError, what: str = "write") -> OutputError:
    """An OutputError for ``exc`` naming ``path`` (``strerror`` instead of Python's repr)."""
    reason = exc.strerror or str(exc)
    return OutputError(f"{path}: cannot {what} ({reason})")


def ensure_dir(path: PathLike) -> Path:
    """``path`` as a created folder; OutputError when it cannot be (a file in the way, read-only parent)."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{p}: expected a folder for the output, but a file is in the way") from None
    except OSError as exc:
        raise output_error(p, exc, "create the output folder") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{p}: the output folder is not writable")
    return p


@contextlib.contextmanager
def replacing(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on failure it is removed.

    The temporary name keeps ``path``'s suffix (writers such as trimesh pick the format from it).
    """
    target = Path(path)
    tmp = target.with_name(f".{target.stem}.tmp{target.suffix}")
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as exc:
        _remove(tmp)
        raise output_error(target, exc) from None
    except BaseException:
        _remove(tmp)
        raise


def write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with replacing(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass
