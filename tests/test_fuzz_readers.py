"""Fuzzing the LivePose stream reader and the dataset readers (issue 16, "must show").

Hypothesis writes a few thousand small files, each either valid or broken by a known
mutation (a dropped or extra field, a non-number, a negative, fractional, future or huge
index, a scaled, sheared or reflected rotation, a far translation, a wrong last row, a
non-unit quaternion, a line too many ...). A reader must accept exactly the valid ones,
with the values that were written, and refuse every broken one with a DataFormatError
or ConfigError: any other exception (a traceback) or a broken file accepted (silent
acceptance) fails. ``derandomize=True`` makes the examples the same on every machine.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from PIL import Image

from livepose.core.datasets import open_dataset
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream import read_posestream

def fuzz(n: int) -> settings:
    """``n`` examples, the same ones on every run and machine (no example database)."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CLEAR_ERRORS = (DataFormatError, ConfigError)
JUNK = ["x", "1..2", "--1", "1e", "e5", "1,5x", "one", "+-3", ".", "1#", "0x", "nan1", "∞"]
ENDINGS = ["\n", "\r\n", "\r"]


def _rng(draw) -> np.random.Generator:
    """The numbers of one file come from a seeded generator: hypothesis draws the structure
    (line kinds, mutations, endings), numpy the values, which keeps each example cheap."""
    return np.random.default_rng(draw(st.integers(0, 2**32 - 1)))


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _break_rotation(R: np.ndarray, how: str) -> np.ndarray:
    R = R.copy()
    if how == "scale":
        return 1.5 * R
    if how == "shear":
        R[:, 1] += 0.4 * R[:, 0]
        return R
    R[:, 0] *= -1  # reflect
    return R


def _num(v: float) -> str:
    return repr(float(v))


# ----------------------------------------------------------------------------- the LivePose stream reader

STREAM_MUTATIONS = ("drop", "extra", "junk", "neg_index", "frac_index", "nan_index", "future", "huge_index", "scale", "shear",
                    "reflect", "far")


@st.composite
def stream_files(draw) -> tuple[str, bool, list]:
    """(file text, must be refused, the valid rows (issued, frame, 4x4 pose) in file order)."""
    lines, rows, broken = [], [], False
    rng = _rng(draw)
    for _ in range(draw(st.integers(0, 10))):
        what = draw(st.sampled_from(["valid"] * 6 + ["comment", "blank", "broken"]))
        if what == "comment":
            lines.append(draw(st.sampled_from(["#", "# 0 0 1 0 0 0 0 1 0 0 0 0 1 0", "  # note", "#\tx"])))
            continue
        if what == "blank":
            lines.append(draw(st.sampled_from(["", " ", "\t  "])))
            continue
        issued = draw(st.integers(0, 60))
        frame = draw(st.integers(0, issued))
        pose = np.eye(4)
        pose[:3, :3] = _rotation(rng)
        pose[:3, 3] = rng.uniform(-100, 100, 3) * rng.choice([1e-9, 1e-3, 1.0])
        lost = what == "valid" and draw(st.integers(0, 9)) == 0
        if lost:
            pose[:3, :] = np.nan
        tokens = [str(issued), str(frame), *(_num(v) for v in pose[:3, :].reshape(-1))]
        if what == "broken":
            broken = True
            how = draw(st.sampled_from(STREAM_MUTATIONS))
            k = draw(st.integers(0, 13))
            if how == "drop":
                del tokens[k]
            elif how == "extra":
                tokens.insert(k, "1")
            elif how == "junk":
                tokens[k] = draw(st.sampled_from(JUNK))
            elif how == "neg_index":
                tokens[k % 2] = str(-draw(st.integers(1, 99)))
            elif how == "frac_index":
                tokens[0] = f"{issued}.5"
            elif how == "nan_index":
                tokens[k % 2] = "nan"
            elif how == "future":
                tokens[1] = str(issued + draw(st.integers(1, 5)))
            elif how == "huge_index":
                tokens[0] = draw(st.sampled_from(["1e20", "9223372036854775808", "18446744073709551616", "9007199254740993"]))
            elif how == "far":
                tokens[5] = "1e300"
            else:
                R = _break_rotation(pose[:3, :3], how)
                tokens[2:] = [_num(v) for v in np.concatenate([R, pose[:3, 3:]], axis=1).reshape(-1)]
        else:
            rows.append((issued, frame, pose))
        lines.append(draw(st.sampled_from([" ", "\t", "  "])).join(tokens))
    ending = draw(st.sampled_from(ENDINGS))
    text = ending.join(lines) + draw(st.sampled_from(["", ending]))
    return text, broken or not rows, rows


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@fuzz(1200)
@given(case=stream_files())
def test_fuzz_the_stream_reader(fuzz_dir, case):
    text, refuse, rows = case
    path = fuzz_dir / "stream.txt"
    path.write_bytes(text.encode("utf-8"))
    try:
        s = read_posestream(path)
    except CLEAR_ERRORS as exc:
        assert refuse, f"a valid stream was refused: {exc}\n{text!r}"
        assert str(path) in str(exc)
        event("refused")  # pytest --hypothesis-show-statistics shows the split
        return
    assert not refuse, f"a broken stream was accepted:\n{text!r}"
    event("accepted")
    order = sorted(range(len(rows)), key=lambda i: rows[i][0])  # stable: file order within one issuing index
    assert s.issued.tolist() == [rows[i][0] for i in order] and s.frame.tolist() == [rows[i][1] for i in order]
    assert np.array_equal(s.poses, np.stack([rows[i][2] for i in order]), equal_nan=True)


