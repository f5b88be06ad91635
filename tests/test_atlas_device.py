"""Atlas's device path (``method.device``, ``livepose train device=cuda``), tested on the CPU.

No GPU here, so the device-agnostic code is checked two ways: the contract (spec, config,
clear errors naming the key, a CPU-only saved state) and an audit that runs the method and
the training's back-projection with the networks on torch's ``meta`` device: a tensor that
reaches a network without being moved to the network's device meets meta weights and fails.
The integer feature sums, the TSDF blocks and the GT grids stay on the CPU by design.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from livepose.core.errors import ConfigError
from livepose.core.interfaces import Bundle
from livepose.plugins.atlas.model import AtlasConfig, AtlasNet

TINY_MODEL = {
    "backbone_width": 4, "backbone_layers": [1, 1, 1, 1], "fpn_channels": 8, "channels": [4, 8, 8, 8],
    "layers_down": [1, 1, 1, 1], "layers_up": [1, 1, 1], "image_size": [64, 64], "voxel_size": 0.16, "max_depth": 3.0,
}
TINY_TRAIN = [
    "method.model={" + ",".join(f"{k}:{v}" for k, v in TINY_MODEL.items()).replace(" ", "") + "}",
    "method.train.frames_per_sample=3", "method.train.window=6", "method.train.crop=[16,16,16]",
    "method.train.val_samples=1", "method.train.color_augmentation=true", "data.max_frames=6",
    "data.train_scenes=[{name:synthetic,seed:11,n_frames:12,height:48,width:64}]", "data.val_scenes=[]",
]
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without a GPU")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _method_node(overrides: list[str], kind: str = "run"):
    from livepose.core.config import compose
    from livepose.core.method_config import method_config
    from livepose.core.plugins import get_method

    return method_config(get_method("atlas"), compose(kind, ["method=atlas", *overrides]).method)


def _bundles(n_frames: int = 24):
    from livepose.core.datasets.synthetic import SyntheticDataset

    ds = SyntheticDataset(n_frames=n_frames)
    frames = [ds.frame(i) for i in range(0, n_frames, 4)]
    poses = ds.gt_poses[[f.index for f in frames]]
    half = len(frames) // 2
    return Bundle(0, frames[:half], poses[:half]), Bundle(1, frames[half:], poses[half:])


def _tensors(value):
    from livepose.core.device import nested_leaves

    return (v for v in nested_leaves(value) if isinstance(v, torch.Tensor))


def test_method_device_follows_the_run_and_an_explicit_cpu_builds_there():
    from livepose.plugins.atlas.method import build

    assert _method_node([]).device == "cpu"  # ${device}: run.yaml's cpu
    assert _method_node(["device=cpu"], "train").device == "cpu"
    parts = build(_method_node(["method.device=cpu"]))
    assert parts.info["device"] == "cpu"
    rec = parts.new_reconstruction()
    assert rec.device == torch.device("cpu") and {p.device.type for p in rec.net.parameters()} == {"cpu"}


@NO_CUDA
@pytest.mark.parametrize("override", ["device=cuda", "method.device=cuda", "method.device=cuda:1"])
def test_cuda_without_a_gpu_is_a_clear_error_naming_method_device_before_the_weights_load(override):
    from livepose.plugins.atlas.method import build

    # a weights path that does not exist: the device is refused first
    cfg = _method_node([override, "method.weights=/nonexistent/atlas.pt"])
    with pytest.raises(ConfigError, match=r"^method\.device=cuda(:1)?: torch sees no CUDA GPU on this machine .*use method\.device=cpu"):
        build(cfg)
    with pytest.raises(ConfigError, match=r"^method\.device: expected cpu, cuda or cuda:N, got 'gpu'"):
        build(_method_node(["method.device=gpu"]))


def test_the_saved_state_holds_cpu_tensors_and_numpy_only():
    """The contract a GPU run relies on: a session saved on a GPU loads on a CPU (trivially CPU here)."""
    from livepose.plugins.atlas.reconstruction import AtlasDeintegrator, AtlasIntegrator, AtlasReconstruction

    torch.manual_seed(0)
    rec = AtlasReconstruction(AtlasNet(AtlasConfig.from_mapping(TINY_MODEL)).eval())
    first, second = _bundles()
    AtlasIntegrator().integrate(rec, first)
    AtlasIntegrator().integrate(rec, second)
    AtlasDeintegrator().deintegrate(rec, second)
    state = rec.state_dict()
    found = list(_tensors(state))
    assert len(found) >= 4 and all(t.device.type == "cpu" for t in found)
    assert state["feature_cache"] and all(t.dtype == torch.int64 for t in state["feature_cache"].values())
    assert state["tsdf_blocks"] and all(isinstance(v, np.ndarray) for v in state["tsdf_blocks"].values())


class _MetaNet(nn.Module):
    """The tiny AtlasNet with its weights on ``meta``: each call runs the real network there (so a CPU
    input fails against meta weights) and hands back a CPU tensor of the output's shape, as the
    device-to-CPU copy would."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = AtlasNet(AtlasConfig.from_mapping(TINY_MODEL)).eval().to("meta")
        self.cfg = self.inner.cfg
        self.calls: list[str] = []
        self.rng = torch.Generator().manual_seed(0)

    def features2d(self, images: torch.Tensor) -> torch.Tensor:
        out = self.inner.features2d(images)
        self.calls.append(f"2d:{images.device.type}")
        # the same map for every image, so that store=images recomputes what was added, bit for bit
        return torch.linspace(-1.0, 1.0, out.numel()).reshape(out.shape)

    def forward3d(self, volume: torch.Tensor) -> list[torch.Tensor]:
        outs = self.inner.forward3d(volume)
        self.calls.append(f"3d:{volume.device.type}")
        return [torch.rand(o.shape, generator=self.rng) * 2 - 1 for o in outs]


