"""OnlineEvaluator: the per-checkpoint rows, summary, config checks and resume."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from eval_scene import SceneDataset, room_mesh
from livepose.core.errors import ConfigError
from livepose.core.evaluation import OnlineEvaluator, eval_config
from livepose.core.evaluation.metrics import EMPTY_DISTANCE_M

ROW_KEYS = {"t", "acc", "comp", "chamfer", "prec", "recall", "fscore", "n_pred_points", "n_gt_points", "eval_ms"}


def _dense(mesh, edge=0.1):
    return trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge))


@pytest.fixture(scope="module")
def scene():
    return SceneDataset(12), _dense(room_mesh())


def test_default_config_file_matches_the_dataclass():
    from pathlib import Path

    from omegaconf import OmegaConf

    import livepose.configs

    node = OmegaConf.load(Path(livepose.configs.__file__).parent / "eval" / "default.yaml")
    c = eval_config(node)
    assert (c.voxel_size, c.trunc_voxels, c.max_depth, c.threshold, c.downsample) == (0.04, 3.0, 3.0, 0.05, 0.02)
    assert c.trim and c.enabled
    assert c.stride == 1 == eval_config().stride  # the paper's Eq. 1: every frame up to t


def test_checkpoints_give_rows_and_a_summary(scene):
    ds, room = scene
    ev = OnlineEvaluator({"stride": 2, "trim": True, "trim_scale": 0.5}, ds)
    poses = ds.gt_poses
    shifted = room.copy()
    shifted.apply_translation((0.0, 0.0, 0.1))  # 10 cm off: worse than the exact room
    r1 = ev.checkpoint(5, room, poses[:6])
    r2 = ev.checkpoint(11, shifted, poses[:12])
    assert ROW_KEYS <= set(r1) and ev.rows == [r1, r2]
    assert r1["t"] == 5 and r1["fscore"] > 0.9 and r2["fscore"] < r1["fscore"]
    assert r1["n_views"] == 4 and r2["n_views"] == 7  # frames 0, 2, 4 (, 6, 8, 10) and t
    s = ev.summary()
    assert s["fscore"] == pytest.approx((r1["fscore"] + r2["fscore"]) / 2)
    assert s["n_checkpoints"] == 2 and s["eval_s"] == pytest.approx(ev.elapsed_s)
    assert ev.elapsed_s * 1000 == pytest.approx(r1["eval_ms"] + r2["eval_ms"])
    assert len(ev.gt_mesh().faces) > 0


def test_lost_poses_are_skipped(scene):
    ds, room = scene
    ev = OnlineEvaluator({"stride": 1, "trim": False}, ds)
    poses = ds.gt_poses[:6].copy()
    poses[2] = np.inf
    row = ev.checkpoint(5, room, poses)
    assert row["n_views"] == 5 and sorted(ev.live_gt.integrated) == [0, 1, 3, 4, 5]


def test_an_empty_prediction_gives_defined_values(scene):
    ds, _ = scene
    ev = OnlineEvaluator(None, ds)
    row = ev.checkpoint(3, trimesh.Trimesh(), ds.gt_poses[:4])
    assert row["fscore"] == 0.0 and row["acc"] == EMPTY_DISTANCE_M and row["n_pred_points"] == 0
    assert all(math.isfinite(row[k]) for k in ("acc", "comp", "chamfer", "prec", "recall", "fscore"))


def test_summary_before_any_checkpoint_and_disabled_evaluation(scene):
    ds, room = scene
    ev = OnlineEvaluator({"enabled": False}, ds)
    assert ev.checkpoint(3, room, ds.gt_poses[:4]) is None and ev.rows == []
    s = ev.summary()
    assert s["fscore"] is None and s["n_checkpoints"] == 0
    assert len(ev.gt_mesh().vertices) == 0


def test_resume_from_state_dict_gives_the_same_rows(scene):
    ds, room = scene
    poses = ds.gt_poses.copy()
    cfg = {"stride": 1, "trim": False}
    ref = OnlineEvaluator(cfg, ds)
    a = OnlineEvaluator(cfg, ds)
    ref.checkpoint(4, room, poses[:5])
    a.checkpoint(4, room, poses[:5])
    b = OnlineEvaluator(cfg, ds)
    b.load_state_dict(a.state_dict())
    moved = poses.copy()
    moved[:3, :3, 3] += 0.05  # the first frames are corrected after the resume
    r_ref = ref.checkpoint(9, room, moved[:10])
    r_b = b.checkpoint(9, room, moved[:10])
    keys = ("acc", "comp", "chamfer", "prec", "recall", "fscore", "n_gt_points")
    assert [r_b[k] for k in keys] == [r_ref[k] for k in keys]
    assert len(b.rows) == 2
    with pytest.raises(ConfigError, match="stride"):
        OnlineEvaluator({"stride": 3}, ds).load_state_dict(a.state_dict())


@pytest.mark.parametrize(
    "cfg,field",
    [({"voxel_size": 0}, "eval.voxel_size"), ({"stride": 1.5}, "eval.stride"), ({"trim": "yes"}, "eval.trim"), ({"trim_scale": 2}, "eval.trim_scale"), ({"voxelsize": 0.04}, "voxelsize")],
)
def test_bad_config_names_the_field(cfg, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        eval_config(cfg)


def test_wrong_pose_shape_is_rejected(scene):
    ds, room = scene
    ev = OnlineEvaluator(None, ds)
    with pytest.raises(ValueError, match=r"\(6, 4, 4\)"):
        ev.checkpoint(5, room, ds.gt_poses[:3])


def test_threads_and_batched_culling_do_not_change_a_score(scene):
    """The evaluation's speedups are exact: the rows of eval.workers=1 (TSDF updates on one
    thread) and -1 (every core) are identical, and equal an evaluation that trims each
    checkpoint from scratch (no incremental renders, no culling); stride 1 and 4."""
    from livepose.core.evaluation.trim import MeshTrimmer
    from livepose.core.tsdf import set_num_threads

    ds, room = scene
    rng = np.random.default_rng(0)
    poses = ds.gt_poses.copy()
    meshes = []
    for k in range(3):
        m = room.copy()
        corner = (m.vertices - m.vertices.min(0)).max(1) < 0.6 + 0.3 * k  # a corner of the room moves
        m.vertices[corner] += rng.normal(0, 0.01, 3)
        meshes.append(m)
    keep = {}
    for stride in (1, 4):
        got = {}
        for workers in (1, -1, "scratch"):
            ev = OnlineEvaluator({"stride": stride, "trim_scale": 0.5, "workers": 1 if workers == "scratch" else workers}, ds)
            if workers == "scratch":  # every checkpoint trimmed from scratch
                def from_scratch(mesh, views, _t=ev.trimmer):
                    out = MeshTrimmer(_t.voxel_size, _t.trunc_voxels, _t.max_depth, _t.scale).trim(mesh, [views[k] for k in sorted(views)])
                    _t.last_timing = dict.fromkeys(("cull_ms", "render_ms", "fuse_ms", "mesh_ms", "n_rendered", "n_refused"), 0)
                    return out

                ev.trimmer.update = from_scratch
            moved = poses.copy()
            for t, mesh in zip((4, 7, 11), meshes):
                moved[:2, :3, 3] += 0.002  # two early frames re-posed between checkpoints, the others not
                ev.checkpoint(t, mesh, moved[: t + 1])
                if workers == 1 and t > 4:
                    assert 0 < ev.rows[-1]["trim_rendered"] < ev.rows[-1]["n_views"]  # culling left views out
            got[workers] = [{k: r[k] for k in ("acc", "comp", "prec", "recall", "fscore", "n_pred_points", "n_gt_points")} for r in ev.rows]
        assert got[1] == got[-1] == got["scratch"]
        keep[stride] = got[1]
    assert keep[1] != keep[4]
    assert set_num_threads(None) >= 1  # the evaluator put the default back
    with pytest.raises(ConfigError, match="TSDF threads"):
        set_num_threads(0)


def test_a_point_cloud_output_is_scored_untrimmed_and_said_so(scene, caplog):
    """A method whose extract_mesh gives a trimesh.PointCloud cannot be rendered for trimming (issue 20)."""
    ds, room = scene
    cloud = trimesh.PointCloud(room.vertices)
    ev = OnlineEvaluator({"stride": 2, "trim": True, "trim_scale": 0.5}, ds)
    with caplog.at_level("WARNING", logger="livepose.eval"):
        row = ev.checkpoint(5, cloud, ds.gt_poses[:6])
        ev.checkpoint(11, cloud, ds.gt_poses[:12])
    assert row["trim_skipped"] is True and row["fscore"] is not None and row["n_pred_points"] > 0
    warnings = [r for r in caplog.records if "point cloud" in r.getMessage()]
    assert len(warnings) == 1 and "scored untrimmed" in warnings[0].getMessage()  # said once, not per checkpoint
    untrimmed = OnlineEvaluator({"stride": 2, "trim": False}, ds).checkpoint(5, cloud, ds.gt_poses[:6])
    assert row["fscore"] == untrimmed["fscore"]  # exactly what trim=false would score
