"""``livepose bench <name> [overrides]``: run the benchmark module ``livepose.core.bench.<name>``.

Each benchmark is a module with ``main(argv: list[str]) -> int`` that composes its own
config (``configs/bench_<name>.yaml``) and prints a table, then one JSON line.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from typing import Sequence


def available() -> list[str]:
    """Names of the benchmark modules in :mod:`livepose.core.bench`."""
    import livepose.core.bench as pkg

    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))


def main(argv: Sequence[str]) -> int:
    args = list(argv)
    names = available()
    if not args or args[0] in ("-h", "--help"):
        print("usage: livepose bench <name> [hydra overrides]\n\nbenchmarks: " + ", ".join(names))
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in names:
        print(f"livepose bench: unknown benchmark {name!r}; available: {', '.join(names) or '(none)'}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"livepose.core.bench.{name}")
    if any(a in ("-h", "--help") for a in rest):
        print(f"usage: livepose bench {name} [hydra overrides | options]\n\n{(module.__doc__ or '').strip()}")
        return 0
    return int(module.main(rest) or 0)