@fuzz(600)
@given(data=st.binary(max_size=300) | st.text(alphabet=" \t\n\r#0123456789.-+eEnaif,x", max_size=200).map(str.encode))
def test_fuzz_the_stream_reader_on_garbage(fuzz_dir, data):
    path = fuzz_dir / "garbage.txt"
    path.write_bytes(data)
    try:
        s = read_posestream(path)
    except CLEAR_ERRORS as exc:
        assert str(path) in str(exc)
        return
    assert len(s) > 0 and (s.frame <= s.issued).all() and (s.frame >= 0).all()  # accepted only as a real stream


# ----------------------------------------------------------------------------- the dataset readers' text files

N_IMAGES = 3


def _images(root: Path, folder: str, names: list[str], depth_folder: str | None = None) -> None:
    (root / folder).mkdir(parents=True, exist_ok=True)
    for name in names:
        Image.fromarray(np.full((4, 6, 3), 90, np.uint8)).save(root / folder / name)
        if depth_folder:
            (root / depth_folder).mkdir(exist_ok=True)
            Image.fromarray(np.full((4, 6), 1200, np.uint16)).save(root / depth_folder / name)


@pytest.fixture(scope="module")
def dvmvs_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dvmvs") / "scene"
    _images(root, "images", [f"{i:05d}.png" for i in range(N_IMAGES)], "depth")
    return root


POSE_MUTATIONS = ("drop", "extra", "junk", "last_row", "scale", "shear", "reflect", "far", "line_missing", "line_extra")


def _pose_text(draw, n: int, allow_lost: bool, comma_ok: bool) -> tuple[list[str], list[np.ndarray], str | None]:
    """n pose lines (16 or 12 numbers), maybe one broken; (lines, poses, the mutation or None)."""
    poses, lines = [], []
    rng = _rng(draw)
    how = draw(st.sampled_from([None] * 3 + list(POSE_MUTATIONS)))
    bad = draw(st.integers(0, n - 1))
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = _rotation(rng)
        pose[:3, 3] = rng.uniform(-50, 50, 3)
        if allow_lost and how is None and draw(st.integers(0, 5)) == 0:
            pose[:3, :] = np.nan if draw(st.booleans()) else -np.inf
        values = pose.reshape(-1) if draw(st.booleans()) else pose[:3, :].reshape(-1)
        tokens = [_num(v) for v in values]
        if i == bad and how in ("scale", "shear", "reflect"):
            R = _break_rotation(pose[:3, :3], how)
            tokens[:3], tokens[4:7], tokens[8:11] = [_num(v) for v in R[0]], [_num(v) for v in R[1]], [_num(v) for v in R[2]]
        elif i == bad and how == "drop":
            del tokens[draw(st.integers(0, len(tokens) - 1))]
        elif i == bad and how == "extra":
            tokens.append("0")
        elif i == bad and how == "junk":
            tokens[draw(st.integers(0, len(tokens) - 1))] = draw(st.sampled_from(JUNK))
        elif i == bad and how == "last_row":
            tokens = [_num(v) for v in pose.reshape(-1)]
            tokens[15] = "2"
        elif i == bad and how == "far":
            tokens[3] = "-1e7"
        poses.append(pose)
        sep = ", " if comma_ok and draw(st.integers(0, 4)) == 0 else " "
        lines.append(sep.join(tokens))
    if how == "line_missing":
        lines.pop()
    if how == "line_extra":
        lines.append(" ".join(["0"] * 12))
    if draw(st.booleans()):
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["", "# a comment", "   "])))
    return lines, poses, how


