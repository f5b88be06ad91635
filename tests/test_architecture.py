"""Dependencies point inward (docs/architecture.md): checked on the import graph.

- core never imports a plugin; a plugin never imports another plugin;
- the TSDF engine and the metrics are leaves: they import nothing of the scheduler,
  the datasets, the evaluation protocol or any method.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "livepose"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    module = ".".join(path.relative_to(PKG.parent).with_suffix("").parts)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against this module's package
                base = module.split(".")[: -node.level]
                found.add(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                found.add(node.module)
    return found


def _files(sub: str):
    return sorted((PKG / sub).rglob("*.py"))


def test_core_never_imports_plugins():
    for path in _files("core"):
        bad = [m for m in _imports(path) if m.startswith("livepose.plugins")]
        assert not bad, f"{path.relative_to(PKG.parent)} imports {bad}: core reaches methods only through hooks"


def test_plugins_do_not_import_each_other():
    for plugin_dir in sorted(p for p in (PKG / "plugins").iterdir() if p.is_dir() and p.name != "__pycache__"):
        own = f"livepose.plugins.{plugin_dir.name}"
        for path in plugin_dir.rglob("*.py"):
            bad = [m for m in _imports(path) if m.startswith("livepose.plugins.") and not m.startswith(own)]
            assert not bad, f"{path.relative_to(PKG.parent)} imports another plugin: {bad}"


def test_tsdf_engine_and_metrics_are_leaves():
    leaves = _files("core/tsdf") + [PKG / "core" / "evaluation" / "metrics.py"]
    allowed = ("livepose.core.tsdf", "livepose.core.errors", "livepose.core.evaluation.metrics")
    for path in leaves:
        if not path.exists():
            continue
        bad = [m for m in _imports(path) if m.startswith("livepose") and not m.startswith(allowed)]
        assert not bad, f"{path.relative_to(PKG.parent)} is a leaf module but imports {bad}"
