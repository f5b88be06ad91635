"""Core-owned training: TrainRecipe run by run_recipe, device-agnostic batches, mixed precision, the weights file."""

from __future__ import annotations

import json
import types
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError, PluginError
from livepose.core.training import TrainRecipe, fit, load_final_weights, run_recipe
from livepose.core.validation import setting

TRUE_W = torch.tensor([[2.0, -1.0, 0.5]])


class LinearRecipe(TrainRecipe):
    """A linear regression with a BatchNorm in front: seeded init, batches from rng, validation, a meta."""

    export_dtype = "float16"
    bn_recalibration_batches = 3

    def setup(self, ctx):
        self.ctx = ctx
        self.recalibrated = 0
        return torch.nn.Sequential(torch.nn.BatchNorm1d(3, affine=False), torch.nn.Linear(3, 1, bias=False))

    def batches(self, split, rng):
        while True:
            x = torch.as_tensor(rng.normal(size=(8, 3)), dtype=torch.float32)
            yield {"x": x, "y": [x @ TRUE_W.T]}

    def loss(self, model, batch):
        return torch.mean((model(batch["x"]) - batch["y"][0]) ** 2)

    def validate(self, model):
        return {"weight_norm": float(model[1].weight.norm())}

    def meta(self):
        return {"width": 3}

    def finish(self, model, out_dir):
        (out_dir / "extra.json").write_text("{}")
        return {"finished": True}


def _cfg(tmp_path, **over):
    from omegaconf import OmegaConf

    base = {"seed": 5, "device": "cpu", "out_dir": str(tmp_path / "run"), "resume": True, "export": None,
            "optim": {"steps": 6, "lr": 0.05, "progress": False, "checkpoint_every": 0, "log_every": 1,
                      "bn_recalibration_batches": None},
            "data": {"train_scenes": []}}
    for key, value in over.items():
        node = base
        parts = key.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = value
    return OmegaConf.create(base)


