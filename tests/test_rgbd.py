"""The rgbd method plugin: registration, build from its yaml, exact F-, checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import livepose
from livepose import Bundle, Frame
from livepose.core.errors import ConfigError
from livepose.core.config import compose
from livepose.core.plugins import get_method
from livepose.plugins.rgbd.config import RGBDConfig

K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def wall_frame(index: int, dist: float) -> Frame:
    """A camera ``dist`` metres in front of a fronto-parallel wall with a step in it."""
    depth = np.full((48, 64), dist, np.float32)
    depth[:, 40:] -= 0.3
    image = np.zeros((48, 64, 3), np.uint8)
    image[..., 0] = 30 + index * 20
    return Frame(index=index, image=image, intrinsics=K, depth=depth)


def bundle(bid: int, frames: list[Frame], shift: float = 0.0) -> Bundle:
    poses = []
    for f in frames:
        p = np.eye(4)
        p[0, 3] = 0.05 * f.index + shift
        poses.append(p)
    return Bundle(bid, frames, np.stack(poses))


@pytest.fixture()
def parts():
    return get_method("rgbd").build(RGBDConfig())


def test_rgbd_is_registered_with_exact_deintegration():
    spec = get_method("rgbd")
    assert spec.deintegration == "exact" and spec.needs_depth
    assert spec.config is RGBDConfig
    cfg = compose("run", ["method=rgbd"]).method
    assert cfg.name == "rgbd" and cfg.voxel_size == 0.04 and cfg.trunc_voxels == 3 and cfg.color is True


def test_build_gives_tsdf_parts(parts):
    assert parts.info["integration"] == "linear (TSDF)"
    rec = parts.new_reconstruction()
    assert rec.volume.voxel_size == 0.04 and rec.volume.color
    assert len(rec.extract_mesh().faces) == 0


def test_deintegrating_a_bundle_restores_the_state_exactly(parts):
    rec = parts.new_reconstruction()
    keep = bundle(0, [wall_frame(0, 1.5), wall_frame(1, 1.6)])
    stale = bundle(1, [wall_frame(2, 1.4), wall_frame(3, 1.5)], shift=0.1)
    parts.integrator.integrate(rec, keep)
    ref = rec.state_dict()["volume"]
    parts.integrator.integrate(rec, stale)
    assert rec.volume.n_blocks > 0
    parts.deintegrator.deintegrate(rec, stale)
    got = rec.state_dict()["volume"]
    for key in ("block_coords", "tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(ref[key], got[key])
    # re-integrated with corrected poses: the same as integrating those poses directly
    fixed = bundle(1, stale.frames, shift=0.0)
    parts.integrator.integrate(rec, fixed)
    direct = parts.new_reconstruction()
    parts.integrator.integrate(direct, keep)
    parts.integrator.integrate(direct, fixed)
    np.testing.assert_array_equal(rec.state_dict()["volume"]["tsdf_sum"], direct.state_dict()["volume"]["tsdf_sum"])
    mesh = rec.extract_mesh()
    assert len(mesh.faces) > 0 and mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)


def test_checkpoint_round_trip(parts):
    rec = parts.new_reconstruction()
    parts.integrator.integrate(rec, bundle(0, [wall_frame(0, 1.5)]))
    other = parts.new_reconstruction()
    other.load_state_dict(rec.state_dict())
    assert other.memory_bytes() > 0
    np.testing.assert_array_equal(other.volume.voxels()[1], rec.volume.voxels()[1])


def test_missing_depth_is_a_clear_error(parts):
    frame = wall_frame(0, 1.5)
    frame.depth = None
    frame.name = "img_0007"
    with pytest.raises(ValueError, match="needs sensor depth.*img_0007"):
        parts.integrator.integrate(parts.new_reconstruction(), bundle(3, [frame]))


@pytest.mark.parametrize("field,value", [("voxel_size", -1), ("trunc_voxels", "abc"), ("color", "yes"), ("block_size", 1),
                                         ("carve_free_space", "yes")])
def test_bad_config_names_the_field(field, value):
    cfg = {"name": "rgbd", field: value}
    with pytest.raises(ConfigError, match=f"method.{field}"):
        get_method("rgbd").build(cfg)


@pytest.mark.parametrize("override,message", [
    ("+method.voxel_sise=0.02", r"method=rgbd: unknown key voxel_sise; valid keys: block_size, carve_free_space, color, max_depth"),
    ("method.block_size=40", r"method.block_size: expected an integer >= 2 and <= 32, got 40"),
])
def test_the_typed_config_refuses_bad_overrides_before_the_build(override, message, tmp_path):
    from livepose.core.method_config import build_method

    cfg = compose("run", [override])
    with pytest.raises(ConfigError, match=message):
        build_method(get_method("rgbd"), cfg.method)


def test_a_wrong_type_fails_while_composing_naming_the_key():
    with pytest.raises(ConfigError, match="method.voxel_size"):
        compose("run", ["method.voxel_size=abc"])
    with pytest.raises(ConfigError, match="voxel_sise"):  # without '+' Hydra refuses the unknown key itself
        compose("run", ["method.voxel_sise=0.02"])
