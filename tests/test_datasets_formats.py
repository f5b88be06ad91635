"""scannet, tum and sevenscenes readers on small fixture folders, including the bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from livepose.core.datasets import open_dataset
from livepose.core.errors import DataFormatError

RNG = np.random.default_rng(0)


def _rgb(path: Path, h: int, w: int) -> None:
    Image.fromarray(RNG.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


def _depth(path: Path, h: int, w: int, value: int) -> None:
    d = np.full((h, w), value, dtype=np.uint16)
    d[0, 0] = 0
    Image.fromarray(d).save(path)


def _pose(i: int) -> np.ndarray:
    p = np.eye(4)
    p[:3, 3] = [0.1 * i, 0.2, 0.3]
    return p


# ----------------------------------------------------------------------------- scannet


def make_scannet(root: Path, n: int = 3) -> Path:
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True)
    for i in range(n):
        _rgb(root / "color" / f"{i}.jpg", 24, 32)  # colour larger than depth, like 1296x968 vs 640x480
        _depth(root / "depth" / f"{i}.png", 12, 16, 1500 + i)
        np.savetxt(root / "pose" / f"{i}.txt", _pose(i))
    np.savetxt(root / "pose" / "1.txt", np.full((4, 4), -np.inf))  # lost tracking
    Kc = np.eye(4)
    Kc[:3, :3] = [[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]
    Kd = np.eye(4)
    Kd[:3, :3] = [[15.0, 0, 7.5], [0, 15.0, 5.5], [0, 0, 1]]
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", Kc)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", Kd)
    return root


def test_scannet_loads_and_resizes(tmp_path):
    ds = open_dataset({"name": "scannet", "root": str(make_scannet(tmp_path / "scene0000_00"))})
    assert len(ds) == 3 and ds.image_size == (12, 16) and ds.scene == "scene0000_00"
    f = ds[2]
    assert f.image.shape == (12, 16, 3) and f.depth.shape == (12, 16)
    assert f.depth[5, 5] == pytest.approx(1.502) and f.depth[0, 0] == 0
    assert f.intrinsics[0, 0] == pytest.approx(15.0)  # colour intrinsics scaled by 1/2
    assert not np.isfinite(ds.gt_poses[1]).any()  # -inf pose: lost
    np.testing.assert_allclose(ds.gt_poses[2], _pose(2))
    big = open_dataset({"name": "scannet", "root": str(tmp_path / "scene0000_00"), "height": 24, "width": 32})
    assert big[0].depth.shape == (24, 32) and big[0].intrinsics[0, 0] == pytest.approx(30.0)


def test_scannet_bad_inputs(tmp_path):
    root = make_scannet(tmp_path / "a")
    (root / "pose" / "2.txt").unlink()
    with pytest.raises(DataFormatError, match=r"pose: expected one file per colour frame \(3 in color/\), got 2; missing \[2\]"):
        open_dataset({"name": "scannet", "root": str(root)})
    root = make_scannet(tmp_path / "b")
    (root / "pose" / "2.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1\n")
    with pytest.raises(DataFormatError, match=r"2\.txt: expected a 4x4 camera-to-world pose.* 16 numbers, got 11"):
        open_dataset({"name": "scannet", "root": str(root)})
    root = make_scannet(tmp_path / "c")
    (root / "intrinsic" / "intrinsic_depth.txt").write_text("15 0 7.5\n0 15 5.5\n0 0 1\n")
    with pytest.raises(DataFormatError, match=r"intrinsic_depth\.txt: expected the 4x4 depth intrinsics as 4x4 = 16 numbers, got 9"):
        open_dataset({"name": "scannet", "root": str(root)})
    root = make_scannet(tmp_path / "d")
    (root / "intrinsic" / "intrinsic_color.txt").unlink()
    with pytest.raises(DataFormatError, match=r"intrinsic_color\.txt: missing file"):
        open_dataset({"name": "scannet", "root": str(root)})


def test_scannet_livepose_file_is_offered_to_the_stream(tmp_path, monkeypatch):
    from livepose.core.posestream import make_posestream

    root = make_scannet(tmp_path / "s")
    (root / "livepose_poses.txt").write_text("0 0 1 0 0 0 0 1 0 0 0 0 1 0\n2 1 1 0 0 5 0 1 0 0 0 0 1 0\n")
    ds = open_dataset({"name": "scannet", "root": str(root)})
    s = make_posestream({"name": "livepose", "file": "???"}, ds)
    assert s.poses_at(2, 3)[1, 0, 3] == 5.0


# ----------------------------------------------------------------------------- tum


def make_tum(root: Path, n: int = 4) -> Path:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth maps"]
    for i in range(n):
        t = 100.0 + i / 30
        _rgb(root / "rgb" / f"{t:.6f}.png", 12, 16)
        _depth(root / "depth" / f"{t + 0.004:.6f}.png", 12, 16, 5000 + 50 * i)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(3 * n + 3):
        t = 99.99 + k / 90
        yaw = 0.1 * k
        gt.append(f"{t:.4f} {0.01 * k:.4f} 0 0 0 0 {np.sin(yaw / 2):.8f} {np.cos(yaw / 2):.8f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root


def _tum(root: Path, **kw):
    return open_dataset({"name": "tum", "root": str(root), **kw})


def test_tum_loads_associates_interpolates(tmp_path):
    ds = _tum(make_tum(tmp_path / "fr1"), fx=10.0, fy=10.0, cx=7.5, cy=5.5)
    assert len(ds) == 4 and ds.image_size == (12, 16)
    f = ds[1]
    assert f.depth[3, 3] == pytest.approx(1.01)  # 5050 / 5000
    assert f.intrinsics[0, 0] == 10.0
    # t = 100 + 1/30: ground truth interpolated between samples at 99.99 + k/90
    t = 100.0 + 1 / 30
    k = (t - 99.99) * 90
    assert ds.gt_poses[1][0, 3] == pytest.approx(0.01 * k, abs=1e-4)
    yaw = np.arctan2(ds.gt_poses[1][1, 0], ds.gt_poses[1][0, 0])
    assert yaw == pytest.approx(0.1 * k, abs=1e-3)
    assert np.allclose(ds.gt_poses[1][:3, :3] @ ds.gt_poses[1][:3, :3].T, np.eye(3))


def test_tum_bad_inputs(tmp_path):
    root = make_tum(tmp_path / "a")
    (root / "groundtruth.txt").unlink()
    with pytest.raises(DataFormatError, match=r"groundtruth\.txt: missing file"):
        _tum(root)
    root = make_tum(tmp_path / "b")
    lines = (root / "depth.txt").read_text().splitlines()
    (root / "depth.txt").write_text("\n".join(lines[:2]) + "\n")  # one depth for four colour images
    with pytest.raises(DataFormatError, match=r"depth\.txt: expected a depth image within 0.02 s of each of the 4 entries of rgb\.txt, matched only 1"):
        _tum(root)
    root = make_tum(tmp_path / "c")
    lines = (root / "groundtruth.txt").read_text().splitlines()
    lines[3] = "100.01 0 0 0 0 0 0.5"
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"groundtruth\.txt:4: expected 8 fields"):
        _tum(root)
    lines[3] = "100.01 0 0 0 0 0 0.5 0.5"
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"groundtruth\.txt:4: expected a finite pose with a unit quaternion"):
        _tum(root)
    root = make_tum(tmp_path / "d")
    with pytest.raises(Exception, match=r"dataset.fx: expected a finite number > 0, got -1"):
        _tum(root, fx=-1.0)
    (root / "K.txt").write_text("10 0 7.5\n0 10 5.5\n0 0\n")
    with pytest.raises(DataFormatError, match=r"K\.txt: expected 3x3 camera intrinsics as 3x3 = 9 numbers, got 8"):
        _tum(root)
    (root / "K.txt").write_text("12 0 7.5\n0 12 5.5\n0 0 1\n")
    assert _tum(root)[0].intrinsics[0, 0] == 12.0
    with pytest.raises(DataFormatError, match=r"cam\.txt: missing file"):
        _tum(root, intrinsics_file="cam.txt")


# ----------------------------------------------------------------------------- 7-scenes


def make_sevenscenes(root: Path, n: int = 3, intrinsics_in_parent: bool = False) -> Path:
    root.mkdir(parents=True)
    for i in range(n):
        _rgb(root / f"frame-{i:06d}.color.png", 12, 16)
        d = np.full((12, 16), 2000, dtype=np.uint16)
        d[1, 1] = 65535
        Image.fromarray(d).save(root / f"frame-{i:06d}.depth.png")
        np.savetxt(root / f"frame-{i:06d}.pose.txt", _pose(i))
    k_dir = root.parent if intrinsics_in_parent else root
    np.savetxt(k_dir / "camera-intrinsics.txt", [[14.6, 0, 8], [0, 14.6, 6], [0, 0, 1]])
    return root


def test_sevenscenes_loads(tmp_path):
    ds = open_dataset({"name": "sevenscenes", "root": str(make_sevenscenes(tmp_path / "chess" / "seq-01", intrinsics_in_parent=True))})
    assert len(ds) == 3 and ds.scene == "chess/seq-01"
    f = ds[1]
    assert f.name == "frame-000001" and f.depth[1, 1] == 0 and f.depth[2, 2] == pytest.approx(2.0)
    np.testing.assert_allclose(f.gt_pose, _pose(1))
    assert f.intrinsics[0, 0] == pytest.approx(14.6)


def test_sevenscenes_bad_inputs(tmp_path):
    root = make_sevenscenes(tmp_path / "a")
    (root / "frame-000001.depth.png").unlink()
    with pytest.raises(DataFormatError, match=r"expected one frame-XXXXXX\.depth\.png per colour frame \(3 colour frames\), got 2; missing frames \[1\]"):
        open_dataset({"name": "sevenscenes", "root": str(root)})
    root = make_sevenscenes(tmp_path / "b")
    (root / "frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0 x\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"frame-000002\.pose\.txt:2: expected .*non-numeric"):
        open_dataset({"name": "sevenscenes", "root": str(root)})
    root = make_sevenscenes(tmp_path / "c")
    (root / "camera-intrinsics.txt").write_text("14.6 0 8\n0 14.6 6\n")
    with pytest.raises(DataFormatError, match=r"camera-intrinsics\.txt: expected 3x3 camera intrinsics .* got 6"):
        open_dataset({"name": "sevenscenes", "root": str(root)})
    (root / "camera-intrinsics.txt").unlink()
    with pytest.raises(DataFormatError, match=r"camera-intrinsics\.txt: missing file"):
        open_dataset({"name": "sevenscenes", "root": str(root)})
