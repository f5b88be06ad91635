"""Bad stream files, images and dataset settings are clear errors (issue 16, items 5, 6, 7, 9).

Each case names the file (and line) or the config key and what was expected; none is a
traceback and none is accepted silently.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from livepose.core import cli
from livepose.core.datasets import open_dataset
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream import read_posestream
from test_datasets_dvmvs import make_dvmvs
from test_datasets_formats import make_scannet, make_sevenscenes, make_tum

GOOD = "0 0 1 0 0 0 0 1 0 0 0 0 1 0"
TUM_K = {"fx": 10.0, "fy": 10.0, "cx": 7.5, "cy": 5.5}  # the fixtures' 16x12 images (TUM's defaults are for 640x480)
LINES = [GOOD, "1 1 1 0 0 0.5 0 1 0 0 0 0 1 0", "2 0 1 0 0 0.1 0 1 0 0 0 0 1 0", "2 2 1 0 0 1 0 1 0 0 0 0 1 0"]


# ----------------------------------------------------------------------------- item 5: pose-stream files


@pytest.mark.parametrize("ending", ["\n", "\r\n", "\r"], ids=["LF", "CRLF", "CR"])
def test_all_three_line_endings_read_the_same(tmp_path, ending):
    path = tmp_path / "s.txt"
    path.write_bytes(("# header" + ending + ending.join(LINES) + ending).encode())
    s = read_posestream(path)
    assert len(s) == 4 and s.issued.tolist() == [0, 1, 2, 2] and s.poses[1, 0, 3] == 0.5
    path.write_bytes(("# header" + ending + ending.join([*LINES[:2], "2 2 1 0 0 x 0 1 0 0 0 0 1 0"])).encode())
    with pytest.raises(DataFormatError, match=r"s\.txt:4: field 6 is not a number"):  # line numbers count each ending
        read_posestream(path)


@pytest.mark.parametrize("text, message", [
    ("", r"is empty"),
    ("\n\n  \n", r"is empty"),
    ("# only a header\n# and another\n", r"holds no pose estimate"),
])
def test_an_empty_or_estimate_free_stream_is_refused(tmp_path, text, message):
    (tmp_path / "s.txt").write_text(text)
    with pytest.raises(DataFormatError, match=r"s\.txt: " + message):
        read_posestream(tmp_path / "s.txt")


@pytest.mark.parametrize("rotation, message", [
    ("2 0 0 0 2 0 0 0 2", r"not a rotation \(max \|RᵀR − I\| = 3"),  # scaled by 2
    ("1 0.5 0 0 1 0 0 0 1", r"not a rotation"),  # sheared
    ("-1 0 0 0 1 0 0 0 1", r"a reflection \(det -1\)"),
    ("0 0 0 0 0 0 0 0 0", r"not a rotation .* det 0"),  # the all-zero rotation (a singular matrix in the TSDF)
    ("1.02 0 0 0 1 0 0 0 1", r"not a rotation"),  # beyond the stated 0.01
])
def test_a_non_rigid_estimate_is_refused_naming_file_and_line(tmp_path, rotation, message):
    r = rotation.split()
    bad = f"1 1 {r[0]} {r[1]} {r[2]} 0 {r[3]} {r[4]} {r[5]} 0 {r[6]} {r[7]} {r[8]} 0"
    (tmp_path / "s.txt").write_text(f"{GOOD}\n{bad}\n")
    with pytest.raises(DataFormatError, match=r"s\.txt:2: the estimate is not a camera-to-world rigid motion: its 3x3 block is " + message):
        read_posestream(tmp_path / "s.txt")


def test_rotations_within_the_tolerance_and_lost_estimates_pass(tmp_path):
    c, s = np.cos(0.3), np.sin(0.3)
    rounded = f"1 1 {c:.4f} {-s:.4f} 0 0 {s:.4f} {c:.4f} 0 0 0 0 1 0"  # 4 decimals: within tolerance
    (tmp_path / "s.txt").write_text(f"{GOOD}\n{rounded}\n2 2" + " nan" * 12 + "\n")
    assert len(read_posestream(tmp_path / "s.txt")) == 3


@pytest.mark.parametrize("line, message", [
    ("99999999999999999999 0 1 0 0 0 0 1 0 0 0 0 1 0", r"s\.txt:2: field 1 \(issuing frame index\) is 1e\+20, beyond"),
    ("9223372036854775808 9223372036854775808 1 0 0 0 0 1 0 0 0 0 1 0", r"s\.txt:2: field 1 .* beyond"),
    ("1 1 1 0 0 1e300 0 1 0 0 0 0 1 0", r"s\.txt:2: translation \[1e\+300, 0.0, 0.0\] is beyond 1e\+06 m"),
])
def test_indices_beyond_range_and_absurd_translations_are_refused(tmp_path, line, message):
    (tmp_path / "s.txt").write_text(f"{GOOD}\n{line}\n")
    with pytest.raises(DataFormatError, match=message):
        read_posestream(tmp_path / "s.txt")


def test_a_stream_path_that_is_a_folder_is_named(tmp_path):
    with pytest.raises(DataFormatError, match=r"is a folder; expected a LivePose pose-stream file"):
        read_posestream(tmp_path)


# ----------------------------------------------------------------------------- item 6: depth and images


def _png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG that claims width x height pixels (a decompression bomb's header) with no real data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def test_an_8_bit_depth_png_is_refused(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    first = sorted((root / "depth").iterdir())[0]
    Image.fromarray(np.full((12, 16), 200, np.uint8)).save(first)
    ds = open_dataset({"name": "dvmvs", "root": str(root)})
    with pytest.raises(DataFormatError, match=rf"{first.name}: expected a single-channel 16-bit depth PNG, got PIL mode 'L' "
                                              r"\(8 bits per pixel cannot hold metric depth\)"):
        ds[0]


def test_a_depth_map_of_another_size_is_refused_not_resized(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    second = sorted((root / "depth").iterdir())[1]
    Image.fromarray(np.full((6, 8), 1000, np.uint16)).save(second)
    ds = open_dataset({"name": "dvmvs", "root": str(root)})
    ds[0]
    with pytest.raises(DataFormatError, match=rf"{second.name}: expected a 16x12 depth image .* got 8x6; depth is not resized silently"):
        ds[1]
    with pytest.raises(DataFormatError, match=rf"{second.name}: expected a 16x12 depth image"):
        ds.depth(1)  # the live ground truth's path checks it too


def test_a_colour_image_of_another_size_is_refused(tmp_path):
    root = make_tum(tmp_path / "t")
    rgb = sorted((root / "rgb").iterdir())[2]
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(rgb)
    ds = open_dataset({"name": "tum", "root": str(root), "fx": 10.0, "fy": 10.0, "cx": 7.5, "cy": 5.5})
    with pytest.raises(DataFormatError, match=rf"{rgb.name}: expected a 16x12 colour image like the first frame, got 10x10"):
        ds[2]


@pytest.mark.parametrize("reader", ["dvmvs", "scannet", "sevenscenes", "tum"])
def test_decompression_bombs_and_truncated_images_are_refused(tmp_path, reader):
    make = {"dvmvs": make_dvmvs, "scannet": make_scannet, "sevenscenes": make_sevenscenes, "tum": make_tum}[reader]
    root = make(tmp_path / reader)
    depths = sorted(p for p in root.rglob("*.png") if "depth" in str(p.relative_to(root)))
    ds = open_dataset({"name": reader, "root": str(root), **(TUM_K if reader == "tum" else {})})
    _png_header_only(depths[-1], 40_000, 40_000)  # 1.6 G pixels: PIL's bomb limit
    with pytest.raises(DataFormatError, match=rf"{depths[-1].name}: refused as 16-bit depth PNG: .*decompression bomb"):
        ds[len(ds) - 1]
    _png_header_only(depths[-1], 10_000, 10_000)  # 100 M pixels: PIL only warns; refused too
    with pytest.raises(DataFormatError, match=rf"{depths[-1].name}: refused as 16-bit depth PNG"):
        ds[len(ds) - 1]
    depths[-1].write_bytes(depths[0].read_bytes()[:40])  # truncated
    with pytest.raises(DataFormatError, match=rf"{depths[-1].name}: expected a readable 16-bit depth PNG"):
        ds[len(ds) - 1]


@pytest.mark.parametrize("reader", ["dvmvs", "scannet", "sevenscenes", "tum"])
@pytest.mark.parametrize("scale", [0, -1000, float("nan"), float("inf"), "mm"])
def test_a_zero_negative_or_non_finite_depth_scale_is_refused(tmp_path, reader, scale):
    make = {"dvmvs": make_dvmvs, "scannet": make_scannet, "sevenscenes": make_sevenscenes, "tum": make_tum}[reader]
    root = make(tmp_path / reader)
    with pytest.raises(ConfigError, match=r"dataset.depth_scale: expected a finite number > 0"):
        open_dataset({"name": reader, "root": str(root), "depth_scale": scale})


@pytest.mark.parametrize("reader, valid", [
    ("dvmvs", "depth_scale, height, root, scene, width"),
    ("scannet", "depth_scale, height, intrinsics_from, livepose_file, root, scene, width"),
    ("sevenscenes", "depth_scale, height, root, scene, width"),
    ("tum", "cx, cy, depth_scale, fx, fy, height, intrinsics_file, max_dt, max_gt_gap, root, scene, width"),
])
def test_unknown_dataset_keys_are_named_with_the_valid_ones(tmp_path, reader, valid):
    with pytest.raises(ConfigError, match=rf"dataset={reader}: unknown key depht_scale; valid keys: {valid}$"):
        open_dataset({"name": reader, "root": str(tmp_path), "depht_scale": 1000})
    with pytest.raises(ConfigError, match=r"dataset.height: expected an integer >= 1 or null, got 'tall'"):
        open_dataset({"name": reader, "root": str(tmp_path), "height": "tall"})


def test_non_rigid_or_far_ground_truth_poses_are_refused(tmp_path):
    root = make_dvmvs(tmp_path / "s")
    poses = np.loadtxt(root / "poses.txt")
    poses[1, :3] *= 2  # first row of the rotation scaled
    np.savetxt(root / "poses.txt", poses)
    with pytest.raises(DataFormatError, match=r"poses\.txt:2: the pose is not a camera-to-world rigid motion"):
        open_dataset({"name": "dvmvs", "root": str(root)})
    root = make_sevenscenes(tmp_path / "7")
    pose = np.eye(4)
    pose[0, 3] = 1e300
    np.savetxt(root / "frame-000001.pose.txt", pose)
    with pytest.raises(DataFormatError, match=r"frame-000001\.pose\.txt: the pose's translation .* is beyond 1e\+06 m"):
        open_dataset({"name": "sevenscenes", "root": str(root)})


def test_intrinsics_must_be_finite_positive_and_plausible_for_the_image(tmp_path):
    root = make_dvmvs(tmp_path / "s")  # 16x12 images
    for K, message in (("0 0 8\n0 10 6\n0 0 1\n", "expected a pinhole"), ("10 0 inf\n0 10 6\n0 0 1\n", "expected finite"),
                       ("1e-6 0 8\n0 1e-6 6\n0 0 1\n", r"the intrinsics give a 180 x 180 degree field of view for the 16x12 images"),
                       ("1e6 0 8\n0 1e6 6\n0 0 1\n", r"the intrinsics give a 0.000917 x 0.000688 degree field of view"),
                       ("10 0 1e7\n0 10 6\n0 0 1\n", r"the principal point \(1e\+07, 6\) lies far outside the 16x12 images")):
        (root / "K.txt").write_text(K)
        with pytest.raises(DataFormatError, match=r"K\.txt: " + message):
            open_dataset({"name": "dvmvs", "root": str(root)})
    with pytest.raises(DataFormatError, match=r"principal point \(319.5, 239.5\) lies far outside the 16x12 images"):
        open_dataset({"name": "tum", "root": str(make_tum(tmp_path / "t"))})  # TUM's 640x480 defaults on small images


# ----------------------------------------------------------------------------- items 7, 9: commands


def test_posestream_nodes_are_checked(tmp_path):
    from livepose.core.posestream import make_posestream

    ds = open_dataset({"name": "synthetic", "n_frames": 10, "height": 16, "width": 16})
    with pytest.raises(ConfigError, match=r"posestream=static: unknown key file; valid keys: $"):
        make_posestream({"name": "static", "file": "x.txt"}, ds)
    with pytest.raises(ConfigError, match=r"posestream=livepose: unknown key fiel; valid keys: file"):
        make_posestream({"name": "livepose", "fiel": "x.txt"}, ds)
    with pytest.raises(ConfigError, match=r"posestream.seed: expected an integer >= 0, got -1"):
        make_posestream({"name": "simulated", "seed": -1}, ds)


def test_every_subcommand_help_prints_usage(capsys):
    from livepose.core.commands.bench import available

    commands = [["run"], ["demo"], ["plugins"], ["report"], ["eval-mesh"], ["posestream"], ["posestream", "simulate"],
                ["posestream", "stats"], ["bench"], ["train"], ["split"], *(["bench", name] for name in available())]
    for words in commands:
        try:
            rc = cli.main([*words, "--help"])
        except SystemExit as exc:  # argparse's --help and hydra's exit 0 after printing
            rc = exc.code
        out = capsys.readouterr()
        assert rc in (0, None), (words, out.err[-300:])
        assert "Traceback" not in out.out + out.err and ("usage" in (out.out + out.err).lower() or "livepose" in out.out), words


def test_a_closed_stdout_ends_quietly():
    """``livepose plugins | head -1``: no BrokenPipeError traceback, exit 0."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    script = "import sys; from livepose.core.cli import main; sys.exit(main(['plugins']))"
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    proc.stdout.read(5)
    proc.stdout.close()  # the reader goes away after a few bytes
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_simulate_into_a_folder_and_report_on_a_malformed_metrics_json_are_named(tmp_path, capsys):
    assert cli.main(["posestream", "simulate", "dataset.n_frames=10", f"posestream.out={tmp_path}"]) == 1
    assert "is a folder; give the name of the file to write" in capsys.readouterr().err
    bad = tmp_path / "run"
    bad.mkdir()
    for content, field in (('{"method": {"name": "rgbd"}, "strategy": "deintegrate"}', "'method' must be a non-empty string"),
                           ('{"method": "rgbd", "strategy": "deintegrate", "fscore": "high"}', "'fscore' must be a number or null"),
                           ('{"method": "rgbd", "strategy": "deintegrate", "method_config": [1]}', "'method_config' must be an object")):
        (bad / "metrics.json").write_text(content)
        assert cli.main(["report", str(bad)]) == 1
        err = capsys.readouterr().err
        assert "metrics.json: field " + field in err and "Traceback" not in err