K_MUTATIONS = ("fx_zero", "fy_negative", "nan", "short", "last_row", "junk")


def _k_text(draw) -> tuple[str, np.ndarray, str | None]:
    rng = _rng(draw)
    fx, fy = rng.uniform(0.5, 200, 2)  # fields of view of 2 to 160 degrees on the 6x4 images
    K = np.array([[fx, 0.0, rng.uniform(0, 6)], [0.0, fy, rng.uniform(0, 4)], [0.0, 0.0, 1.0]])
    how = draw(st.sampled_from([None] * 2 + list(K_MUTATIONS)))
    tokens = [_num(v) for v in K.reshape(-1)]
    if how == "fx_zero":
        tokens[0] = "0"
    elif how == "fy_negative":
        tokens[4] = "-3"
    elif how == "nan":
        tokens[draw(st.integers(0, 8))] = "nan"
    elif how == "short":
        tokens.pop()
    elif how == "last_row":
        tokens[8] = "2"
    elif how == "junk":
        tokens[draw(st.integers(0, 8))] = draw(st.sampled_from(JUNK))
    text = " ".join(tokens) if draw(st.booleans()) else "\n".join(" ".join(tokens[r * 3:r * 3 + 3]) for r in range(3))
    return text, K, how


@fuzz(600)
@given(data=st.data())
def test_fuzz_the_dvmvs_reader(dvmvs_root, data):
    lines, poses, how = _pose_text(data.draw, N_IMAGES, allow_lost=True, comma_ok=True)
    k_text, K, k_how = _k_text(data.draw)
    ending = data.draw(st.sampled_from(ENDINGS))
    (dvmvs_root / "poses.txt").write_bytes((ending.join(lines) + ending).encode())
    (dvmvs_root / "K.txt").write_text(k_text + "\n")
    broken = how is not None or k_how is not None
    try:
        ds = open_dataset({"name": "dvmvs", "root": str(dvmvs_root)})
        frame = ds[0]
    except CLEAR_ERRORS as exc:
        assert broken, f"valid files refused: {exc}"
        event("refused")
        return
    assert not broken, f"accepted a broken poses.txt ({how}) or K.txt ({k_how})"
    event("accepted")
    assert np.array_equal(ds.gt_poses, np.stack(poses), equal_nan=True)
    np.testing.assert_allclose(frame.intrinsics, K, rtol=1e-12, atol=1e-9)  # (cx + 0.5) - 0.5 may round


@pytest.fixture(scope="module")
def tum_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tum") / "seq"
    names = [f"{100 + i / 30:.6f}.png" for i in range(N_IMAGES)]
    _images(root, "rgb", names, "depth")
    return root


TUM_MUTATIONS = ("gt_norm", "gt_junk", "gt_fields", "gt_nan", "rgb_fields", "rgb_stamp", "depth_fields", "empty_gt")


