"""A third-party method shipped as a wheel with no yaml: found, configured, checked (issue 20's must-show)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from test_conformance import TYPED_PLUGIN

ROOT = Path(__file__).resolve().parents[1]

PYPROJECT = textwrap.dedent(
    """
    [build-system]
    requires = ["setuptools>=68"]
    build-backend = "setuptools.build_meta"

    [project]
    name = "livepose-typed-demo"
    version = "0.0.1"

    [project.entry-points.livepose]
    typed = "typed_method"

    [tool.setuptools]
    packages = ["typed_method"]
    """
)


def _livepose(site: Path, *code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)]), "LIVEPOSE_PLUGINS": ""}
    return subprocess.run([sys.executable, "-c", "\n".join(code)], env=env, capture_output=True, text=True, timeout=300,
                          cwd=site.parent)


@pytest.mark.slow
def test_a_wheel_with_a_typed_config_and_no_yaml_works(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "typed_method").mkdir(parents=True)
    (pkg / "pyproject.toml").write_text(PYPROJECT)
    (pkg / "typed_method" / "__init__.py").write_text(TYPED_PLUGIN)
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                            str(tmp_path / "dist"), str(pkg)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "typed_method/__init__.py" in names and not any(n.endswith(".yaml") for n in names)
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)  # what pip install puts in site-packages

    listed = _livepose(site, "from livepose.core.cli import main", "raise SystemExit(main(['plugins']))")
    assert listed.returncode == 0 and "typed" in listed.stdout, listed.stderr
    shown = _livepose(site, "from livepose.core.cli import main",
                      "raise SystemExit(main(['run', 'method=typed', 'method.voxel_size=0.1', '--cfg', 'job']))")
    assert shown.returncode == 0 and "name: typed" in shown.stdout and "voxel_size: 0.1" in shown.stdout, shown.stderr
    misspelt = _livepose(site, "from livepose.core.cli import main",
                         "raise SystemExit(main(['run', 'method=typed', '+method.voxel_sise=0.1', 'max_frames=3']))")
    assert misspelt.returncode != 0 and "unknown key voxel_sise; valid keys: color, voxel_size" in misspelt.stderr
    checked = _livepose(site, "from livepose.testing import check_method",
                        "print(check_method('typed', strategies=['deintegrate', 'perfect_deintegrate']))")
    assert checked.returncode == 0 and "exact: integrate A, B then de-integrate B gives A" in checked.stdout, checked.stderr
