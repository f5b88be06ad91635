"""Atlas end to end: the registered method with its shipped weights on a synthetic room, its
typed config (AtlasMethodConfig) and its training recipe on the core's runner (tiny widths)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError
from livepose.core.interfaces import Bundle
from livepose.plugins.atlas.method import DEFAULT_WEIGHTS, load_network

TINY_MODEL = {
    "backbone_width": 4, "backbone_layers": [1, 1, 1, 1], "fpn_channels": 8, "channels": [4, 8, 8, 8],
    "layers_down": [1, 1, 1, 1], "layers_up": [1, 1, 1], "image_size": [64, 64], "voxel_size": 0.16, "max_depth": 3.0,
}


@pytest.mark.slow
def test_registered_atlas_reconstructs_and_deintegrates_exactly():
    from livepose.core.config import compose
    from livepose.core.datasets.synthetic import SyntheticDataset
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method

    spec = get_method("atlas")
    assert spec.deintegration == "exact" and spec.recipe is not None and not spec.needs_depth
    parts = build_method(spec, compose("run", ["method=atlas"]).method)
    assert parts.info["integration"] == "linear (features)"
    assert parts.info["weights"] == str(DEFAULT_WEIGHTS)
    ds = SyntheticDataset(n_frames=36)
    frames = [ds.frame(i) for i in range(0, 36, 6)]
    poses = ds.gt_poses
    first = Bundle(0, frames[:3], poses[[f.index for f in frames[:3]]])
    second = Bundle(1, frames[3:], poses[[f.index for f in frames[3:]]])
    rec = parts.new_reconstruction()
    parts.integrator.integrate(rec, first)
    snapshot = rec.volume.state_dict()
    parts.integrator.integrate(rec, second)
    mesh = rec.extract_mesh()
    assert len(mesh.faces) > 100
    # the mesh lies inside the room (world metres), not at the grid origin
    lo, hi = ds.gt_mesh().bounds
    assert np.all(mesh.vertices.mean(axis=0) > lo) and np.all(mesh.vertices.mean(axis=0) < hi)
    stale = Bundle(1, second.frames, second.poses)
    corrected = second.poses.copy()
    corrected[:, :3, 3] += 0.05
    parts.deintegrator.deintegrate(rec, stale)
    parts.integrator.integrate(rec, Bundle(1, second.frames, corrected))
    parts.deintegrator.deintegrate(rec, Bundle(1, second.frames, corrected))
    after = rec.volume.state_dict()
    for key in ("keys", "sums", "counts"):
        assert torch.equal(snapshot[key], after[key]), key


@pytest.mark.slow
def test_shipped_weights_give_the_figure_measured_before_the_typed_config(tmp_path):
    """The shipped checkpoint scores what it scored before the config and training moved to the core.

    0.280018337250878 is the F-score this exact run gave on main before the port (ef81c96^,
    /work/wt/ref; docs/atlas.md "Typed config and core-owned training"), and after it bit for bit.
    """
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    cfg = compose("run", ["method=atlas", "method.threads=1", "max_frames=60", "eval.stride=4", "strategy=reintegrate",
                          "method.store=images", "method.reprediction=full", "method.margin_blocks=2", "method.max_depth=2.5",
                          "save_meshes=false"])
    metrics = run_online(cfg, tmp_path / "run")
    assert metrics["fscore"] == pytest.approx(0.280018337250878, abs=5e-4)


TINY_TRAIN = [
    "method.model={" + ",".join(f"{k}:{v}" for k, v in TINY_MODEL.items()).replace(" ", "") + "}",
    "method.train.frames_per_sample=3", "method.train.window=6", "method.train.crop=[16,16,16]",
    "method.train.val_samples=1", "method.train.color_augmentation=true", "data.max_frames=6",
    "data.train_scenes=[{name:synthetic,seed:11,n_frames:12,height:48,width:64}]", "data.val_scenes=[]",
]


def test_the_recipe_trains_resumes_and_its_weights_rebuild_the_method():
    from livepose.testing import check_recipe

    report = check_recipe("atlas", TINY_TRAIN, run_overrides=["method.threads=1"])
    assert any("resumes at step 2" in line for line in report.passed)


def test_two_trainings_with_one_seed_write_identical_weights(tmp_path):
    """The core seeds before AtlasRecipe.setup builds the network: one seed, one final.pt (and its export)."""
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method
    from livepose.core.training import load_final_weights

    spec = get_method("atlas")
    states = []
    for run in ("a", "b"):
        cfg = compose("train", ["method=atlas", *TINY_TRAIN, "optim.steps=1", "optim.progress=false", "optim.checkpoint_every=0",
                                "data.val_scenes=[{name:synthetic,seed:101,n_frames:8,height:48,width:64}]", "data.val_max_frames=4",
                                f"out_dir={tmp_path / run}", f"export={tmp_path / run}.pt"])
        result = train_method(spec, cfg)
        assert result["steps"] == 1 and np.isfinite(result["final_loss"]) and "prep_seconds" in result
        assert any(k.startswith("val_loss[") for k in result)
        states.append(load_final_weights(tmp_path / run / "final.pt"))
        exported = load_final_weights(tmp_path / f"{run}.pt", as_float32=False)
        assert all(v.dtype == states[-1]["state_dict"][k].dtype for k, v in exported["state_dict"].items())  # float32 export
    first, second = (s["state_dict"] for s in states)
    assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)
    meta = states[0]["meta"]
    assert meta["method"] == "atlas" and meta["model"]["voxel_size"] == pytest.approx(0.16) and meta["train"]["crop"] == [16, 16, 16]
    net, info = load_network(tmp_path / "a.pt")
    assert net.cfg.voxel_size == pytest.approx(0.16) and info["steps"] == 1
    with pytest.raises(ConfigError, match="does not exist"):
        load_network(tmp_path / "nope.pt")


@pytest.mark.parametrize("override,message", [
    ("+method.colour=1", r"method=atlas: unknown key colour; valid keys: block_size, context_blocks"),
    ("+method.train.cropp=1", r"method.train: unknown key cropp; valid keys: balance, color_augmentation, crop"),
    ("method.threads=0", r"method.threads: expected an integer >= 1, got 0"),
    ("method.margin_blocks=-1", r"method.margin_blocks: expected an integer >= 0"),
    ("method.train.window=0", r"method.train.window: expected an integer >= 1"),
    ("method.train.crop=[10,16,16]", r"method.train.crop: expected three positive multiples of 8, got \[10, 16, 16\]"),
    ("method.store=disk", r"method.store: expected features \| images, got 'disk'"),
    ("method.reprediction=some", r"method.reprediction: expected local \| full, got 'some'"),
    ("method.volume_bounds=[[0,0,0],[1,1]]", r"method.volume_bounds: expected \[\[x0, y0, z0\], \[x1, y1, z1\]\]"),
    ("method.model=3", r"method.model: expected a mapping of model.AtlasConfig fields or null, got 3"),
    ("method.model={chanels:[1]}", r"method.model: unknown field\(s\) \['chanels'\]"),
    ("method.model={voxel_size:0}", r"method.model.voxel_size: expected a positive size"),
])
def test_bad_settings_are_refused_naming_the_key_before_any_weights_load(override, message):
    from livepose.core.config import compose
    from livepose.core.method_config import method_config
    from livepose.core.plugins import get_method

    for config in ("run", "train"):
        node = compose(config, ["method=atlas", override]).method
        with pytest.raises(ConfigError, match=message):
            method_config(get_method("atlas"), node)
    with pytest.raises(ConfigError, match=message):
        get_method("atlas").build(node)  # the plugin's build checks a plain node the same way


@pytest.mark.parametrize("override,key", [
    ("method.colour=1", "method.colour"), ("method.train.cropp=1", "method.train.cropp"),
    ("method.block_size=abc", "method.block_size"), ("method.train.window=x", "method.train.window"),
    ("method.train.balance=maybe", "method.train.balance"), ("method.volume_bounds=3", "method.volume_bounds"),
])
def test_misspelt_keys_and_wrong_types_fail_while_composing(override, key):
    from livepose.core.config import compose

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        compose("train", ["method=atlas", override])


def test_the_typed_config_is_the_only_source_of_the_defaults():
    """No yaml; the defaults compose, the volume bounds accept integers, the training stays off the run's node types."""
    from dataclasses import fields

    from pathlib import Path

    import livepose.configs
    from livepose.core.config import compose
    from livepose.core.method_config import method_config
    from livepose.core.plugins import get_method
    from livepose.plugins.atlas.config import AtlasMethodConfig, AtlasTrainConfig

    assert not (Path(livepose.configs.__file__).parent / "method" / "atlas.yaml").exists()
    spec = get_method("atlas")
    assert spec.config is AtlasMethodConfig and spec.train is None
    cfg = method_config(spec, compose("run", ["method=atlas"]).method)
    assert cfg == AtlasMethodConfig() and cfg.train == AtlasTrainConfig() and cfg.train.crop == [40, 40, 32]
    assert all(f.metadata.get("doc") for cls in (AtlasMethodConfig, AtlasTrainConfig) for f in fields(cls))
    boxed = method_config(spec, compose("run", ["method=atlas", "method.volume_bounds=[[0,0,0],[5,6,2]]",
                                                "method.model={backbone_width:4}"]).method)
    assert boxed.volume_bounds == [[0, 0, 0], [5, 6, 2]] and boxed.model == {"backbone_width": 4}


