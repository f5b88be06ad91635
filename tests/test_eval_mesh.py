"""`livepose eval-mesh PRED GT`: one JSON object, clear errors naming the bad file."""

from __future__ import annotations

import json

import pytest
import trimesh

from livepose.core.cli import main as cli


@pytest.fixture()
def meshes(tmp_path):
    gt = trimesh.creation.box(extents=(1, 1, 1))
    pred = gt.copy()
    pred.apply_translation((0, 0, 0.03))
    gt.export(tmp_path / "gt.ply")
    pred.export(tmp_path / "pred.obj")
    return tmp_path / "pred.obj", tmp_path / "gt.ply"


def test_prints_one_json_object_with_the_six_metrics(meshes, capsys):
    pred, gt = meshes
    assert cli(["eval-mesh", str(pred), str(gt), "--downsample", "0"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    m = json.loads(out[0])
    assert list(m) == ["acc", "comp", "chamfer", "prec", "recall", "fscore"]
    assert m["acc"] == pytest.approx(0.03) and m["fscore"] == pytest.approx(1.0)
    assert cli(["eval-mesh", str(pred), str(gt), "--downsample", "0", "--threshold", "0.02"]) == 0
    assert json.loads(capsys.readouterr().out)["fscore"] == pytest.approx(0.0)


def test_a_point_cloud_file_is_accepted(meshes, tmp_path, capsys):
    pred, gt = meshes
    trimesh.PointCloud(trimesh.load(gt).vertices).export(tmp_path / "cloud.ply")
    assert cli(["eval-mesh", str(tmp_path / "cloud.ply"), str(gt)]) == 0
    assert json.loads(capsys.readouterr().out)["chamfer"] == pytest.approx(0.0)


def test_missing_and_unreadable_files_are_named(meshes, tmp_path, capsys):
    pred, gt = meshes
    assert cli(["eval-mesh", str(tmp_path / "nope.ply"), str(gt)]) == 1
    err = capsys.readouterr().err
    assert "PRED" in err and "nope.ply" in err and "not found" in err
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a ply file\n")
    assert cli(["eval-mesh", str(pred), str(junk)]) == 1
    err = capsys.readouterr().err
    assert "GT" in err and "junk.ply" in err


def test_bad_threshold_is_rejected(meshes):
    pred, gt = meshes
    with pytest.raises(SystemExit):
        cli(["eval-mesh", str(pred), str(gt), "--threshold", "-1"])
