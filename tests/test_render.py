"""The trim's z-buffer renderer (livepose.core.evaluation.render) against Open3D's ray casting."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from livepose.core.evaluation.render import MeshForRendering, render_depth
from livepose.core.evaluation.trim import camera_rays


def _raycast(mesh, K, pose, hw):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    t = scene.cast_rays(o3d.core.Tensor(camera_rays(K, pose, hw)))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(hw)


def _look_at(eye, target):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], 1)
    pose[:3, 3] = eye
    return pose


def _room():
    """A 4 x 3 x 2.5 m room seen from inside (every view has triangles crossing the camera plane), a box in it."""
    room = trimesh.creation.box(extents=(4.0, 3.0, 2.5))
    room = room.subdivide().subdivide().subdivide()
    room.invert()
    box = trimesh.creation.box(extents=(0.5, 0.4, 0.8))
    box.apply_translation((1.0, 0.5, -0.8))
    return trimesh.util.concatenate([room, box])


K = np.array([[60.0, 0.0, 39.5], [0.0, 60.0, 29.5], [0.0, 0.0, 1.0]])
HW = (60, 80)


@pytest.mark.parametrize("seed", range(3))
def test_the_z_buffer_gives_the_depths_a_ray_cast_gives(seed):
    rng = np.random.default_rng(seed)
    mesh = _room()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    sphere.apply_translation((-1.0, -0.6, 0.2))
    mesh = trimesh.util.concatenate([mesh, sphere])
    n_pixels = n_hit_mismatch = 0
    for _ in range(6):
        eye = rng.uniform((-1.5, -1.0, -0.8), (1.5, 1.0, 0.8))
        pose = _look_at(eye, rng.uniform((-2, -1.5, -1.2), (2, 1.5, 1.2)))
        ours = render_depth(MeshForRendering(mesh.vertices, mesh.faces), K, pose, HW)
        ref = _raycast(mesh, K, pose, HW)
        both = (ours > 0) & (ref > 0)
        n_hit_mismatch += int(((ours > 0) != (ref > 0)).sum())
        n_pixels += ours.size
        assert both.sum() > 0.9 * ours.size  # inside a closed room nearly every ray hits
        np.testing.assert_allclose(ours[both], ref[both], rtol=1e-4)  # Embree works in float32
    assert n_hit_mismatch <= 1e-3 * n_pixels  # only rays that graze an edge may differ


def test_a_few_pixels_render_as_in_the_full_view_and_edge_cases():
    mesh = _room()
    prepared = MeshForRendering(mesh.vertices, mesh.faces)
    pose = _look_at(np.array([0.3, -0.2, 0.1]), np.array([2.0, 1.0, -0.5]))
    full = render_depth(prepared, K, pose, HW)
    pix = np.array([0, 7, 80 * 30 + 41, 80 * 59 + 79, 1234])
    assert np.array_equal(render_depth(prepared, K, pose, HW, pix), full.reshape(-1)[pix])
    assert render_depth(prepared, K, pose, HW, np.zeros(0, np.int64)).shape == (0,)
    # cells of any size (one face per cell, one cell for all) draw the same depths
    for cell in (0.01, 100.0):
        assert np.array_equal(render_depth(MeshForRendering(mesh.vertices, mesh.faces, cell), K, pose, HW), full)
    assert not render_depth(MeshForRendering(mesh.vertices, np.zeros((0, 3), np.int64)), K, pose, HW).any()  # no faces
    # a degenerate (zero-area) triangle and one wholly behind the camera draw nothing
    tri = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.2, 0.0, 2.0], [0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 1.0, -1.0]])
    assert not render_depth(MeshForRendering(tri, np.array([[0, 1, 2], [3, 4, 5]])), K, np.eye(4), HW).any()
    # one triangle facing the camera at z = 2: its pixels read 2, the others 0
    one = render_depth(MeshForRendering(np.array([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [0.0, 1.0, 2.0]]), np.array([[0, 1, 2]])),
                       K, np.eye(4), HW)
    assert set(np.unique(one).tolist()) == {0.0, 2.0} and (one == 2.0).sum() > 100


def test_a_mesh_with_non_finite_or_dangling_vertices_is_a_clear_error():
    """A method's mesh with a NaN vertex would render garbage (and then be scored): refused, naming it."""
    v = np.array([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [0.0, 1.0, 2.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"1 of its 4 vertices used by faces are not finite \(first: vertex 3\)"):
        MeshForRendering(v, np.array([[0, 1, 2], [1, 2, 3]]))
    MeshForRendering(v, np.array([[0, 1, 2]]))  # an unused non-finite vertex is harmless
    with pytest.raises(ValueError, match="faces refer to vertices 0..7, but there are 4 vertices"):
        MeshForRendering(v, np.array([[0, 1, 7]]))


def test_pixel_lists_outside_the_image_are_refused():
    """A flat pixel index below 0 or past the image is an error naming the valid range (the
    compiled renderer would otherwise write outside its buffers); an empty list renders nothing."""
    prepared = MeshForRendering(*_flat_tri())
    with pytest.raises(ValueError, match=r"flat indices 0\.\.4799 of the 60x80 image"):
        render_depth(prepared, K, np.eye(4), HW, np.array([5, 4800]))
    with pytest.raises(ValueError, match="flat indices"):
        render_depth(prepared, K, np.eye(4), HW, np.array([-1]))
    with pytest.raises(ValueError, match="flat indices"):
        render_depth(prepared, K, np.eye(4), HW, np.array([[1, 2]]))
    assert render_depth(prepared, K, np.eye(4), HW, np.zeros(0, np.int64)).shape == (0,)
    full = render_depth(prepared, K, np.eye(4), HW)
    pix = np.array([0, 2430, 2431, 4799])
    np.testing.assert_array_equal(render_depth(prepared, K, np.eye(4), HW, pix), full.reshape(-1)[pix])


def _flat_tri():
    return np.array([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [0.0, 1.0, 2.0]]), np.array([[0, 1, 2]])
