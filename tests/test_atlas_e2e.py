"""Atlas end to end: the registered method with its shipped weights on a synthetic room,
and a two-step training run through the shared harness (tiny widths)."""

from __future__ import annotations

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
    from livepose.core.plugins import get_method

    spec = get_method("atlas")
    assert spec.deintegration == "exact" and spec.train is not None and not spec.needs_depth
    cfg = compose("run", ["method=atlas"]).method
    parts = spec.build(cfg)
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
def test_training_two_steps_writes_loadable_weights(tmp_path):
    from livepose.core.config import compose
    from livepose.plugins.atlas.train import train

    model = "{" + ",".join(f"{k}:{v}" for k, v in TINY_MODEL.items()).replace(" ", "") + "}"
    cfg = compose("train", [
        "method=atlas", f"method.model={model}", "method.train.frames_per_sample=3", "method.train.window=6",
        "method.train.crop=[16,16,16]", "method.train.val_samples=1", "method.train.color_augmentation=true",
        "optim.steps=2", "optim.progress=false", "optim.checkpoint_every=0",
        "data.max_frames=8", "data.val_max_frames=4",
        "data.train_scenes=[{name:synthetic,seed:11,n_frames:16,height:48,width:64}]",
        "data.val_scenes=[{name:synthetic,seed:101,n_frames:8,height:48,width:64}]",
        f"out_dir={tmp_path / 'run'}", f"export={tmp_path / 'exported.pt'}",
    ])
    result = train(cfg)
    assert result["steps"] == 2 and np.isfinite(result["final_loss"])
    assert any(k.startswith("val_loss[") for k in result)
    net, info = load_network(tmp_path / "exported.pt")
    assert net.cfg.voxel_size == pytest.approx(0.16) and info["steps"] == 2
    with pytest.raises(ConfigError, match="method.train.crop"):
        train(compose("train", ["method=atlas", "method.train.crop=[10,16,16]"]))
    with pytest.raises(ConfigError, match="does not exist"):
        load_network(tmp_path / "nope.pt")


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