def test_training_scaffolding_is_the_cores():
    """The plugin keeps no copy of what run_recipe owns (run folder, seeding, threads, export, weights reading)."""
    import inspect

    import livepose.plugins.atlas.method as method
    import livepose.plugins.atlas.train as train

    src = inspect.getsource(train) + inspect.getsource(method)
    for copy in ("training_out_dir", "outputs/train", "manual_seed", "set_num_threads(int(optim", "copyfile", "torch.load("):
        assert copy not in src, copy


def test_color_jitter_is_per_frame_bounded_and_off_without_parameters():
    import torch

    from livepose.plugins.atlas.train import jitter_colors

    images = torch.full((2, 3, 4, 5), 128.0)
    assert jitter_colors(images, None) is images
    gain = np.array([[1.2, 1.0, 0.8], [1.0, 1.0, 1.0]])
    out = jitter_colors(images, (gain, np.zeros((2, 1)), np.ones((2, 1))))
    assert out.shape == images.shape
    assert float(out[0, 0, 0, 0]) == pytest.approx(128 * 1.2) and float(out[0, 2, 0, 0]) == pytest.approx(128 * 0.8)
    assert torch.allclose(out[1], images[1])  # the second frame's parameters are the identity
    bright = jitter_colors(torch.full((1, 3, 2, 2), 250.0), (np.full((1, 3), 1.25), np.full((1, 1), 0.08), np.ones((1, 1))))
    assert float(bright.max()) == pytest.approx(255.0)  # clipped to the valid range


def test_the_docs_table_lists_every_field_with_its_default():
    """docs/atlas.md's configuration table is generated from the dataclasses; a new field or default must reach it."""
    import json
    from dataclasses import MISSING, fields
    from pathlib import Path

    from livepose.plugins.atlas.config import AtlasMethodConfig, AtlasTrainConfig

    text = (Path(__file__).resolve().parents[1] / "docs" / "atlas.md").read_text()
    rows = dict(re.findall(r"^\| `(method\.[\w.]+)` \| `([^`]*)` \|", text, flags=re.M))
    expected = {}
    for cls, prefix in ((AtlasMethodConfig, "method."), (AtlasTrainConfig, "method.train.")):
        for f in fields(cls):
            if f.name != "train":
                value = f.default if f.default is not MISSING else f.default_factory()
                expected[prefix + f.name] = "null" if value is None else (
                    json.dumps(value) if isinstance(value, (bool, list)) else str(value))
    assert rows == expected
