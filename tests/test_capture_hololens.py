"""The hololens sample re-exported as a Stray Scanner folder and a COLMAP text model (the
test builds both), read back through ``livepose posestream simulate posestream=static``
and, for Stray Scanner, reconstructed by rgbd with a simulated stream and de-integration."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from capture_fixtures import dataset_arrays, write_colmap, write_strayscanner
from livepose.core import cli
from livepose.core.datasets import open_dataset

pytestmark = [pytest.mark.shared, pytest.mark.usefixtures("keep_logging")]


@pytest.fixture(scope="module")
def hololens(hololens_dir):
    return open_dataset({"name": "dvmvs", "root": str(hololens_dir)})


@pytest.fixture(scope="module")
def exports(hololens, tmp_path_factory):
    """{format: folder}: mp4 RGB via PyAV, depth (mm) and confidence at half resolution,
    odometry.csv as the app writes it; COLMAP cameras.txt / images.txt (world-to-camera)."""
    root = tmp_path_factory.mktemp("hololens-exports")
    imgs, deps, P, K = dataset_arrays(hololens)
    stray = write_strayscanner(root / "stray-hololens", imgs, deps, P, K, depth_factor=2)
    colmap = write_colmap(root / "colmap-hololens", hololens._images, P, K, imgs[0].shape[:2])
    return {"strayscanner": stray, "colmap": colmap}


@pytest.mark.parametrize("fmt", ["strayscanner", "colmap"])
def test_static_stream_gives_back_the_sample_poses(fmt, exports, hololens, tmp_path, capsys, caplog):
    from livepose.core.posestream import read_posestream

    out = tmp_path / "static.txt"
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        rc = cli.main(["posestream", "simulate", "posestream=static", f"dataset={fmt}", f"dataset.root={exports[fmt]}",
                       f"posestream.out={out}"])
    assert rc == 0
    assert not [r for r in caplog.records if r.name == "livepose.conventions"]  # no convention warning on the right poses
    stream = read_posestream(out)
    gt = hololens.gt_poses
    got = stream.poses_at(len(gt), len(gt))
    assert len(stream) == len(gt) == 373
    err = np.abs(got - gt).max()
    assert err < 1e-4, err  # the sample's 6-digit rotations are not exactly orthonormal: ~1e-5 through quaternions
    if fmt == "strayscanner":
        ds = open_dataset({"name": "strayscanner", "root": str(exports[fmt])})
        assert ds.image_size == (180, 270) and ds.rgb_hw == (360, 540)  # depth at half resolution


@pytest.mark.slow
def test_rgbd_with_deintegration_on_the_strayscanner_export(exports, tmp_path, capsys):
    run_dir = tmp_path / "run"
    rc = cli.main(["run", "dataset=strayscanner", f"dataset.root={exports['strayscanner']}", "method=rgbd",
                   "posestream=simulated", "strategy=deintegrate", "max_frames=120", "save_meshes=false",
                   f"hydra.run.dir={run_dir}"])
    assert rc == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["fscore"] >= 0.8, metrics["fscore"]
