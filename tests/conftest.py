"""Shared fixtures.

``shared_dir`` points at ``../shared`` beside the project (the hololens sample, the
official DeepVideoMVS weights). A test that needs it is skipped when it is missing on a
developer's machine, but *fails* under CI (``CI=true``), so CI cannot pass by skipping.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]  # tests/test_conformance.py runs livepose's pytest plugin in a child pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LIVEPOSE_SHARED", ROOT.parent / "shared")).resolve()


def _require(path: Path) -> Path:
    if not path.exists():
        msg = f"needs {path} (the ../shared folder beside the project)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg + "; under CI=true this is a failure, not a skip")
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def hololens_dir() -> Path:
    return _require(SHARED / "data" / "hololens-000")


@pytest.fixture(scope="session")
def dvmvs_weights_dir() -> Path:
    return _require(SHARED / "weights" / "deepvideomvs")


@pytest.fixture
def keep_logging():
    """hydra points the root logger at the run directory and the captured stderr; undo that.

    Modules that start runs use it for every test: ``pytestmark = pytest.mark.usefixtures("keep_logging")``.
    """
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(autouse=True)
def _fresh_plugin_manager():
    """Each test starts from the installed plugins only."""
    from livepose.core.plugins import reset_plugin_manager

    reset_plugin_manager()
    yield
    reset_plugin_manager()


@pytest.fixture
def one_torch_thread():
    """The machines are shared: one torch thread keeps the network tests fast and fair.

    Modules use it for every test: ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
