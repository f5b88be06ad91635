"""With the linear rgbd method, deintegrate leaves exactly the state of integrating every bundle once."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core import plugins
from livepose.core.interfaces import Bundle, Frame
from livepose.core.scheduler import OnlineSession
from test_scheduler import _random_walk


def _rgbd_parts(carve: bool = False):
    return plugins.get_method("rgbd").build({"name": "rgbd", "voxel_size": 0.08, "trunc_voxels": 3, "max_depth": 3.0, "color": True,
                                             "block_size": 8, "weight": 1.0, "carve_free_space": carve})


def _frame(i: int) -> Frame:
    """A 24x32 view of a wavy wall about 1.5 m ahead; colour and depth vary per frame."""
    h, w = 24, 32
    v, u = np.mgrid[0:h, 0:w]
    depth = (1.5 + 0.2 * np.sin(u / 5.0 + i) + 0.1 * (v / h)).astype(np.float32)
    depth[:2, :2] = 0.0
    image = np.stack([(u * 8 + i) % 256, (v * 10) % 256, np.full_like(u, 40 * (i % 6))], axis=-1).astype(np.uint8)
    K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]])
    return Frame(index=i, image=image, intrinsics=K, depth=depth)


def _run(strategy: str, threshold: float, carve: bool = False):
    poses, updates = _random_walk(seed=5, n=30)
    s = OnlineSession(_rgbd_parts(carve), strategy, {"bundle_size": 3, "update_threshold_m": threshold})
    for t, pose in enumerate(poses):
        s.add_frame(_frame(t), pose)
        s.update_poses(updates.get(t, {}))
        s.step()
    return s


def _voxels(session):
    return session.reconstruction.volume.voxels()


def _assert_same(a, b):
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("threshold,carve", [(1e-9, False), (0.45, False), (1e-9, True)])
def test_rgbd_deintegrate_equals_every_bundle_once(threshold, carve):
    de = _run("deintegrate", threshold, carve)
    assert de.counts["update"] >= 3
    # reference: a fresh volume with every bundle once, at the poses the record holds
    parts = _rgbd_parts(carve)
    ref = parts.new_reconstruction()
    for r in de.bundles.values():
        integrated = r.integrated_poses()
        views = sorted(integrated)
        if views:
            parts.integrator.integrate(ref, Bundle(r.bundle_id, [_frame(v) for v in views], np.stack([integrated[v] for v in views])))
    _assert_same(_voxels(de), ref.volume.voxels())
    if threshold < 1e-6:
        # every change applied: the same state from_scratch rebuilt at the current poses
        _assert_same(_voxels(de), _voxels(_run("from_scratch", threshold, carve)))
    re = _run("reintegrate", threshold, carve)
    assert re.reconstruction.volume.voxels()[0].shape != _voxels(de)[0].shape or not np.array_equal(
        re.reconstruction.volume.voxels()[2], _voxels(de)[2]
    )
