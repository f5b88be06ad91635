"""Capture readers (strayscanner, record3d, colmap) on fixtures the tests write from a
small synthetic scene, in each tool's own conventions; and their bad inputs."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from capture_fixtures import (
    dataset_arrays,
    downsample_nearest,
    record3d_members,
    write_colmap,
    write_folder,
    write_strayscanner,
    write_zip,
)
from livepose.core.datasets import open_dataset
from livepose.core.datasets.base import intrinsics_for_size
from livepose.core.datasets.io import resize_depth
from livepose.core.errors import ConfigError, DataFormatError

N = 12


@pytest.fixture(scope="module")
def scene():
    """(images (96x128), depths (m), poses, K) of 12 synthetic frames."""
    ds = open_dataset({"name": "synthetic", "n_frames": N, "height": 96, "width": 128})
    return dataset_arrays(ds)


@pytest.fixture(scope="module")
def stray_dir(scene, tmp_path_factory):
    imgs, deps, P, K = scene
    rng = np.random.default_rng(1)
    conf = [rng.integers(0, 3, (48, 64)).astype(np.uint8) for _ in range(N)]
    return write_strayscanner(tmp_path_factory.mktemp("stray") / "a1b2c3", imgs, deps, P, K, confidence=conf)


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def _stray(root: Path, **kw):
    return open_dataset({"name": "strayscanner", "root": str(root), **kw})


# ----------------------------------------------------------------------------- stray scanner


def test_strayscanner_reads_poses_depth_and_intrinsics_back(scene, stray_dir):
    imgs, deps, P, K = scene
    ds = _stray(stray_dir, min_confidence=0)
    assert len(ds) == N and ds.scene == "a1b2c3" and ds.has_depth
    # odometry.csv is what the app writes (ARKit transform x q_AC): OpenCV camera-to-world back
    np.testing.assert_allclose(ds.gt_poses, P, atol=1e-6)
    np.testing.assert_allclose(ds.timestamps, np.arange(N) / 30, atol=1e-6)
    assert ds.fps == pytest.approx(30.0, rel=1e-4)
    # resolution=depth (default): frames at the depth size, the RGB intrinsics scaled to it
    assert ds.image_size == (48, 64)
    f = ds[5]
    assert f.image.shape == (48, 64, 3) and f.depth.shape == (48, 64) and f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, np.round(downsample_nearest(deps[5].astype(np.float64), 2) * 1000) / 1000, atol=1e-6)
    np.testing.assert_allclose(f.intrinsics, intrinsics_for_size(K, (96, 128), (48, 64)))
    small_rgb = np.asarray(Image.fromarray(imgs[5]).resize((64, 48), Image.BOX)).astype(int)
    assert np.abs(f.image.astype(int) - small_rgb).mean() < 8  # H.264 + area filter
    # resolution=rgb: the RGB size, depth upsampled nearest-neighbour, K as in camera_matrix.csv
    big = _stray(stray_dir, resolution="rgb", min_confidence=0)
    g = big[5]
    assert big.image_size == (96, 128) and g.depth.shape == (96, 128)
    np.testing.assert_allclose(g.intrinsics, K, atol=1e-9)
    np.testing.assert_array_equal(g.depth, resize_depth(f.depth, (96, 128)))
    assert np.abs(g.image.astype(int) - imgs[5].astype(int)).mean() < 8
    # an explicit size wins over resolution
    odd = _stray(stray_dir, height=24, width=32)
    assert odd[0].image.shape == (24, 32, 3) and odd[0].depth.shape == (24, 32)


def test_strayscanner_min_confidence_masks_depth(stray_dir):
    conf = np.asarray(Image.open(stray_dir / "confidence" / "000004.png"))
    raw = _stray(stray_dir, min_confidence=0).depth(4)[0]
    for level in (1, 2):
        d = _stray(stray_dir, min_confidence=level).depth(4)[0]
        assert np.all(d[conf < level] == 0)
        np.testing.assert_array_equal(d[conf >= level], raw[conf >= level])
    assert (raw > 0).mean() > 0.9  # level 0 keeps everything


def test_strayscanner_depth_needs_no_video_decode(stray_dir, monkeypatch):
    ds = _stray(stray_dir)
    full = ds[3]

    def boom(*a, **k):
        raise AssertionError("depth() decoded the video")

    monkeypatch.setattr(ds.video, "read", boom)
    d, K = ds.depth(3)
    np.testing.assert_array_equal(d, full.depth)
    np.testing.assert_array_equal(K, full.intrinsics)


def test_strayscanner_video_is_frame_indexed(stray_dir):
    """Random access gives the frames sequential decoding gives, and only a few stay cached."""
    import av

    with av.open(str(stray_dir / "rgb.mp4")) as c:
        seq = [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]
    ds = _stray(stray_dir, resolution="rgb", video_cache_frames=2)
    for i in (7, 2, 11, 3, 3, 0, 10):
        np.testing.assert_array_equal(ds[i].image, seq[i])
    assert len(ds.video._cache) <= 2
    import pickle

    clone = pickle.loads(pickle.dumps(ds))  # the decoder is reopened lazily in a copy
    np.testing.assert_array_equal(clone[9].image, seq[9])


def test_hevc_with_b_frames_is_indexed_right(tmp_path):
    """The app records HEVC; with B-frames, decode order is not presentation order."""
    import av

    from livepose.core.datasets.capture import VideoFrames

    base = np.random.default_rng(0).integers(0, 255, (64, 96, 3)).astype(np.uint8)
    path = tmp_path / "rgb.mp4"
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx265", rate=30)
        st.width, st.height, st.pix_fmt = 96, 64, "yuv420p"
        st.options = {"x265-params": "keyint=8:bframes=3:log-level=error"}
        for i in range(30):
            for p in st.encode(av.VideoFrame.from_ndarray(np.roll(base, 3 * i, axis=1), format="rgb24")):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    with av.open(str(path)) as c:
        seq = [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]
    video = VideoFrames(path)
    assert len(video) == 30 and len(video._keys) > 2
    for i in (17, 3, 29, 0, 21, 22, 20, 9, 9):
        np.testing.assert_array_equal(video.read(i), seq[i])


def test_strayscanner_per_frame_intrinsics_columns(scene, tmp_path):
    imgs, deps, P, K = scene
    root = write_strayscanner(tmp_path / "s", imgs[:4], deps[:4], P[:4], K,
                              per_frame_intrinsics=True)
    (root / "camera_matrix.csv").unlink()  # not needed when odometry.csv has fx fy cx cy
    ds = _stray(root, resolution="rgb")
    np.testing.assert_allclose(ds[2].intrinsics, K, atol=1e-5)


def test_strayscanner_bad_inputs(stray_dir, tmp_path):
    # a missing odometry row
    root = _copy(stray_dir, tmp_path / "a")
    lines = (root / "odometry.csv").read_text().splitlines()
    (root / "odometry.csv").write_text("\n".join(lines[:6] + lines[7:]) + "\n")
    with pytest.raises(DataFormatError, match=r"odometry\.csv: no row for frame 000005; rgb\.mp4 has 12 frames, depth/ 12 maps: expected one row per frame"):
        _stray(root)
    # the last row missing: the video and depth still say 12 frames
    (root / "odometry.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataFormatError, match=r"no row for frame 000011"):
        _stray(root)
    # a row with a missing cell / a non-unit quaternion
    (root / "odometry.csv").write_text("\n".join(lines[:3] + [lines[3].rsplit(",", 1)[0]] + lines[4:]) + "\n")
    with pytest.raises(DataFormatError, match=r"odometry\.csv:4: expected 9 comma-separated values"):
        _stray(root)
    bad = lines[3].split(", ")
    bad[-1] = "5.0"
    (root / "odometry.csv").write_text("\n".join(lines[:3] + [", ".join(bad)] + lines[4:]) + "\n")
    with pytest.raises(DataFormatError, match=r"odometry\.csv:4: expected a unit quaternion qx qy qz qw"):
        _stray(root)
    (root / "odometry.csv").write_text("timestamp, frame, x, y, z\n0, 0, 1, 2, 3\n")
    with pytest.raises(DataFormatError, match=r"odometry\.csv:1: expected a header with columns .* \(missing \['qx', 'qy', 'qz', 'qw'\]\)"):
        _stray(root)
    # a truncated mp4 (the moov atom at its end is gone)
    root = _copy(stray_dir, tmp_path / "b")
    data = (root / "rgb.mp4").read_bytes()
    (root / "rgb.mp4").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match=r"rgb\.mp4: cannot read the video \(truncated or not a video\?\)"):
        _stray(root)
    (root / "rgb.mp4").write_bytes(b"not a video at all")
    with pytest.raises(DataFormatError, match=r"rgb\.mp4: cannot read the video"):
        _stray(root)
    (root / "rgb.mp4").unlink()
    with pytest.raises(DataFormatError, match=r"rgb\.mp4: missing file \(expected the RGB video\)"):
        _stray(root)
    # camera_matrix.csv: missing, or for another resolution
    root = _copy(stray_dir, tmp_path / "c")
    (root / "camera_matrix.csv").write_text("1000, 0, 960\n0, 1000, 720\n0, 0, 1\n")
    with pytest.raises(DataFormatError, match=r"camera_matrix\.csv: principal point \(960\.0, 720\.0\) lies outside the 128x96 video"):
        _stray(root)
    (root / "camera_matrix.csv").unlink()
    with pytest.raises(DataFormatError, match=r"camera_matrix\.csv: missing file"):
        _stray(root)
    # a depth map missing; a confidence map of another size
    root = _copy(stray_dir, tmp_path / "d")
    (root / "depth" / "000003.png").unlink()
    with pytest.raises(DataFormatError, match=r"depth: expected 12 depth maps \(one per frame\), got 11; missing \['000003\.png'\]"):
        _stray(root)
    root = _copy(stray_dir, tmp_path / "e")
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(root / "confidence" / "000000.png")
    with pytest.raises(DataFormatError, match=r"000000\.png: expected a confidence map of the depth's size 64x48, got 10x10"):
        _stray(root)


def test_strayscanner_truncated_faststart_mp4_is_named(scene, tmp_path):
    """moov first (a streamed recording): truncation loses frames, and the count check names the video."""
    import av

    imgs, deps, P, K = scene
    root = write_strayscanner(tmp_path / "s", imgs, deps, P, K)
    path = root / "rgb.mp4"
    with av.open(str(path), "w", options={"movflags": "faststart"}) as out:
        st = out.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = 128, 96, "yuv420p"
        for img in imgs:
            for p in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(DataFormatError, match=r"rgb\.mp4: \d+ video frames, but odometry\.csv has 12 rows"):
        _stray(root)
    path.write_bytes(data[: int(len(data) * 0.98)])  # every packet header survived, the last frames' data did not
    with pytest.raises(DataFormatError, match=r"rgb\.mp4: (frame 11 \(timestamp \d+\) could not be decoded|cannot decode frame 11)"):
        _stray(root)  # found when the dataset is opened (its last frame is decoded), not mid-run


def test_strayscanner_config_is_checked(stray_dir):
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['dataset\.min_conf'\]; valid keys: \[.*'min_confidence'.*\]"):
        _stray(stray_dir, min_conf=1)
    for key, value, msg in [("min_confidence", 3, "expected 0, 1 or 2"), ("min_confidence", -1, "expected a number >= 0"),
                            ("depth_scale", 0, "expected a number > 0"), ("depth_scale", float("nan"), "expected a finite number"),
                            ("resolution", "full", r"expected one of \['depth', 'rgb'\]"), ("height", 10, "must be set together")]:
        with pytest.raises(ConfigError, match=rf"dataset\.{key}.*{msg}|{msg}"):
            _stray(stray_dir, **{key: value})
    with pytest.raises(ConfigError, match="dataset.root"):
        open_dataset({"name": "strayscanner", "root": "???"})


def test_missing_capture_extra_names_the_pip_command(stray_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)
    with pytest.raises(ConfigError, match=r"needs PyAV: pip install 'livepose\[capture\]'"):
        _stray(stray_dir)


# ----------------------------------------------------------------------------- record3d


def _r3d(root: Path, **kw):
    return open_dataset({"name": "record3d", "root": str(root), **kw})


def test_record3d_zip_and_folder_read_back(scene, tmp_path):
    imgs, deps, P, K = scene
    members = record3d_members(imgs, deps, P, K)
    for root in (write_zip(tmp_path / "room.r3d", members), write_folder(tmp_path / "room", members)):
        ds = _r3d(root, min_confidence=0)
        assert len(ds) == N and ds.scene == "room" and ds.image_size == (48, 64)
        # metadata poses are ARKit camera-to-world in OpenGL axes: OpenCV camera-to-world back
        np.testing.assert_allclose(ds.gt_poses, P, atol=1e-9)
        np.testing.assert_allclose(ds.timestamps, np.arange(N) / 30)
        f = ds[4]
        np.testing.assert_allclose(f.intrinsics, intrinsics_for_size(K, (96, 128), (48, 64)))  # K is column-major in the file
        small = downsample_nearest(deps[4], 2)
        np.testing.assert_allclose(f.depth, np.where(small > 0, small, 0), atol=1e-7)  # float32 metres, NaN -> 0
        big = _r3d(root, resolution="rgb")[4]
        np.testing.assert_allclose(big.intrinsics, K)
        assert np.abs(big.image.astype(int) - imgs[4].astype(int)).mean() < 6  # JPEG quality 95 of a busy texture


def test_record3d_confidence_masks_depth(scene, tmp_path):
    import lzfse

    imgs, deps, P, K = scene
    members = record3d_members(imgs[:3], deps[:3], P[:3], K)
    conf = np.zeros((48, 64), np.uint8)
    conf[:, 32:] = 2
    conf[:24, :32] = 1
    members["rgbd/1.conf"] = lzfse.compress(conf.tobytes())
    root = write_zip(tmp_path / "c.r3d", members)
    raw = _r3d(root, min_confidence=0).depth(1)[0]
    d1, d2 = _r3d(root).depth(1)[0], _r3d(root, min_confidence=2).depth(1)[0]
    assert np.all(d1[conf == 0] == 0) and np.array_equal(d1[conf >= 1], raw[conf >= 1])
    assert np.all(d2[conf < 2] == 0) and np.array_equal(d2[conf == 2], raw[conf == 2])


def test_record3d_bad_inputs(scene, tmp_path):
    import json

    import lzfse

    imgs, deps, P, K = scene
    members = record3d_members(imgs[:3], deps[:3], P[:3], K)
    # an .r3d without metadata
    root = write_zip(tmp_path / "nometa.r3d", {k: v for k, v in members.items() if k != "metadata"})
    with pytest.raises(DataFormatError, match=r"nometa\.r3d:metadata: missing \(expected the Record3D metadata JSON"):
        _r3d(root)
    # a zip with ../ paths (or absolute ones) is refused as a whole
    for evil in ("../evil.txt", "rgbd/../../x", "/etc/passwd"):
        root = write_zip(tmp_path / "evil.r3d", {**members, evil: b"x"})
        with pytest.raises(DataFormatError, match=r"evil\.r3d: refusing member .*a path outside the archive"):
            _r3d(root)
    # a zip bomb member: declared 4 MiB of zeros in a few KiB
    root = write_zip(tmp_path / "bomb.r3d", {**members, "rgbd/0.depth": bytes(4 << 20)})
    with pytest.raises(DataFormatError, match=r"bomb\.r3d:rgbd/0\.depth: would expand \d+ times .*refused as a zip bomb"):
        _r3d(root).depth(0)
    # an LZFSE stream that declares more than the metadata's depth size (checked before decoding)
    root = write_folder(tmp_path / "lzbomb", {**members, "rgbd/1.depth": lzfse.compress(bytes(8 << 20))})
    with pytest.raises(DataFormatError, match=r"rgbd/1\.depth: expected an LZFSE stream of 12288 bytes .*it declares 8388608"):
        _r3d(root).depth(1)
    root = write_folder(tmp_path / "lzbad", {**members, "rgbd/2.depth": b"bvx2" + bytes(40)})
    with pytest.raises(DataFormatError, match=r"rgbd/2\.depth"):
        _r3d(root).depth(2)
    root = write_folder(tmp_path / "lzjunk", {**members, "rgbd/2.depth": b"PNG not lzfse"})
    with pytest.raises(DataFormatError, match=r"rgbd/2\.depth: expected an LZFSE stream"):
        _r3d(root).depth(2)
    # a frame missing; malformed metadata
    root = write_zip(tmp_path / "gap.r3d", {k: v for k, v in members.items() if k != "rgbd/1.jpg"})
    with pytest.raises(DataFormatError, match=r"gap\.r3d:rgbd/1\.jpg: missing \(metadata lists 3 poses"):
        _r3d(root)
    meta = json.loads(members["metadata"])
    for change, msg in [({"K": meta["K"][:6]}, r'expected "K" as 9 finite numbers'), ({"w": -3}, r'expected "w" as a positive integer'),
                        ({"poses": [meta["poses"][0][:6]] * 3}, r"poses\[0\]: expected \[qx, qy, qz, qw, tx, ty, tz\]"),
                        ({"poses": [[0, 0, 0, 2, 0, 0, 0]] * 3}, r"poses\[0\]: expected a unit quaternion")]:
        root = write_zip(tmp_path / "m.r3d", {**members, "metadata": json.dumps({**meta, **change}).encode()})
        with pytest.raises(DataFormatError, match=msg):
            _r3d(root)
    for junk in (b"{not json", b"[" * 100_000):
        root = write_zip(tmp_path / "j.r3d", {**members, "metadata": junk})
        with pytest.raises(DataFormatError, match=r"j\.r3d:metadata: expected the Record3D metadata as JSON"):
            _r3d(root)
    (tmp_path / "notzip.r3d").write_bytes(b"PK but not really")
    with pytest.raises(DataFormatError, match=r"notzip\.r3d: expected a zip archive"):
        _r3d(tmp_path / "notzip.r3d")
    root = write_folder(tmp_path / "wrongjpg", {**members, "rgbd/0.jpg": members["rgbd/0.jpg"][:200]})
    with pytest.raises(DataFormatError, match=r"rgbd/0\.jpg: expected a readable image"):
        _r3d(root)[0]
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['dataset\.file'\]"):
        _r3d(tmp_path / "wrongjpg", file="x")


def test_record3d_needs_lzfse_extra(scene, tmp_path, monkeypatch):
    imgs, deps, P, K = scene
    root = write_zip(tmp_path / "a.r3d", record3d_members(imgs[:2], deps[:2], P[:2], K))
    ds = _r3d(root)
    monkeypatch.setitem(sys.modules, "lzfse", None)
    with pytest.raises(ConfigError, match=r"needs the lzfse package: pip install 'livepose\[capture\]'"):
        ds.depth(0)


# ----------------------------------------------------------------------------- colmap


@pytest.fixture(scope="module")
def image_files(scene, tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    paths = []
    for i, im in enumerate(scene[0]):
        p = d / f"frame{i}.png"  # frame2 must come before frame10 (natural order)
        Image.fromarray(im).save(p)
        paths.append(p)
    return paths


def _colmap(root: Path, **kw):
    return open_dataset({"name": "colmap", "root": str(root), **kw})


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_text_and_binary_models_read_back(scene, image_files, tmp_path, binary):
    imgs, deps, P, K = scene
    root = write_colmap(tmp_path / "proj", image_files, P, K, (96, 128), binary=binary)
    ds = _colmap(root)
    assert len(ds) == N and not ds.has_depth and ds.image_size == (96, 128)
    assert ds.image_names[:3] == ["frame0.png", "frame1.png", "frame2.png"] and ds.image_names[-1] == "frame11.png"
    np.testing.assert_allclose(ds.gt_poses, P, atol=1e-9)  # world-to-camera in the file
    f = ds[10]
    np.testing.assert_allclose(f.intrinsics, K, atol=1e-12)  # cx, cy - 0.5 (COLMAP's pixel centres)
    np.testing.assert_array_equal(f.image, imgs[10])
    assert f.depth is None and f.name == "frame10"
    scaled = _colmap(root, scale=2.5)
    np.testing.assert_allclose(scaled.gt_poses[:, :3, 3], 2.5 * P[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(scaled.gt_poses[:, :3, :3], P[:, :3, :3], atol=1e-9)


def test_colmap_simple_pinhole_and_resize(scene, image_files, tmp_path):
    imgs, deps, P, K = scene
    root = write_colmap(tmp_path / "p", image_files, P, K, (96, 128), model="SIMPLE_PINHOLE")
    ds = _colmap(root, height=48, width=64)
    np.testing.assert_allclose(ds[0].intrinsics, intrinsics_for_size(K, (96, 128), (48, 64)), atol=1e-12)
    assert ds[0].image.shape == (48, 64, 3)


def test_colmap_undistorts_radial_models(tmp_path):
    """Dots projected through an OPENCV model land, after undistortion, where the pinhole puts them."""
    h, w = 120, 160
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    dist = [-0.25, 0.06, 0.002, -0.001]
    from livepose.core.datasets.colmap import Camera

    cam = Camera(1, "OPENCV", w, h, np.array([100.0, 100.0, 80.0, 60.0, *dist]), "test")
    xs, ys = np.meshgrid(np.linspace(-0.6, 0.6, 5), np.linspace(-0.45, 0.45, 4))
    xd, yd = cam.distort(xs.ravel(), ys.ravel())
    img = np.zeros((h, w, 3), np.uint8)
    vv, uu = np.mgrid[0:h, 0:w]
    for x, y in zip(K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]):
        img[(uu - x) ** 2 + (vv - y) ** 2 <= 4.0] = 255
    proj = Path(tmp_path / "p")
    (proj / "images").mkdir(parents=True)
    Image.fromarray(img).save(proj / "images" / "a.png")
    Image.fromarray(img).save(proj / "images" / "b.png")
    write_colmap(proj, [proj / "images" / "a.png", proj / "images" / "b.png"], np.stack([np.eye(4), np.eye(4)]), K, (h, w),
                 model="OPENCV", extra_params=dist)
    out = _colmap(proj)[0].image[..., 0].astype(float)
    from scipy import ndimage

    labels, n = ndimage.label(out > 127)
    centres = np.array(ndimage.center_of_mass(out, labels, range(1, n + 1)))[:, ::-1]
    expected = np.stack([K[0, 0] * xs.ravel() + K[0, 2], K[1, 1] * ys.ravel() + K[1, 2]], 1)
    assert n == expected.shape[0]
    err = np.min(np.linalg.norm(centres[:, None] - expected[None], axis=2), axis=1)
    assert err.max() < 0.5, err
    raw_err = np.linalg.norm(np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], 1) - expected, axis=1)
    assert raw_err.max() > 5  # the distortion was real
    with pytest.raises(DataFormatError, match=r"cameras\.txt: camera 1 uses the OPENCV model \(dataset\.undistort=false refuses"):
        _colmap(proj, undistort=False)


def test_colmap_bad_inputs(scene, image_files, tmp_path):
    imgs, deps, P, K = scene
    # a camera model we do not support
    root = write_colmap(tmp_path / "a", image_files[:3], P[:3], K, (96, 128), model="OPENCV_FISHEYE", extra_params=[0.1, 0, 0, 0])
    with pytest.raises(DataFormatError, match=r"sparse/0/cameras\.txt: camera 1 uses the OPENCV_FISHEYE model \(fisheye models are not supported\).*colmap image_undistorter"):
        _colmap(root)
    cams = root / "sparse" / "0" / "cameras.txt"
    cams.write_text("1 WEIRD 128 96 1 2 3\n")
    with pytest.raises(DataFormatError, match=r"cameras\.txt:1: camera 1: unknown camera model 'WEIRD'"):
        _colmap(root)
    cams.write_text("1 PINHOLE 128 96 100 100 64\n")
    with pytest.raises(DataFormatError, match=r"cameras\.txt:1: camera 1: model PINHOLE takes 4 parameters, got 3"):
        _colmap(root)
    # images.txt with one line per image (the POINTS2D lines left out)
    root = write_colmap(tmp_path / "b", image_files[:3], P[:3], K, (96, 128))
    imgs_txt = root / "sparse" / "0" / "images.txt"
    lines = [ln for ln in imgs_txt.read_text().splitlines() if ln.startswith("#") or ln.endswith(".png")]
    imgs_txt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"images\.txt:5: expected the POINTS2D line of image 3"):
        _colmap(root)
    imgs_txt.write_text("1 1 0 0 0 0 0 0 1\n\n")
    with pytest.raises(DataFormatError, match=r"images\.txt:1: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got 9 fields"):
        _colmap(root)
    imgs_txt.write_text("1 2 0 0 0 0 0 0 1 frame0.png\n\n")
    with pytest.raises(DataFormatError, match=r"images\.txt:1: expected a finite pose with a unit quaternion"):
        _colmap(root)
    imgs_txt.write_text("1 1 0 0 0 0 0 0 7 frame0.png\n\n")
    with pytest.raises(DataFormatError, match=r"images\.txt:1: image 1 refers to camera 7"):
        _colmap(root)
    imgs_txt.write_text("1 1 0 0 0 0 0 0 1 ../../etc/passwd\n\n")
    with pytest.raises(DataFormatError, match=r"image name '\.\./\.\./etc/passwd' points outside"):
        _colmap(root)
    imgs_txt.write_text("1 1 0 0 0 0 0 0 1 nothere.png\n\n")
    with pytest.raises(DataFormatError, match=r"images/nothere\.png: missing image \(named in .*images\.txt"):
        _colmap(root)
    # no model at all; a truncated binary model
    (tmp_path / "c" / "images").mkdir(parents=True)
    with pytest.raises(DataFormatError, match=r"sparse/0: missing COLMAP model \(expected cameras\.txt \+ images\.txt \(or \.bin\)"):
        _colmap(tmp_path / "c")
    root = write_colmap(tmp_path / "d", image_files[:3], P[:3], K, (96, 128), binary=True)
    b = root / "sparse" / "0" / "images.bin"
    b.write_bytes(b.read_bytes()[:-10])
    with pytest.raises(DataFormatError, match=r"images\.bin: truncated at byte"):
        _colmap(root)
    b.write_bytes((10**12).to_bytes(8, "little") + bytes(100))
    with pytest.raises(DataFormatError, match=r"images\.bin: declares 1000000000000 images, more than the file can hold"):
        _colmap(root)
    # images of another size than the camera
    root = write_colmap(tmp_path / "e", image_files[:3], P[:3], K, (100, 128))
    with pytest.raises(DataFormatError, match=r"frame0\.png: a 128x96 image, but camera 1 in cameras\.txt is 128x100"):
        _colmap(root)
    for key, value in (("scale", 0), ("scale", -2.0), ("scale", float("inf"))):
        with pytest.raises(ConfigError, match=r"dataset\.scale"):
            _colmap(tmp_path / "b", **{key: value})
    with pytest.raises(ConfigError, match=r"dataset\.undistort: expected true or false"):
        _colmap(tmp_path / "b", undistort="yes")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['dataset\.sparse'\]"):
        _colmap(tmp_path / "b", sparse="x")


def test_colmap_depth_methods_get_a_clear_error(scene, image_files, tmp_path):
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    imgs, deps, P, K = scene
    root = write_colmap(tmp_path / "p", image_files, P, K, (96, 128))
    cfg = compose("run", ["dataset=colmap", f"dataset.root={root}", "method=rgbd", "posestream=static"])
    with pytest.raises(ConfigError, match=r"method=rgbd needs sensor depth, but dataset colmap:p \(12 frames, 128x96\) has none"):
        run_online(cfg, tmp_path / "run")