def test_eval_mesh_refuses_non_finite_options_and_an_empty_ground_truth(tmp_path, capsys):
    import trimesh

    box = tmp_path / "box.ply"
    trimesh.creation.box().export(box)
    empty = tmp_path / "empty.ply"
    empty.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    for option in (["--threshold", "nan"], ["--threshold", "inf"], ["--downsample", "nan"], ["--downsample", "-1"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(["eval-mesh", str(box), str(box), *option])
        assert exc.value.code == 2 and "expected a" in capsys.readouterr().err
    assert cli.main(["eval-mesh", str(box), str(empty)]) == 1
    assert "holds no vertices, so there is nothing to score against" in capsys.readouterr().err
    assert cli.main(["eval-mesh", str(empty), str(box)]) == 0  # an empty prediction is scored (F 0)
    assert '"fscore": 0.0' in capsys.readouterr().out


def test_an_output_folder_that_cannot_be_created_is_named(tmp_path, capsys):
    """Hydra creates the run folder before livepose runs: its failure is an error naming the path too."""
    (tmp_path / "a_file").write_text("in the way")
    assert cli.main(["run", "dataset.n_frames=10", f"hydra.run.dir={tmp_path / 'a_file' / 'run'}"]) == 1
    err = capsys.readouterr().err
    assert "a_file/run" in err and "Not a directory" in err and "Traceback" not in err
