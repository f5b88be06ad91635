"""Every hook in hookspecs.py is documented in docs/plugin_hooks.md with its arguments."""

import inspect
from pathlib import Path

from livepose.core import hookspecs

DOC = Path(__file__).resolve().parents[1] / "docs" / "plugin_hooks.md"


def _hooks():
    return [
        (name, fn)
        for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
        if hasattr(fn, "livepose_spec")
    ]


def test_every_hook_is_documented():
    text = DOC.read_text()
    hooks = _hooks()
    assert len(hooks) >= 5
    for name, fn in hooks:
        args = ", ".join(inspect.signature(fn).parameters)
        assert f"## {name}({args})" in text, f"docs/plugin_hooks.md lacks a '## {name}({args})' heading"
        assert fn.__doc__ and ":return:" in fn.__doc__, f"hookspec {name} lacks a documented return"
