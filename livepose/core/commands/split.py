"""``livepose split FILE|NAME [--root DIR]``: the scenes of a split file, as one sweep value.

A split file lists scene folder names, one per line (``#`` starts a comment; blank lines
are skipped). ``NAME`` is a split shipped in ``livepose/configs/splits/`` (``scannet_test``:
ScanNet v2's 100 test scenes; ``hololens_sample``). With ``--root`` every scene must be a
folder under it. Prints ``a,b,c`` for ``-m dataset.scene=$(livepose split ...)`` together
with ``'dataset.root=ROOT/${dataset.scene}'`` (docs/running_the_benchmark.md).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Optional

from livepose.core.errors import ConfigError, DataFormatError

__all__ = ["read_split", "split_path", "main"]

#: a scene name that is one folder and one hydra sweep item (no commas, quotes, '=' or '$')
_NAME = re.compile(r"^[A-Za-z0-9._+-]+$")


def split_path(spec: str) -> Path:
    """The split file ``spec`` names: a path, else a shipped split (``scannet_test``)."""
    path = Path(spec)
    if path.is_file():
        return path
    import livepose.configs

    shipped = Path(livepose.configs.__file__).parent / "splits" / f"{spec.removesuffix('.txt')}.txt"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in shipped.parent.glob("*.txt"))
    raise ConfigError(f"split {spec!r}: no such file, and no shipped split of that name (shipped: {', '.join(names)})")


def read_split(path: str | Path, root: Optional[str | Path] = None) -> list[str]:
    """The scene names of a split file, in order; with ``root``, each must be a folder under it.

    Raises ``DataFormatError`` naming the file and line of a malformed or repeated name,
    and ``ConfigError`` listing the scenes missing under ``root``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: cannot read the split file ({exc})") from None
    names: list[str] = []
    seen: dict[str, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        if not _NAME.match(name) or name in (".", ".."):
            raise DataFormatError(f"{path}:{number}: {name!r} is not a scene folder name (expected letters, digits, "
                                  "'.', '_', '+', '-' only: one folder, no path, no comma)")
        if name in seen:
            raise DataFormatError(f"{path}:{number}: scene {name!r} is listed twice (first on line {seen[name]})")
        seen[name] = number
        names.append(name)
    if not names:
        raise DataFormatError(f"{path}: the split lists no scene")
    if root is not None:
        base = Path(root)
        missing = [n for n in names if not (base / n).is_dir()]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            raise ConfigError(f"{path}: {len(missing)} of {len(names)} scenes are not folders under {base}: {shown}")
    return names


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="livepose split", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("split", help="a split file, or the name of a shipped split (scannet_test, hololens_sample)")
    parser.add_argument("--root", default=None, help="check that every scene is a folder under this one")
    args = parser.parse_args(argv)
    print(",".join(read_split(split_path(args.split), args.root)))
    return 0
