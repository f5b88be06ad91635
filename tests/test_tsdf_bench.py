"""`livepose bench`: the dispatcher and the TSDF benchmark's output contract (not its speed)."""

from __future__ import annotations

import json

import pytest

from livepose.core.commands import bench

KEYS = {
    "voxel_size", "frames", "ours_integrate_ms", "ours_deintegrate_ms", "ours_mesh_ms",
    "open3d_integrate_ms", "open3d_mesh_ms", "integrate_ratio", "deintegrate_ratio",
}


def test_unknown_benchmark_lists_the_available_ones(capsys):
    assert bench.main(["nope"]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "tsdf" in err
    assert "tsdf" in bench.available()


@pytest.mark.shared
@pytest.mark.slow
def test_bench_tsdf_prints_a_table_then_one_json_line(hololens_dir, capsys):
    rc = bench.main(["tsdf", f"dataset.root={hololens_dir}", "tsdf.voxel_size=0.08", "max_frames=4"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any("integrate" in line and "Open3D" not in line for line in lines[:-1])
    result = json.loads(lines[-1])
    assert KEYS <= set(result)
    assert result["frames"] == 4 and result["voxel_size"] == 0.08
    for key in KEYS - {"voxel_size", "frames"}:
        assert result[key] > 0, key
    assert result["integrate_ratio"] == pytest.approx(result["ours_integrate_ms"] / result["open3d_integrate_ms"], rel=0.02)


@pytest.mark.shared
@pytest.mark.slow
def test_bench_tsdf_with_carving_allocates_the_free_space_too(hololens_dir, capsys):
    blocks = {}
    for carve in (False, True):
        args = ["tsdf", f"dataset.root={hololens_dir}", "tsdf.voxel_size=0.08", "max_frames=3", "repeats=1",
                f"tsdf.carve_free_space={str(carve).lower()}"]
        assert bench.main(args) == 0
        result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert result["carve_free_space"] is carve
        blocks[carve] = result["ours_blocks"]
    assert blocks[True] > blocks[False] > 0
