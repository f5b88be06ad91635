"""The run viewer (issue 19): a rerun recording read back headless with ``rerun rrd print``, the
``viewer`` group's checks, ``viewer=none`` importing nothing, ``save_meshes=checkpoints``.

Runs are tiny synthetic ones (40 frames of 60x80, coarse voxels, a 1 cm update threshold so
that bundles are updated); each takes a few seconds.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import trimesh

from livepose.core.config import compose
from livepose.core.errors import ConfigError
from livepose.core.runner import run_online

pytestmark = pytest.mark.usefixtures("keep_logging")

TINY = ["dataset.n_frames=40", "dataset.height=60", "dataset.width=80", "method.voxel_size=0.08", "eval.stride=8",
        "eval.trim=false", "save_meshes=false", "filter.update_threshold_m=0.01"]


def _cfg(*extra: str):
    return compose("run", [*TINY, *extra])


def rrd_rows(path: Path) -> dict[str, list[dict[str, str]]]:
    """Entity path -> its rows (column name -> cell text), from ``rerun rrd print -vvv``."""
    out = subprocess.run([sys.executable, "-m", "rerun", "rrd", "print", "-vvv", str(path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    entity, columns = None, None
    for line in out.stdout.splitlines():
        m = re.match(r"Chunk\(\S+\) with \d+ rows \([^)]*\) - (\S+) - ", line)
        if m:
            entity, columns = m.group(1), None
            continue
        cells = [c.strip(" │") for c in line.split("┆")]
        if entity is None or len(cells) < 2:
            continue
        if columns is None and cells[0] == "RowId":
            columns = cells
        elif columns is not None and cells[0].startswith("row_"):
            rows[entity].append(dict(zip(columns, cells)))
    return rows


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One tiny run with viewer=rerun viewer.save=run.rrd: (metrics, run folder, rows of the recording)."""
    root = tmp_path_factory.mktemp("viewer")
    rrd = root / "rec" / "run.rrd"
    m = run_online(_cfg("viewer=rerun", f"viewer.save={rrd}"), root / "run")
    assert rrd.is_file()
    return m, root / "run", rrd_rows(rrd)


def test_the_recording_has_a_mesh_per_checkpoint_the_cameras_and_the_scalars(recorded):
    m, run, rows = recorded
    checkpoints = [r for r in csv.DictReader((run / "checkpoints.csv").open())]
    assert len(checkpoints) == m["n_checkpoints"] >= 3 and m["n_bundles_update"] >= 1
    meshes = [r for r in rows["/world/prediction"] if "Mesh3D:vertex_positions" in r]
    assert [int(r["checkpoint"]) for r in meshes] == list(range(m["n_checkpoints"]))
    assert [int(r["frame"]) for r in meshes] == [int(c["t"]) for c in checkpoints]
    # the rgbd method colours its mesh (no normals needed); the uncoloured live GT gets normals for shading
    assert "Mesh3D:vertex_colors" in meshes[0] and "Mesh3D:vertex_normals" not in meshes[0]
    assert rows["/world/ground_truth"] and all("Mesh3D:vertex_normals" in r for r in rows["/world/ground_truth"])
    # every keyframe is a camera: a Pinhole below a Transform3D
    pinholes = {e for e, rs in rows.items() if any("Pinhole:image_from_camera" in r for r in rs)}
    transforms = {e for e, rs in rows.items() if any("Transform3D:translation" in r for r in rs)}
    assert len(pinholes) == m["n_keyframes"] and {p.rsplit("/", 1)[0] for p in pinholes} == transforms
    assert all(any("Image:buffer" in r for r in rows[p]) for p in pinholes)
    # a Scalars series with one value per (scored) checkpoint, equal to checkpoints.csv
    fscores = rows["/metrics/fscore"]
    assert [int(r["checkpoint"]) for r in fscores] == list(range(m["n_checkpoints"]))
    assert [float(r["Scalars:scalars"].strip("[]")) for r in fscores] == pytest.approx(
        [float(c["fscore"]) for c in checkpoints], rel=1e-9)
    assert {"/metrics/chamfer", "/latency/update_ms", "/latency/new_ms", "/world/trajectory"} <= set(rows)
    # the update events: stale and new cameras, and the strategy's action in the text log
    assert rows["/world/update/stale"] and rows["/world/update/new"]
    texts = [r["TextLog:text"] for r in rows["/events"]]
    assert sum("update: de-integrate at stale poses, re-integrate at new poses" in t for t in texts) == m["n_bundles_update"]
    assert sum(" new: integrate " in t for t in texts) == m["n_bundles_new"]


def test_the_viewer_changes_no_result_and_no_fingerprint(recorded, tmp_path):
    m, run, _ = recorded
    plain = run_online(_cfg(), tmp_path / "plain")
    assert plain["fingerprint"] == m["fingerprint"] and plain["fscore"] == m["fscore"]
    assert "viewer.save" not in m["fingerprint_inputs"]