@pytest.mark.parametrize("store,reprediction", [("features", "local"), ("images", "full")])
def test_the_networks_get_their_inputs_on_their_own_device(store, reprediction):
    from livepose.plugins.atlas.reconstruction import AtlasDeintegrator, AtlasIntegrator, AtlasReconstruction

    net = _MetaNet()
    rec = AtlasReconstruction(net, store=store, reprediction=reprediction)
    assert rec.device == torch.device("meta")
    first, second = _bundles()
    AtlasIntegrator().integrate(rec, first)
    AtlasIntegrator().integrate(rec, second)
    AtlasDeintegrator().deintegrate(rec, second)
    rec.extract_mesh()
    rec.predict_full()
    assert "2d:meta" in net.calls and "3d:meta" in net.calls and all(c.endswith(":meta") for c in net.calls)
    assert all(t.device.type == "cpu" for t in _tensors(rec.state_dict()))


def test_the_training_back_projection_and_colour_jitter_run_on_the_networks_device():
    from livepose.plugins.atlas.reconstruction import feature_intrinsics
    from livepose.plugins.atlas.train import backproject_dense, jitter_colors

    net = AtlasNet(AtlasConfig.from_mapping(TINY_MODEL)).to("meta")
    images = torch.zeros((2, 3, 64, 64), device="meta")
    rng = np.random.default_rng(0)
    color = (rng.uniform(0.75, 1.25, (2, 3)), rng.uniform(-0.08, 0.08, (2, 1)), rng.uniform(0.8, 1.25, (2, 1)))
    images = jitter_colors(images, color)
    k = feature_intrinsics(np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]]))
    poses = np.repeat(np.eye(4)[None], 2, 0)
    mean, counts = backproject_dense(net, images, k, poses, np.array([-8, -8, 0]), (16, 16, 16))
    assert images.device.type == mean.device.type == counts.device.type == "meta"
    assert mean.dtype == torch.float32 and mean.shape == (4, 16, 16, 16)


def test_mixed_precision_training_runs_with_float32_feature_sums(tmp_path):
    """optim.amp=bf16 (CPU autocast; fp16 is the same path on CUDA, the original's apex O1): the 2D net's
    low-precision features are summed in float32, and a whole training step gives a finite loss."""
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method
    from livepose.plugins.atlas.reconstruction import feature_intrinsics
    from livepose.plugins.atlas.train import backproject_dense

    class FixedFeatures(nn.Module):
        def __init__(self, feats: torch.Tensor) -> None:
            super().__init__()
            self.cfg, self.feats = AtlasConfig.from_mapping(TINY_MODEL), feats

        def features2d(self, images: torch.Tensor) -> torch.Tensor:
            return self.feats

    torch.manual_seed(0)
    net = AtlasNet(AtlasConfig.from_mapping(TINY_MODEL))
    images = torch.rand((2, 3, 64, 64)) * 255
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = net.features2d(images)
    assert low.dtype == torch.bfloat16
    k = feature_intrinsics(np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]]))
    args = (images, k, np.repeat(np.eye(4)[None], 2, 0), np.array([-8, -8, 0]), (16, 16, 16))
    mean, counts = backproject_dense(FixedFeatures(low), *args)
    reference, _ = backproject_dense(FixedFeatures(low.float()), *args)  # the same values, summed in float32
    assert counts.max() == 2 and mean.abs().sum() > 0
    assert mean.dtype == torch.float32 and torch.equal(mean, reference)

    cfg = compose("train", ["method=atlas", *TINY_TRAIN, "optim.amp=bf16", "optim.steps=1", "optim.progress=false",
                            "optim.checkpoint_every=0", f"out_dir={tmp_path / 'amp'}"])
    result = train_method(get_method("atlas"), cfg)
    assert result["steps"] == 1 and np.isfinite(result["final_loss"])