@fuzz(300)
@given(data=st.data())
def test_fuzz_the_tum_reader(tum_root, data):
    draw = data.draw
    how = draw(st.sampled_from([None] * 3 + list(TUM_MUTATIONS)))
    stamps = [100 + i / 30 for i in range(N_IMAGES)]
    rgb = ["# timestamp filename", *(f"{t:.6f} rgb/{t:.6f}.png" for t in stamps)]
    depth = [f"{t:.6f}, depth/{t:.6f}.png" if draw(st.booleans()) else f"{t:.6f} depth/{t:.6f}.png" for t in stamps]
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    rng = _rng(draw)
    for k in range(2 * N_IMAGES + 2):
        q = rng.standard_normal(4)
        q = q / np.linalg.norm(q)
        t = rng.uniform(-5, 5, 3)
        gt.append(" ".join([f"{99.99 + k / 60:.4f}", *map(_num, t), *map(_num, q)]))
    line = draw(st.integers(1, len(gt) - 1))
    if how == "gt_norm":
        f = gt[line].split()
        gt[line] = " ".join([*f[:4], *(_num(2 * float(v)) for v in f[4:])])
    elif how == "gt_junk":
        f = gt[line].split()
        f[draw(st.integers(1, 7))] = draw(st.sampled_from(JUNK))
        gt[line] = " ".join(f)
    elif how == "gt_fields":
        gt[line] = " ".join(gt[line].split()[:7])
    elif how == "gt_nan":
        f = gt[line].split()
        f[draw(st.integers(1, 7))] = "nan"
        gt[line] = " ".join(f)
    elif how == "empty_gt":
        gt = gt[:1]
    elif how == "rgb_fields":
        rgb[1] += " extra"
    elif how == "rgb_stamp":
        rgb[1] = "t100 " + rgb[1].split()[1]
    elif how == "depth_fields":
        depth[0] = depth[0].split()[0]
    ending = draw(st.sampled_from(ENDINGS))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (tum_root / name).write_bytes((ending.join(lines) + ending).encode())
    try:
        ds = open_dataset({"name": "tum", "root": str(tum_root), "fx": 5.0, "fy": 5.0, "cx": 3.0, "cy": 2.0})
        ds[len(ds) - 1]
    except CLEAR_ERRORS as exc:
        assert how is not None, f"valid files refused: {exc}"
        event("refused")
        return
    assert how is None, f"accepted a broken TUM folder ({how})"
    event("accepted")
    assert len(ds) == N_IMAGES and np.isfinite(ds.gt_poses).all()


@pytest.fixture(scope="module")
def scannet_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scannet") / "scene0000_00"
    _images(root, "color", [f"{i}.png" for i in range(N_IMAGES)])
    (root / "depth").mkdir()
    for i in range(N_IMAGES):
        Image.fromarray(np.full((4, 6), 1500, np.uint16)).save(root / "depth" / f"{i}.png")
    (root / "pose").mkdir()
    (root / "intrinsic").mkdir()
    return root


@fuzz(300)
@given(data=st.data())
def test_fuzz_the_scannet_reader(scannet_root, data):
    lines, poses, how = _pose_text(data.draw, N_IMAGES, allow_lost=True, comma_ok=False)
    if how in ("line_missing", "line_extra"):
        how = None  # one pose per file here: no line count to get wrong
        lines = [" ".join(_num(v) for v in p.reshape(-1)) for p in poses]
    data_lines = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    for i, line in enumerate(data_lines):
        values = line.split()
        rows = [" ".join(values[r * 4:r * 4 + 4]) for r in range(math.ceil(len(values) / 4))]
        if len(values) == 12 and how != "drop":  # ScanNet pose files are 4x4: complete a 3x4 one
            rows.append("0 0 0 1")
        (scannet_root / "pose" / f"{i}.txt").write_text("\n".join(rows) + "\n")
    k_text, K, k_how = _k_text(data.draw)
    K4 = np.eye(4)
    K4[:3, :3] = K
    (scannet_root / "intrinsic" / "intrinsic_color.txt").write_text(
        "\n".join(" ".join(_num(v) for v in row) for row in K4) + "\n" if k_how is None else k_text + "\n0 0 0 1\n")
    (scannet_root / "intrinsic" / "intrinsic_depth.txt").write_text("\n".join(" ".join(_num(v) for v in row) for row in K4) + "\n")
    broken = how is not None or k_how is not None
    try:
        ds = open_dataset({"name": "scannet", "root": str(scannet_root), "intrinsics_from": "color"})
        ds[0]
    except CLEAR_ERRORS as exc:
        assert broken, f"valid files refused: {exc}"
        event("refused")
        return
    assert not broken, f"accepted a broken pose ({how}) or intrinsics ({k_how}) file"
    event("accepted")
    expected = np.stack(poses)
    expected[~np.isfinite(expected).all(axis=(1, 2))] = np.nan  # a lost pose is NaN throughout
    assert np.array_equal(ds.gt_poses, expected, equal_nan=True)