def test_viewer_none_imports_no_rerun(tmp_path, monkeypatch):
    """viewer=none (the default) never imports rerun: with the module made unimportable the run still works."""
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    monkeypatch.setitem(sys.modules, "livepose.core.viewer.rerun_viewer", None)
    m = run_online(_cfg("dataset.n_frames=20"), tmp_path / "run")
    assert m["n_checkpoints"] >= 1
    with pytest.raises(ConfigError, match=r"viewer=rerun needs rerun-sdk.*livepose\[viewer\]"):
        run_online(_cfg("viewer=rerun", f"viewer.save={tmp_path / 'x.rrd'}"), tmp_path / "run2")
    assert not (tmp_path / "run2").exists() and not (tmp_path / "x.rrd").exists()


def test_a_fresh_interpreter_with_viewer_none_has_no_rerun_module(tmp_path):
    code = ("import sys; from livepose.core.config import compose; from livepose.core.runner import run_online; "
            f"run_online(compose('run', {TINY + ['dataset.n_frames=12']!r}), {str(tmp_path / 'run')!r}); "
            "print('rerun' in sys.modules, any(k.startswith('rerun') for k in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["False", "False"]


@pytest.mark.parametrize("overrides, message", [
    (["viewer=rerun"], r"viewer=rerun logs nowhere: add viewer.save=FILE.rrd"),
    (["viewer=rerun", "viewer.save=a.rrd", "+viewer.colour=red"], r"viewer=rerun: unknown key colour; valid keys: .*camera_size"),
    (["viewer=rerun", "viewer.save=a.rrd", "viewer.image_width=2"], r"viewer.image_width: expected an integer >= 8, got 2"),
    (["viewer=rerun", "viewer.save=a.rrd", "viewer.spawn=maybe"], r"viewer.spawn: expected true or false, got 'maybe'"),
    (["viewer=rerun", "viewer.save=a.rrd", "viewer.normals=true"], r"viewer.normals: expected 'uncoloured' \| 'all' \| 'none', got True"),
    (["viewer.name=vtk"], r"viewer=vtk: unknown viewer; valid: none, rerun"),
    (["save_meshes=every"], r"save_meshes: expected .*'checkpoints'.*got 'every'"),
])
def test_bad_viewer_settings_are_refused_before_any_data_is_read(overrides, message, tmp_path):
    with pytest.raises(ConfigError, match=message):
        run_online(_cfg(*overrides), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_viewer_save_into_a_folder_and_spawn_without_a_display_are_refused(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match=r"viewer.save=.*: is a folder; expected the path of a .rrd file"):
        run_online(_cfg("viewer=rerun", f"viewer.save={tmp_path}"), tmp_path / "run")
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match=r"viewer.spawn=true needs a display.*viewer.serve=true"):
        run_online(_cfg("viewer=rerun", "viewer.spawn=true"), tmp_path / "run")


def test_save_meshes_checkpoints_writes_a_numbered_pair_per_checkpoint(tmp_path):
    m = run_online(_cfg("save_meshes=checkpoints", "dataset.n_frames=24"), tmp_path / "run")
    folder = tmp_path / "run" / "checkpoint_meshes"
    index = list(csv.DictReader((folder / "index.csv").open()))
    checkpoints = list(csv.DictReader((tmp_path / "run" / "checkpoints.csv").open()))
    assert len(index) == m["n_checkpoints"] == len(checkpoints) >= 2
    assert [r["t"] for r in index] == [c["t"] for c in checkpoints]
    for k, r in enumerate(index):
        assert r["mesh"] == f"mesh_{k:04d}.ply" and r["gt"] == f"gt_{k:04d}.ply"
        pred, gt = trimesh.load(folder / r["mesh"]), trimesh.load(folder / r["gt"])
        assert len(pred.vertices) > 0 and len(gt.vertices) > 0
    last = trimesh.load(folder / index[-1]["mesh"])
    final = trimesh.load(tmp_path / "run" / "mesh_final.ply")
    assert len(last.vertices) == len(final.vertices)  # the last checkpoint's mesh is the final one here
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["n_checkpoints"] == len(index)


def test_vertex_normals_agree_with_trimesh_on_a_smooth_surface():
    from livepose.core.viewer.rerun_viewer import vertex_normals

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    normals = vertex_normals(sphere.vertices, sphere.faces)
    assert normals.shape == sphere.vertices.shape and normals.dtype.name == "float32"
    assert (normals * sphere.vertex_normals).sum(axis=1).min() > 0.999
    # radial on a sphere, and a vertex without faces gets a zero normal, not NaN
    assert (normals * (sphere.vertices / 0.5)).sum(axis=1).min() > 0.999
    lonely = vertex_normals([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], [[0, 1, 2]])
    assert np.allclose(lonely[:3], [[0, 0, 1]] * 3) and (lonely[3] == 0).all()


@pytest.mark.shared
@pytest.mark.slow
def test_the_must_show_command_on_the_hololens_sample(hololens_dir, tmp_path):
    """`livepose run dataset=dvmvs dataset.root=... viewer=rerun viewer.save=run.rrd` (the first 150 frames;
    docs/viewer.md has the whole sequence's figures)."""
    from livepose.core import cli

    rrd = tmp_path / "run.rrd"
    out = tmp_path / "run"
    assert cli.main(["run", "dataset=dvmvs", f"dataset.root={hololens_dir}", "viewer=rerun", f"viewer.save={rrd}",
                     "max_frames=150", f"hydra.run.dir={out}"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    rows = rrd_rows(rrd)
    assert len([r for r in rows["/world/prediction"] if "Mesh3D:vertex_positions" in r]) == m["n_checkpoints"] >= 5
    pinholes = [e for e, rs in rows.items() if any("Pinhole:image_from_camera" in r for r in rs)]
    transforms = [e for e, rs in rows.items() if any("Transform3D:translation" in r for r in rs)]
    assert len(pinholes) == len(transforms) == m["n_keyframes"]
    assert len(rows["/metrics/fscore"]) == m["n_checkpoints"] - m["n_unscored_checkpoints"]
    assert rows["/world/ground_truth"] and rows["/world"]  # the world's up axis (y-up here) is logged


@pytest.mark.shared
@pytest.mark.slow
def test_bench_viewer_prints_a_table_then_one_json_line(hololens_dir, tmp_path, capsys):
    from livepose.core.commands import bench

    assert bench.main(["viewer", "reps=1", f"dataset.root={hololens_dir}", "max_frames=40", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any("viewer overhead: wall" in line for line in lines)
    result = json.loads(lines[-1])
    assert result["bench"] == "viewer" and result["same_fscore"] is True
    for key in ("wall_s_none", "wall_s_rerun", "cpu_s_none", "cpu_s_rerun", "viewer_hooks_s", "rrd_mb"):
        assert result[key] > 0, key
    assert (tmp_path / "run_0.rrd").is_file() and (tmp_path / "none_0" / "metrics.json").is_file()


def test_an_overwrite_replaces_the_old_runs_mesh_sequence(tmp_path):
    out = tmp_path / "run"
    run_online(_cfg("save_meshes=checkpoints", "dataset.n_frames=24"), out)
    old = sorted(p.name for p in (out / "checkpoint_meshes").iterdir())
    (out / "checkpoint_meshes" / "mesh_0099.ply").write_text("a stale file of the old run\n")
    m = run_online(_cfg("save_meshes=checkpoints", "dataset.n_frames=12", "overwrite=true"), out)
    new = sorted(p.name for p in (out / "checkpoint_meshes").iterdir())
    assert len(new) == 2 * m["n_checkpoints"] + 1 < len(old) and "mesh_0099.ply" not in new
    assert not (out / ".livepose-staging").exists()
    run_online(_cfg("dataset.n_frames=12", "filter.bundle_size=3", "overwrite=true"), out)  # no sequence this time
    assert not (out / "checkpoint_meshes").exists()


def test_the_mesh_is_extracted_once_per_checkpoint_for_the_evaluator_and_the_viewer(tmp_path, monkeypatch):
    from livepose.plugins.rgbd.method import RGBDReconstruction

    calls = []
    original = RGBDReconstruction.extract_mesh
    monkeypatch.setattr(RGBDReconstruction, "extract_mesh", lambda self: calls.append(1) or original(self))
    m = run_online(_cfg("viewer=rerun", f"viewer.save={tmp_path / 'r.rrd'}", "save_meshes=checkpoints",
                        "dataset.n_frames=24"), tmp_path / "run")
    # the evaluator, the viewer and checkpoint_meshes/ share one extraction per checkpoint; the final export
    # reuses the last one (no step changed the reconstruction after it)
    assert len(calls) == m["n_checkpoints"] >= 2


def test_a_resumed_run_records_from_the_resume_point_and_goes_on_counting_checkpoints(tmp_path):
    out = tmp_path / "run"

    def kill(t, events):
        if t == 25:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_online(_cfg("checkpoint_every=10"), out, on_step=kill)
    rrd = tmp_path / "resumed.rrd"
    m = run_online(_cfg("checkpoint_every=10", f"resume={out}", "viewer=rerun", f"viewer.save={rrd}"), out)
    checkpoints = list(csv.DictReader((out / "checkpoints.csv").open()))
    later = [k for k, c in enumerate(checkpoints) if int(c["t"]) >= 20]  # the checkpoint was saved after t=19
    rows = rrd_rows(rrd)
    meshes = [r for r in rows["/world/prediction"] if "Mesh3D:vertex_positions" in r]
    assert later and [int(r["checkpoint"]) for r in meshes] == later and len(checkpoints) == m["n_checkpoints"]
    # the keyframes the resumed session holds are shown from the start
    assert sum(any("Pinhole:image_from_camera" in r for r in rs) for rs in rows.values()) == m["n_keyframes"]
