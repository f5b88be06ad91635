"""Atlas training ground truth: every head's GT voxel must describe the fine voxels that
the coarse-to-fine sparsification assigns to it (regression: the coarse GT grids were
fused at the engine's centres ``I * head_voxel``, (f - 1) / 2 fine voxels off)."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.interfaces import Frame
from livepose.plugins.atlas.model import REDUCED_MODEL, AtlasConfig
from livepose.plugins.atlas.train import head_grid_shift, prepare_scene

WALL_Z = 1.53  # metres; a fronto-parallel wall, so every pixel's depth is exactly this


class _WallScene:
    """Cameras at z = 0 looking down +z (OpenCV axes) at a wall; constant depth maps."""

    name, scene = "wall", "test"

    def __init__(self, n: int = 3) -> None:
        self.k = np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
        self.n = n

    def __len__(self) -> int:
        return self.n

    def frame(self, i: int) -> Frame:
        pose = np.eye(4)
        pose[:3, 3] = [0.05 * i, -0.03 * i, 0.0]
        rng = np.random.default_rng(i)
        return Frame(index=i, image=rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), intrinsics=self.k,
                     depth=np.full((48, 64), WALL_Z, np.float32), gt_pose=pose)


def test_head_grid_shift_is_the_centroid_of_the_covered_fine_voxels():
    assert head_grid_shift(0.08, 0.08) == 0.0
    assert head_grid_shift(0.16, 0.08) == pytest.approx(0.04)
    assert head_grid_shift(0.32, 0.08) == pytest.approx(0.12)


def test_every_head_gt_is_the_tsdf_at_its_cells_fine_centroid():
    cfg = AtlasConfig.from_mapping(REDUCED_MODEL)
    scene = prepare_scene(_WallScene(), cfg, frame_stride=1, gt_stride=1)
    fine = cfg.voxel_size
    for s, vs in enumerate(cfg.head_voxel_sizes()):
        f = int(round(vs / fine))
        tsdf, observed = scene.tsdf[s].numpy(), scene.observed[s].numpy()
        band = observed & (np.abs(tsdf) < 1)
        assert band.sum() > 20, f"head {s}: no band voxels in the wall scene"
        iz = np.nonzero(band)[2]
        # cell I covers fine voxels origin + f*I .. + f - 1; their centres average here
        z_centroid = (scene.origin[2] + f * iz + 0.5 * (f - 1)) * fine
        expected = (WALL_Z - z_centroid) / (3.0 * vs)
        err = np.abs(tsdf[band] - expected) * 3.0 * vs  # metres
        assert err.max() < 0.01, f"head {s} ({vs} m): GT off its cells' centroid by up to {err.max():.3f} m"
        # and the sign of every coarse cell agrees with the fine voxel at its centroid's depth
        assert np.all((np.sign(tsdf[band]) == np.sign(expected)) | (np.abs(expected) < 0.02))


def test_unobserved_targets_are_behind_and_seen_free_ones_in_front():
    """Regression: unobserved voxels were +1 ("free" in livepose's sign), so the loss's
    unobserved-z-column rule taught free space behind every wall; the original's +1 is
    "behind" in its own sign, i.e. -1 in ours."""
    from livepose.plugins.atlas.train import UNOBSERVED_TSDF

    assert UNOBSERVED_TSDF == -1.0
    cfg = AtlasConfig.from_mapping(REDUCED_MODEL)
    scene = prepare_scene(_WallScene(), cfg, frame_stride=1, gt_stride=1)
    fine = cfg.voxel_size
    tsdf, observed = scene.tsdf[-1].numpy(), scene.observed[-1].numpy()
    z = (scene.origin[2] + np.arange(tsdf.shape[2])) * fine
    behind = np.broadcast_to(z > WALL_Z + 3 * fine + 0.01, tsdf.shape)  # beyond the band, behind the wall
    front_free = np.broadcast_to((z < WALL_Z - 3 * fine - 0.01) & (z > 0.3), tsdf.shape)
    assert behind.any() and not observed[behind].any()
    assert np.all(tsdf[behind] == -1.0)
    seen = front_free & observed
    assert seen.sum() > 100 and np.all(tsdf[seen] == 1.0)
    assert np.all(tsdf[~observed] == -1.0)
