"""``posestream=trajectory``: TUM / KITTI trajectory files as the pose stream."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from capture_fixtures import dataset_arrays, write_dvmvs, write_strayscanner, write_tum_trajectory
from livepose.core.datasets import open_dataset
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream import make_posestream

N = 16


@pytest.fixture(scope="module")
def scene():
    ds = open_dataset({"name": "synthetic", "n_frames": N, "height": 48, "width": 64, "loops": 0.15})
    return dataset_arrays(ds)


@pytest.fixture(scope="module")
def stray(scene, tmp_path_factory):
    imgs, deps, P, K = scene
    return open_dataset({"name": "strayscanner", "root": str(write_strayscanner(tmp_path_factory.mktemp("s") / "cap", imgs, deps, P, K))})


@pytest.fixture(scope="module")
def dvmvs(scene, tmp_path_factory):
    imgs, deps, P, K = scene
    return open_dataset({"name": "dvmvs", "root": str(write_dvmvs(tmp_path_factory.mktemp("d") / "scene", imgs, deps, P, K))})


def _traj(ds, **kw):
    return make_posestream({"name": "trajectory", **kw}, ds)


def test_tum_trajectory_matched_by_timestamp(stray, scene, tmp_path):
    P = scene[2]
    t = stray.timestamps
    keep = [k for k in range(N) if k not in (4, 9)]  # two frames without a pose (tracking lost)
    f = write_tum_trajectory(tmp_path / "traj.txt", t[keep] + 0.004, P[keep])  # a few ms off the frame clock
    s = _traj(stray, file=str(f))
    assert s.meta["match"] == "timestamp" and s.meta["matched"] == N - 2
    np.testing.assert_array_equal(s.issued, np.arange(N))
    np.testing.assert_array_equal(s.frame, np.arange(N))
    got = s.poses_at(N, N)
    np.testing.assert_allclose(got[keep], P[keep], atol=1e-9)
    assert not np.isfinite(got[4]).any() and not np.isfinite(got[9]).any()
    # too far from every frame: a clock mismatch is named with both spans
    far = write_tum_trajectory(tmp_path / "far.txt", t + 1000.0, P)
    with pytest.raises(DataFormatError, match=r"far\.txt: no pose within 0\.02 s of any frame: the trajectory spans 1000\.000\.\.1000\.500 s"):
        _traj(stray, file=str(far))
    # or matched by line order instead
    s = _traj(stray, file=str(far), match="line")
    np.testing.assert_allclose(s.poses_at(N, N), P, atol=1e-9)


def test_kitti_and_line_matching_without_timestamps(dvmvs, scene, tmp_path):
    P = scene[2]
    f = tmp_path / "kitti.txt"
    np.savetxt(f, P[:10, :3, :].reshape(10, 12), fmt="%.17g")
    s = _traj(dvmvs, file=str(f), format="kitti")
    assert s.meta["match"] == "line"
    got = s.poses_at(N, N)
    np.testing.assert_allclose(got[:10], P[:10], atol=1e-12)
    assert not np.isfinite(got[10:]).any()  # frames after the file's last line: lost
    tum = write_tum_trajectory(tmp_path / "t.txt", np.arange(N) * 0.1, P)
    np.testing.assert_allclose(_traj(dvmvs, file=str(tum)).poses_at(N, N), P, atol=1e-9)  # auto -> line


def test_trajectory_conventions(dvmvs, scene, tmp_path, caplog):
    P = scene[2]
    w2c = np.linalg.inv(P)
    f = tmp_path / "w2c.txt"
    np.savetxt(f, w2c[:, :3, :].reshape(N, 12), fmt="%.17g")
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        s = _traj(dvmvs, file=str(f), format="kitti")
    assert any("poses look like world-to-camera" in w for w in s.meta["warnings"]), s.meta["warnings"]
    assert any("world-to-camera" in r.getMessage() for r in caplog.records if r.name == "livepose.conventions")
    s = _traj(dvmvs, file=str(f), format="kitti", convention="w2c")
    np.testing.assert_allclose(s.poses_at(N, N), P, atol=1e-9)
    assert s.meta["warnings"] == []
    gl = tmp_path / "gl.txt"
    np.savetxt(gl, (P @ np.diag([1.0, -1, -1, 1]))[:, :3, :].reshape(N, 12), fmt="%.17g")
    np.testing.assert_allclose(_traj(dvmvs, file=str(gl), format="kitti", axes="opengl").poses_at(N, N), P, atol=1e-9)
    mm = tmp_path / "mm.txt"
    Pmm = P.copy()
    Pmm[:, :3, 3] *= 1000
    np.savetxt(mm, Pmm[:, :3, :].reshape(N, 12), fmt="%.17g")
    np.testing.assert_allclose(_traj(dvmvs, file=str(mm), format="kitti", scale=0.001).poses_at(N, N), P, atol=1e-9)


def test_trajectory_bad_inputs(dvmvs, stray, scene, tmp_path):
    P = scene[2]
    with pytest.raises(ConfigError, match=r"posestream\.file is required"):
        _traj(dvmvs, file="???")
    with pytest.raises(DataFormatError, match=r"nope\.txt: missing trajectory file"):
        _traj(dvmvs, file=str(tmp_path / "nope.txt"))
    f = tmp_path / "t.txt"
    f.write_text("# tum\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"t\.txt:3: expected 8 numbers \(timestamp tx ty tz qx qy qz qw\), got 7 fields"):
        _traj(dvmvs, file=str(f))
    f.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 x 0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"t\.txt:2: expected 8 numbers .* non-numeric text"):
        _traj(dvmvs, file=str(f))
    f.write_text("0.0 1 2 3 0 0 0 3\n")
    with pytest.raises(DataFormatError, match=r"t\.txt:1: expected a unit quaternion qx qy qz qw, got norm 3\.0000"):
        _traj(dvmvs, file=str(f))
    f.write_text("# nothing\n")
    with pytest.raises(DataFormatError, match=r"t\.txt: expected .* lines, found none"):
        _traj(dvmvs, file=str(f))
    long = tmp_path / "long.txt"
    np.savetxt(long, np.tile(np.eye(4)[:3].reshape(1, 12), (N + 3, 1)))
    with pytest.raises(DataFormatError, match=rf"long\.txt: {N + 3} poses for a dataset of {N} frames"):
        _traj(dvmvs, file=str(long), format="kitti")
    with pytest.raises(ConfigError, match=r"posestream\.match=timestamp: dataset dvmvs:scene .* has no frame timestamps"):
        _traj(dvmvs, file=str(write_tum_trajectory(tmp_path / "a.txt", [0.0], P[:1])), match="timestamp")
    with pytest.raises(ConfigError, match=r"kitti format, which has no timestamps"):
        _traj(stray, file=str(long), format="kitti", match="timestamp")
    for key, value, msg in [("format", "euroc", r"posestream\.format: expected one of \['tum', 'kitti'\]"),
                            ("max_dt", 0, r"posestream\.max_dt: expected a number > 0"),
                            ("convention", "cam", r"posestream\.convention"), ("scale", -1, r"posestream\.scale"),
                            ("fiel", "x", r"unknown key\(s\) \['posestream\.fiel'\]; valid keys")]:
        with pytest.raises(ConfigError, match=msg):
            _traj(dvmvs, file=str(long), **{key: value})


def test_trajectory_stream_through_the_cli(dvmvs, scene, tmp_path, monkeypatch, capsys):
    """``livepose posestream simulate posestream=trajectory ...`` writes the file's poses as a LivePose stream."""
    from livepose.core.commands import posestream as cmd
    from livepose.core.posestream import read_posestream

    P = scene[2]
    tum = write_tum_trajectory(tmp_path / "orb.txt", np.arange(N) / 30.0, P)
    out = tmp_path / "stream.txt"
    monkeypatch.chdir(tmp_path)
    rc = cmd.main(["simulate", "dataset=dvmvs", f"dataset.root={dvmvs.root}", "posestream=trajectory", f"posestream.file={tum.name}",
                   f"posestream.out={out}"])
    assert rc == 0
    np.testing.assert_allclose(read_posestream(out).poses_at(N, N), P, atol=1e-9)
