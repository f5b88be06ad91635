"""The LivePose pose-stream format: exact round trip, semantics, every bad-input error."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.bench.posestream import random_rotations
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream import make_posestream, read_posestream, write_posestream
from livepose.core.posestream.ops import complete_for_dataset, stream_stats, total_update_distance
from livepose.core.posestream.stream import PoseStream

GOOD = "0 0 1 0 0 0 0 1 0 0 0 0 1 0\n"


def _random_stream(rng, m=500, n=60) -> PoseStream:
    issued = np.sort(rng.integers(0, n, m))
    frame = np.minimum(issued, rng.integers(0, n, m))
    poses = np.tile(np.eye(4), (m, 1, 1))
    poses[:, :3, :3] = random_rotations(rng, m)  # full-precision floats
    poses[:, :3, 3] = rng.standard_normal((m, 3)) * rng.uniform(-1e3, 1e3, (m, 3))
    poses[3, :3, :] = np.nan
    poses[4, 0, 0] = -np.inf
    poses[5, 1, 3] = -0.0
    poses[6, 2, 3] = 5e-324  # denormal
    return PoseStream(issued=issued, frame=frame, poses=poses)


def test_round_trip_is_exact(tmp_path):
    s = _random_stream(np.random.default_rng(1))
    path = write_posestream(tmp_path / "s.txt", s, header="made by a test\nsecond line")
    r = read_posestream(path)
    np.testing.assert_array_equal(r.issued, s.issued)
    np.testing.assert_array_equal(r.frame, s.frame)
    assert np.array_equal(r.poses, s.poses, equal_nan=True)
    assert np.signbit(r.poses[5, 1, 3])
    # writing what was read gives the same bytes
    again = write_posestream(tmp_path / "t.txt", r, header="made by a test\nsecond line")
    assert again.read_bytes() == path.read_bytes()


def test_semantics_events_and_current_pose(tmp_path):
    text = (
        "0 0 1 0 0 0 0 1 0 0 0 0 1 0\n"
        "1 1 1 0 0 1 0 1 0 0 0 0 1 0\n"
        "\n# a comment line\n"
        "2 2 nan nan nan nan nan nan nan nan nan nan nan nan\n"
        "2 0 1 0 0 0.5 0 1 0 0 0 0 1 0\n"
        "3 2 1 0 0 2 0 1 0 0 0 0 1 0\n"
        "3 2 1 0 0 3 0 1 0 0 0 0 1 0\n"  # same event, same frame: the later line wins
    )
    (tmp_path / "s.txt").write_text(text)
    s = read_posestream(tmp_path / "s.txt")
    assert len(s) == 6
    events = list(s.events())
    assert [t for t, _ in events] == [0, 1, 2, 3]
    assert sorted(events[2][1]) == [0, 2]
    at2 = s.poses_at(2)
    assert at2[0, 0, 3] == 0.5 and not np.isfinite(at2[2]).all()
    assert s.poses_at(3)[2, 0, 3] == 3.0
    frames, dist = total_update_distance(s)
    np.testing.assert_allclose(dist, [0.5, 0.0, 1.0])  # frame 2: the lost estimate is skipped, 2 -> 3
    st = stream_stats(s)
    assert st["n_frames"] == 3 and st["n_estimates"] == 6 and st["n_update_events"] == 2
    assert st["frac_updated"] == pytest.approx(2 / 3)
    assert st["frac_ge_0_5m"] == pytest.approx(2 / 3) and st["frac_ge_1m"] == pytest.approx(1 / 3)


@pytest.mark.parametrize(
    "bad_line, message",
    [
        ("1 1 1 0 0 0 0 1 0 0 0 0 1\n", r"s\.txt:3: expected 14 numbers .* got 13 fields"),
        ("1 1 1 0 0 0 0 1 0 0 0 0 1 0 7\n", r"s\.txt:3: expected 14 numbers .* got 15 fields"),
        ("1 1 1 0 0 x 0 1 0 0 0 0 1 0\n", r"s\.txt:3: field 6 is not a number: 'x'"),
        ("1 -1 1 0 0 0 0 1 0 0 0 0 1 0\n", r"s\.txt:3: field 2 \(frame index\) must be a non-negative integer, got -1"),
        ("-2 0 1 0 0 0 0 1 0 0 0 0 1 0\n", r"s\.txt:3: field 1 \(issuing frame index\) must be a non-negative integer"),
        ("1.5 0 1 0 0 0 0 1 0 0 0 0 1 0\n", r"s\.txt:3: field 1 .* non-negative integer, got 1.5"),
        ("1 4 1 0 0 0 0 1 0 0 0 0 1 0\n", r"s\.txt:3: an estimate for frame 4 issued at frame 1"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path, bad_line, message):
    (tmp_path / "s.txt").write_text(GOOD + "\n" + bad_line + GOOD)
    with pytest.raises(DataFormatError, match=message):
        read_posestream(tmp_path / "s.txt")


def test_bad_line_deep_in_a_big_file_is_located(tmp_path, monkeypatch):
    import livepose.core.posestream.fileformat as ff

    monkeypatch.setattr(ff, "_CHUNK_BYTES", 4096)  # several chunks: line numbers carry over
    lines = [f"{i} {i} 1 0 0 0 0 1 0 0 0 0 1 0\n" for i in range(2000)]
    lines[1733] = "1733 1733 1 0 0 0 0 1 0 0 0 0 1 zero\n"
    (tmp_path / "s.txt").write_text("".join(lines))
    with pytest.raises(DataFormatError, match=r"s\.txt:1734: field 14 is not a number"):
        read_posestream(tmp_path / "s.txt")
    lines[1733] = "1733 1733 1 0 0 0 0 1 0 0 0 0 1\n"
    (tmp_path / "s.txt").write_text("".join(lines))
    with pytest.raises(DataFormatError, match=r"s\.txt:1734: expected 14 numbers"):
        read_posestream(tmp_path / "s.txt")
    lines[1733] = "1733 1733 1 0 0 0 0 1 0 0 0 0 1 0\n"
    (tmp_path / "s.txt").write_text("".join(lines))
    assert len(read_posestream(tmp_path / "s.txt")) == 2000


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match=r"nope\.txt: missing pose-stream file"):
        read_posestream(tmp_path / "nope.txt")


class _DS:
    def __init__(self, n):
        self.gt_poses = np.tile(np.eye(4), (n, 1, 1))

    def __len__(self):
        return len(self.gt_poses)


def test_livepose_spec_completes_and_checks_against_dataset(tmp_path, monkeypatch):
    (tmp_path / "s.txt").write_text("0 0 1 0 0 0 0 1 0 0 0 0 1 0\n3 1 1 0 0 1 0 1 0 0 0 0 1 0\n")
    monkeypatch.chdir(tmp_path)
    s = make_posestream({"name": "livepose", "file": "s.txt"}, _DS(4))
    # every frame gets an estimate at its own index: frame 1 is lost until 3, frames 2, 3 lost
    own = s.issued == s.frame
    assert sorted(s.frame[own].tolist()) == [0, 1, 2, 3]
    assert not np.isfinite(s.poses_at(2)[1]).all() and s.poses_at(3)[1, 0, 3] == 1.0
    with pytest.raises(DataFormatError, match=r"frame 1 .* only 1 frames"):
        make_posestream({"name": "livepose", "file": "s.txt"}, _DS(1))
    with pytest.raises(ConfigError, match="posestream.file is required"):
        make_posestream({"name": "livepose", "file": "???"}, _DS(4))


def test_complete_keeps_a_complete_stream():
    idx = np.arange(3)
    s = PoseStream(issued=idx, frame=idx, poses=np.tile(np.eye(4), (3, 1, 1)))
    assert complete_for_dataset(s, 3) is s


def test_bench_posestream_round_trip(capsys):
    import json

    from livepose.core.cli import main

    assert main(["bench", "posestream", "lines=2000"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["round_trip_exact"] and res["lines"] == 2000
    assert main(["bench", "posestream", "rows=5"]) == 1