def test_run_recipe_owns_folder_seed_recalibration_export_and_weights_format(tmp_path):
    recipe = LinearRecipe()
    result = run_recipe(recipe, _cfg(tmp_path, export=str(tmp_path / "shipped.pt")), {"k": 1}, "toy")
    assert result["steps"] == 6 and np.isfinite(result["final_loss"]) and result["finished"] is True
    assert result["weight_norm"] > 0 and result["resumed_from"] == 0
    assert recipe.ctx.out_dir == tmp_path / "run" and recipe.ctx.seed == 5 and recipe.ctx.method == {"k": 1}
    history = [json.loads(s) for s in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert {"step": 6, "bn_recalibration_batches": 3} in history  # the recipe's default (optim key null)
    final = load_final_weights(tmp_path / "run" / "final.pt")
    assert final["meta"]["method"] == "toy" and final["meta"]["width"] == 3 and final["meta"]["steps"] == 6
    shipped = torch.load(tmp_path / "shipped.pt", weights_only=True)
    assert all(v.dtype == torch.float16 for v in shipped["state_dict"].values() if v.is_floating_point())
    assert shipped["meta"]["finished"] is True
    back = load_final_weights(tmp_path / "shipped.pt")  # cast back to float32
    assert back["state_dict"]["1.weight"].dtype == torch.float32
    assert torch.allclose(back["state_dict"]["1.weight"], final["state_dict"]["1.weight"], atol=1e-2)
    assert (tmp_path / "run" / "extra.json").is_file()


def test_the_seed_is_applied_before_the_network_is_built(tmp_path):
    """Two trainings with the same seed give the same weights bit for bit; another seed does not."""
    a = run_recipe(LinearRecipe(), _cfg(tmp_path / "a"), None, "toy")
    b = run_recipe(LinearRecipe(), _cfg(tmp_path / "b"), None, "toy")
    c = run_recipe(LinearRecipe(), _cfg(tmp_path / "c", seed=6), None, "toy")
    wa, wb, wc = (load_final_weights(r["weights"])["state_dict"]["1.weight"] for r in (a, b, c))
    assert torch.equal(wa, wb) and not torch.equal(wa, wc)


def test_a_second_run_resumes_and_optim_zero_turns_recalibration_off(tmp_path):
    run_recipe(LinearRecipe(), _cfg(tmp_path, **{"optim.bn_recalibration_batches": 0}), None, "toy")
    again = run_recipe(LinearRecipe(), _cfg(tmp_path, **{"optim.steps": 8, "optim.bn_recalibration_batches": 0}), None, "toy")
    assert again["resumed_from"] == 6 and again["steps"] == 8
    history = (tmp_path / "run" / "history.jsonl").read_text()
    assert "bn_recalibration_batches" not in history


def test_cuda_is_refused_for_a_recipe_that_runs_on_the_cpu_only(tmp_path, monkeypatch):
    import livepose.core.device as device

    with pytest.raises(ConfigError, match="device"):
        run_recipe(LinearRecipe(), _cfg(tmp_path, device="gpu"), None, "toy")
    monkeypatch.setattr(device, "resolve_device", lambda value, key="device": torch.device("cuda"))
    with pytest.raises(ConfigError, match="method toy's training recipe runs on cpu only"):
        run_recipe(LinearRecipe(), _cfg(tmp_path, device="cuda"), None, "toy")
    assert not (tmp_path / "run").exists()


def test_to_device_moves_nested_tensors_and_copies_nothing_on_the_cpu():
    from collections import namedtuple

    from livepose.core.device import to_device

    Pair = namedtuple("Pair", "a b")
    x = torch.ones(2)
    batch = {"x": x, "list": [x, 3, "s"], "pair": Pair(x, None), "tuple": (x,)}
    moved = to_device(batch, "cpu")
    assert moved["x"] is x and moved["list"][0] is x and moved["list"][1:] == [3, "s"]
    assert isinstance(moved["pair"], Pair) and moved["pair"].a is x and moved["tuple"][0] is x


def test_mixed_precision_on_the_cpu_trains_float32_weights(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1, bias=False)

    def batches(split, rng):
        while True:
            x = torch.as_tensor(rng.normal(size=(8, 3)), dtype=torch.float32)
            yield x, x @ TRUE_W.T

    def loss(m, batch):
        out = m(batch[0])
        assert out.dtype == torch.bfloat16  # autocast is on
        return torch.mean((out.float() - batch[1]) ** 2)

    res = fit(model, batches, loss, {"steps": 60, "lr": 0.05, "progress": False, "amp": "bf16"}, tmp_path)
    assert res.final_loss < 0.05 and model.weight.dtype == torch.float32
    with pytest.raises(ConfigError, match="optim.amp"):
        fit(model, batches, loss, {"steps": 1, "amp": "half"}, tmp_path / "x")


def test_load_final_weights_refuses_what_is_not_a_weights_file(tmp_path):
    with pytest.raises(DataFormatError, match="not found"):
        load_final_weights(tmp_path / "missing.pt")
    torch.save({"state_dict": {"w": [1, 2]}, "meta": {}}, tmp_path / "lists.pt")
    with pytest.raises(DataFormatError, match="not tensors"):
        load_final_weights(tmp_path / "lists.pt")
    torch.save({"state_dict": {"w": torch.ones(1)}, "meta": [1]}, tmp_path / "meta.pt")
    with pytest.raises(DataFormatError, match="'meta' must be a mapping"):
        load_final_weights(tmp_path / "meta.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"state_dict": {"w": torch.ones(1)}, "meta": {"x": Evil()}}, tmp_path / "evil.pt")
    with pytest.raises(DataFormatError, match="not a readable livepose weights file"):
        load_final_weights(tmp_path / "evil.pt")


# ----------------------------------------------------------------------------- through livepose train


@dataclass
class ToyTrain:
    """The toy method's training settings."""

    width: int = setting(3, "input width", ge=1)


@dataclass
class ToyConfig:
    """A toy learned method."""

    scale: float = setting(1.0, "a scale", gt=0)
    train: ToyTrain = field(default_factory=ToyTrain)


class ToyRecipe(LinearRecipe):
    export_dtype = "float32"

    def setup(self, ctx):
        assert isinstance(ctx.method, ToyConfig) and ctx.method.train.width == 3
        return super().setup(ctx)


def test_livepose_train_runs_a_typed_methods_recipe_and_checks_its_keys(tmp_path, capsys, monkeypatch):
    from livepose import hookimpl
    from livepose.core.commands import train as train_cmd
    from livepose.core.interfaces import MethodSpec
    from livepose.core.plugins import register_plugin

    mod = types.ModuleType("toy_recipe_plugin")
    mod.register_methods = hookimpl(lambda: [
        MethodSpec("toyrecipe", "toy", build=lambda c: None, config=ToyConfig, recipe=ToyRecipe),
        MethodSpec("badrecipe", "toy", build=lambda c: None, config=ToyConfig, recipe=lambda: object()),
    ])
    register_plugin(mod, name="toy_recipe_plugin")
    monkeypatch.chdir(tmp_path)
    args = ["method=toyrecipe", "optim.steps=3", "optim.progress=false", f"hydra.run.dir={tmp_path / 'hydra'}"]
    assert train_cmd.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 3 and out["weights"] == str(tmp_path / "hydra" / "final.pt")  # Hydra's run folder
    with pytest.raises(ConfigError, match="method.train.width"):
        train_cmd.main(args + ["method.train.width=0"])
    with pytest.raises(PluginError, match="does not subclass livepose.core.training.TrainRecipe"):
        train_cmd.main(["method=badrecipe", f"hydra.run.dir={tmp_path / 'bad'}"])


# ----------------------------------------------------------------------------- scenes at scale


def test_a_split_file_adds_its_scenes_to_the_training_scenes(tmp_path):
    from omegaconf import OmegaConf

    from livepose.core.training.data import expand_splits, split_scenes

    for name in ("scene0000_00", "scene0001_00"):
        (tmp_path / "scans" / name).mkdir(parents=True)
    (tmp_path / "train.txt").write_text("# ScanNet train\nscene0000_00\n\nscene0001_00\n")
    node = {"file": str(tmp_path / "train.txt"), "root": str(tmp_path / "scans"), "dataset": {"name": "scannet", "height": 240}}
    scenes = split_scenes(node, "data.train_split")
    assert scenes == [{"name": "scannet", "height": 240, "root": str(tmp_path / "scans" / n), "scene": n}
                      for n in ("scene0000_00", "scene0001_00")]
    cfg = OmegaConf.create({"data": {"train_scenes": [{"name": "synthetic", "seed": 1}], "train_split": node,
                                     "val_scenes": [], "val_split": None}})
    out = expand_splits(cfg)
    assert [s["name"] for s in out.data.train_scenes] == ["synthetic", "scannet", "scannet"] and out.data.val_scenes == []
    assert expand_splits(OmegaConf.create({"data": {"train_scenes": []}})).data.train_scenes == []
    with pytest.raises(ConfigError, match="data.train_split: unknown key"):
        split_scenes({**node, "folder": "x"}, "data.train_split")
    with pytest.raises(ConfigError, match="needs file"):
        split_scenes({"file": str(tmp_path / "train.txt")}, "data.train_split")
    (tmp_path / "more.txt").write_text("scene0000_00\nscene0009_00\n")
    with pytest.raises(ConfigError, match="1 of 2 scenes are not folders under"):
        split_scenes({**node, "file": str(tmp_path / "more.txt")}, "data.train_split")
    (tmp_path / "bad.txt").write_text("scene0000_00\n../../etc\n")
    with pytest.raises(DataFormatError, match=r"bad.txt:2"):
        split_scenes({**node, "file": str(tmp_path / "bad.txt")}, "data.train_split")


def test_the_frame_budget_drops_old_frames_and_decodes_them_again_alike():
    from livepose.core.datasets import open_dataset
    from livepose.core.training.data import SceneCache, frame_budget

    ds = open_dataset({"name": "synthetic", "seed": 3, "n_frames": 12, "height": 32, "width": 40})
    keep_all = SceneCache(ds, (16, 20))
    first = [keep_all.frame(i) for i in keep_all.valid_indices[:6]]
    one_frame = first[0].image.nbytes + first[0].depth.nbytes
    with frame_budget(2.5 * one_frame / 2**20) as budget:
        bounded = SceneCache(ds, (16, 20))
        again = [bounded.frame(i) for i in bounded.valid_indices[:6]]
        assert len(bounded._cache) == 2 and budget.bytes <= 2.5 * one_frame
        redo = bounded.frame(bounded.valid_indices[0])  # dropped, decoded again
    assert len(keep_all._cache) == 6
    for a, b in zip(first, again):
        assert np.array_equal(a.image, b.image) and np.array_equal(a.depth, b.depth)
    assert np.array_equal(redo.depth, first[0].depth)
    with pytest.raises(ConfigError, match="data.cache_mb"):
        with frame_budget(0):
            pass


def test_a_method_that_says_it_runs_on_cuda_must_take_a_device_setting():
    from livepose.core.interfaces import MethodSpec

    @dataclass
    class WithDevice:
        device: str = setting("cpu", "torch device of the network")

    MethodSpec("gpuok", "x", build=lambda c: None, config=WithDevice, devices=("cpu", "cuda"))
    with pytest.raises(ValueError, match="has no 'device' field"):
        MethodSpec("gpubad", "x", build=lambda c: None, config=ToyConfig, devices=("cpu", "cuda"))
    with pytest.raises(ValueError, match="devices must name"):
        MethodSpec("tpu", "x", build=lambda c: None, devices=("tpu",))


def test_nested_settings_nodes_are_described_key_by_key_and_take_a_dataclass_default():
    from livepose.core.validation import describe_fields

    @dataclass
    class Outer:
        """Outer."""

        scale: float = setting(1.0, "a scale", gt=0)
        train: ToyTrain = setting(ToyTrain, "training settings")

    a, b = Outer(), Outer()
    assert a.train == ToyTrain() and a.train is not b.train  # a fresh node per instance
    text = describe_fields(Outer)
    assert text.splitlines() == ["scale (1.0): a scale", "train: training settings", "train.width (3): input width"]


def test_a_device_field_follows_the_runs_device_in_the_config_node():
    from omegaconf import OmegaConf

    from livepose.core.interfaces import MethodSpec
    from livepose.core.method_config import config_node_class

    @dataclass
    class WithDevice:
        device: str = setting("cpu", "torch device of the network")

    spec = MethodSpec("gpunode", "x", build=lambda c: None, config=WithDevice, devices=("cpu", "cuda"))
    node = OmegaConf.structured(config_node_class(spec))
    root = OmegaConf.create({"device": "cuda:1", "method": node})
    assert root.method.device == "cuda:1" and WithDevice().device == "cpu"
    root.method.device = "cpu"
    assert root.method.device == "cpu"


def test_an_unregistered_plugins_config_nodes_leave_the_config_store():
    from hydra.core.config_store import ConfigStore

    from livepose import hookimpl
    from livepose.core.config import compose
    from livepose.core.interfaces import MethodSpec
    from livepose.core.plugins import register_plugin, reset_plugin_manager

    mod = types.ModuleType("toy_gone_plugin")
    mod.register_methods = hookimpl(lambda: [MethodSpec("toygone", "toy", build=lambda c: None, config=ToyConfig)])
    register_plugin(mod, name="toy_gone_plugin")
    assert compose("run", ["method=toygone"]).method.scale == 1.0
    reset_plugin_manager()
    with pytest.raises(ConfigError, match="toygone"):
        compose("run", ["method=toygone"])
    assert "toygone.yaml" not in ConfigStore.instance().repo["method"]
