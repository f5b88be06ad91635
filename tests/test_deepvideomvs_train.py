"""``livepose train method=deepvideomvs`` end to end (tiny) and the shipped default weights."""

from __future__ import annotations

import json

import pytest

from livepose.core.config import compose


def test_registered_with_training_and_default_weights_build():
    from livepose.core.plugins import get_method

    spec = get_method("deepvideomvs")
    assert spec.train is not None and spec.deintegration == "exact" and not spec.needs_depth
    cfg = compose("run", ["method=deepvideomvs"]).method
    parts = spec.build(cfg)
    assert parts.info["integration"] == "linear (TSDF)"
    assert parts.info["weights"].endswith("fusionnet_synthetic.pt")
    assert parts.info["image_size"] == [128, 160]
    rec = parts.new_reconstruction()
    assert rec.memory_bytes() >= 0 and len(rec.extract_mesh().vertices) == 0


@pytest.mark.slow
def test_livepose_train_tiny_run_resumes_and_exports(tmp_path):
    from livepose.core.commands import train as train_cmd
    from livepose.plugins.deepvideomvs.weights import load_checkpoint

    scene = "{name:synthetic,seed:%d,n_frames:40,height:64,width:64}"
    args = [
        "method=deepvideomvs",
        "method.train.model={mnasnet_alpha:0.25,fpn_channels:4,hyper_channels:2,n_planes:8}",
        "method.train.image_size=[64,64]",
        "method.train.sequence_length=3",
        f"data.train_scenes=[{scene % 1}]",
        f"data.val_scenes=[{scene % 2}]",
        "data.val_max_frames=12",
        "optim.progress=false",
        f"out_dir={tmp_path / 'run'}",
        f"export={tmp_path / 'w.pt'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    assert train_cmd.main(args + ["optim.steps=2"]) == 0
    metrics = json.loads((tmp_path / "run" / "depth_metrics.json").read_text())
    (scene_metrics,) = metrics.values()
    assert set(scene_metrics) == {"fusionnet", "plane_sweep"}
    assert scene_metrics["fusionnet"]["frames"] >= 1
    net, meta = load_checkpoint(tmp_path / "w.pt")
    assert meta["steps"] == 2 and meta["image_size"] == [64, 64] and net.widths.hyper_channels == 2
    assert train_cmd.main(args + ["optim.steps=3"]) == 0  # resumes at step 2
    history = [json.loads(s) for s in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert [r["step"] for r in history if "loss" in r][-1] == 3
    assert load_checkpoint(tmp_path / "w.pt")[1]["steps"] == 3
