"""NeuralRecon's device path (``method.device``), tested on the CPU.

No GPU here, so the device-agnostic code is checked two ways: the contract (spec, config,
clear errors, a CPU-only saved state) and an audit that runs a whole fragment pass with
torch's default device set to ``meta``: a tensor the method creates without naming the
network's device is then a meta tensor, and mixing it with the network's CPU tensors
fails. A tensor made from numpy (``torch.from_numpy``) is always on the CPU and is not
caught that way; those are listed and moved by hand (docs/neuralrecon.md, "On a GPU").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError
from livepose.core.interfaces import Bundle, Frame
from livepose.plugins.neuralrecon.method import NeuralReconScene, build
from livepose.plugins.neuralrecon.model import NeuralRecon, NeuralReconConfig

from test_neuralrecon import K64, SMALL, _dense_model  # the same small network and camera as the plugin's tests
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without a GPU")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _bundle(bundle_id: int = 0, n: int = 3, seed: int = 0) -> Bundle:
    rng = np.random.default_rng(seed)
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:, 0, 3] = np.linspace(0, 0.3, n)
    frames = [Frame(i, rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), K64) for i in range(n)]
    return Bundle(bundle_id, frames, poses)


def _method_node(overrides: list[str], kind: str = "run"):
    from livepose.core.config import compose
    from livepose.core.method_config import method_config
    from livepose.core.plugins import get_method

    return method_config(get_method("neuralrecon"), compose(kind, ["method=neuralrecon", *overrides]).method)


def _occupied_model(seed: int = 1) -> NeuralRecon:
    """Small untrained weights whose occupancy heads keep every voxel, so every level and the TSDF map run."""
    return _dense_model(seed)


def test_method_device_follows_the_run_and_an_explicit_cpu_builds_there():
    assert _method_node([]).device == "cpu"  # ${device}: run.yaml's cpu
    assert _method_node(["device=cpu"], "train").device == "cpu"
    cfg = _method_node(["method.device=cpu", "method.untrained=true", *(f"method.model.{k}={v}" for k, v in SMALL.items())])
    parts = build(cfg)
    assert parts.info["device"] == "cpu"
    assert {p.device.type for p in parts.integrator.model.parameters()} == {"cpu"}
    scene = parts.new_reconstruction()
    parts.integrator.integrate(scene, _bundle())
    assert scene.state.hidden_feats[0].device.type == "cpu"


@NO_CUDA
@pytest.mark.parametrize("override, key", [(["device=cuda"], "method.device"), (["method.device=cuda:1"], "method.device")])
def test_cuda_without_a_gpu_is_a_clear_error_naming_the_key(override, key):
    cfg = _method_node([*override, "method.untrained=true"])
    with pytest.raises(ConfigError, match=rf"^{key}=cuda(:1)?: torch sees no CUDA GPU on this machine .*use {key}=cpu"):
        build(cfg)
    with pytest.raises(ConfigError, match=r"^method.device: expected cpu, cuda or cuda:N, got 'gpu'"):
        build(_method_node(["method.device=gpu"]))


def test_mixed_precision_training_is_refused_before_any_scene_is_prepared(tmp_path, monkeypatch):
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method
    from livepose.plugins.neuralrecon import train as nr_train

    def no_scene(*args, **kwargs):
        raise AssertionError("a scene was prepared")

    monkeypatch.setattr(nr_train, "_open", no_scene)
    for amp in ("bf16", "fp16"):
        with pytest.raises(ConfigError, match=rf"^optim.amp={amp}: method neuralrecon trains in float32 only"):
            train_method(get_method("neuralrecon"), compose("train", ["method=neuralrecon", f"optim.amp={amp}",
                                                                      f"out_dir={tmp_path / amp}"]))
    # YAML reads an unquoted `amp: off` as false: that is off, not refused as mixed precision
    with pytest.raises(AssertionError, match="a scene was prepared"):  # went on past the amp check
        train_method(get_method("neuralrecon"), compose("train", ["method=neuralrecon", "optim.amp=false",
                                                                  f"out_dir={tmp_path / 'off'}"]))


def test_the_saved_scene_state_holds_cpu_copies_only():
    """The contract a GPU run relies on: a session saved on the GPU loads on a CPU (trivially CPU here)."""
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": True})
    parts.integrator.model = parts.deintegrator.model = _occupied_model()
    scene = NeuralReconScene(parts.integrator.model)
    parts.integrator.integrate(scene, _bundle())
    state = scene.state_dict()

    from livepose.core.device import nested_leaves

    found = [v for v in nested_leaves(state) if isinstance(v, torch.Tensor)]
    assert len(found) > 10 and all(t.device.type == "cpu" for t in found)
    assert state["bundle_sites"] and state["tsdf_coords"].shape[0] > 0
    # copies, not views of the live state: the next pass must not change what was saved
    saved = state["tsdf_values"].clone()
    scene.state.tsdf_values.add_(1.0)
    assert torch.equal(state["tsdf_values"], saved)


def _every_path_off_the_default_device():
    """Integrate (keyed) twice, de-integrate one (G-, site release), save, load, mesh; then a training
    step with the live-GT loss, backward included. All under ``torch.device("meta")``."""
    model = _occupied_model()
    parts = build({"name": "neuralrecon", "untrained": True, "model": SMALL, "exact_site_removal": True})
    parts.integrator.model = parts.deintegrator.model = model
    with torch.device("meta"):
        scene = NeuralReconScene(model)
        parts.integrator.integrate(scene, _bundle(0))
        parts.integrator.integrate(scene, _bundle(1, seed=1))
        parts.deintegrator.deintegrate(scene, _bundle(0))
        other = NeuralReconScene(model)
        other.load_state_dict(scene.state_dict())
        parts.integrator.integrate(other, _bundle(2, seed=2))
        mesh = other.extract_mesh()
        model.train()
        images, ks = model.prepare_views([f.image for f in _bundle().frames], [K64] * 3)
        res = model.process_fragment(model.new_state(), images, ks, _bundle().poses,
                                     gt=lambda level, pts: np.where(pts[:, 2] < 0.5, -0.5, 1.0).astype(np.float32))
        res.loss.backward()
    assert sum(parts.deintegrator.deleted_sites) >= 0 and mesh.vertices.shape[1] == 3
    assert res.loss.device.type == "cpu" and other.state.tsdf_coords.device.type == "cpu"
    assert model.neucon_net.gru_fusion.fusion_nets[0].convz.net.weight.grad is not None


def test_every_tensor_the_plugin_and_the_core_sparse_convs_create_is_on_the_networks_device():
    """Run under torch's default device ``meta``: any tensor made without naming a device would break the pass."""
    _every_path_off_the_default_device()
