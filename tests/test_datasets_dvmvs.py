"""dvmvs reader: the real hololens sample and small fixture folders with bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from livepose.core.datasets import dataset_specs, open_dataset
from livepose.core.errors import ConfigError, DataFormatError


def _pose(i: int) -> np.ndarray:
    p = np.eye(4)
    p[:3, 3] = [0.1 * i, 0.0, 0.02 * i]
    return p


def make_dvmvs(root: Path, n: int = 3, h: int = 12, w: int = 16) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        name = f"{i * 2 + 3:05d}.png"  # gaps in the names, like the real sample
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(root / "images" / name)
        Image.fromarray(np.full((h, w), 1000 + i, dtype=np.uint16)).save(root / "depth" / name)
    np.savetxt(root / "poses.txt", np.stack([_pose(i).reshape(-1) for i in range(n)]))
    np.savetxt(root / "K.txt", np.array([[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]]))
    return root


def _open(root: Path, **extra):
    return open_dataset({"name": "dvmvs", "root": str(root), **extra})


def test_dvmvs_fixture_loads(tmp_path):
    ds = _open(make_dvmvs(tmp_path / "s"))
    assert len(ds) == 3 and ds.image_size == (12, 16) and ds.has_depth
    f = ds[2]
    assert f.index == 2 and f.name == "00007"
    assert f.image.dtype == np.uint8 and f.image.shape == (12, 16, 3)
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, 1.002)
    np.testing.assert_allclose(f.gt_pose, _pose(2))
    np.testing.assert_allclose(ds.gt_poses[1], _pose(1))


def test_dvmvs_resize_scales_intrinsics(tmp_path):
    ds = _open(make_dvmvs(tmp_path / "s"), height=6, width=8)
    f = ds[0]
    assert f.image.shape == (6, 8, 3) and f.depth.shape == (6, 8)
    assert f.intrinsics[0, 0] == pytest.approx(5.0) and f.intrinsics[1, 1] == pytest.approx(5.0)


def test_dvmvs_missing_root_is_config_error(tmp_path):
    with pytest.raises(ConfigError, match="dataset.root"):
        open_dataset({"name": "dvmvs", "root": "???"})
    with pytest.raises(ConfigError, match="not a folder"):
        _open(tmp_path / "nope")


def test_dvmvs_missing_poses_file(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    (root / "poses.txt").unlink()
    with pytest.raises(DataFormatError, match=r"poses\.txt.*missing"):
        _open(root)


def test_dvmvs_frame_count_mismatch(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    lines = (root / "poses.txt").read_text().splitlines()
    (root / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.txt: expected 3 poses .* got 2"):
        _open(root)
    root2 = make_dvmvs(tmp_path / "s2")
    (root2 / "depth" / "00003.png").unlink()
    with pytest.raises(DataFormatError, match=r"depth: expected 3 depth PNGs"):
        _open(root2)


def test_dvmvs_malformed_pose(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    lines = (root / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:15])
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.txt:2: expected 16 numbers"):
        _open(root)
    lines[1] = lines[0].replace(lines[0].split()[3], "abc", 1)
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"poses\.txt:2: .*non-numeric"):
        _open(root)


def test_dvmvs_malformed_intrinsics(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    (root / "K.txt").write_text("10 0 8\n0 10 6\n")
    with pytest.raises(DataFormatError, match=r"K\.txt: expected 3x3 camera intrinsics as 3x3 = 9 numbers, got 6"):
        _open(root)
    (root / "K.txt").write_text("-10 0 8\n0 10 6\n0 0 1\n")
    with pytest.raises(DataFormatError, match=r"K\.txt: expected a pinhole intrinsics matrix"):
        _open(root)


def test_registered_names():
    names = {s.name for s in dataset_specs()}
    assert {"dvmvs", "synthetic", "scannet", "tum", "sevenscenes"} <= names


@pytest.mark.shared
def test_hololens_sample_loads(hololens_dir):
    ds = _open(hololens_dir)
    assert len(ds) == 373 and ds.image_size == (360, 540)
    f0 = ds[0]
    assert f0.name == "00003" and f0.depth is not None and f0.depth.max() > 0.5
    assert np.isfinite(ds.gt_poses).all()
    assert f0.intrinsics[0, 0] == pytest.approx(495.5677, abs=1e-3)


@pytest.mark.shared
def test_hololens_config_resolves_shared(hololens_dir, monkeypatch):
    """dataset=hololens finds the sample through ${oc.env:LIVEPOSE_SHARED,../shared}."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    monkeypatch.setenv("LIVEPOSE_SHARED", str(hololens_dir.parent.parent))
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="livepose.configs", version_base="1.3"):
        cfg = compose(config_name="dataset/hololens")
    ds = open_dataset(cfg.dataset)
    assert len(ds) == 373 and ds.scene == "hololens-000"
