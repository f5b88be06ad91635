"""Red-team review findings on the core-owned training (export targets, copies to the CPU, resume exactness)."""

from __future__ import annotations

import pytest
import torch

from livepose.core.errors import ConfigError
from livepose.core.training import load_final_weights, run_recipe
from tests.test_train_recipe import LinearRecipe, _cfg


@pytest.mark.parametrize("target", ["final.pt", "checkpoint.pt", "history.jsonl", "."])
def test_export_onto_the_run_folder_or_its_files_is_refused_before_training(tmp_path, target):
    """export=out_dir/final.pt would overwrite the float32 weights with the float16 copy; out_dir itself crashed late."""
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="export"):
        run_recipe(LinearRecipe(), _cfg(tmp_path, export=str(out / target)), None, "toy")
    assert not (out / "final.pt").exists()  # refused before any step


def test_export_into_an_existing_folder_is_refused_before_training(tmp_path):
    (tmp_path / "shipped").mkdir()
    with pytest.raises(ConfigError, match="export.*folder"):
        run_recipe(LinearRecipe(), _cfg(tmp_path, export=str(tmp_path / "shipped")), None, "toy")
    assert not (tmp_path / "run" / "final.pt").exists()


def test_export_keeps_final_pt_float32(tmp_path):
    run_recipe(LinearRecipe(), _cfg(tmp_path, export=str(tmp_path / "shipped.pt")), None, "toy")
    raw = torch.load(tmp_path / "run" / "final.pt", weights_only=True)
    assert raw["state_dict"]["1.weight"].dtype == torch.float32


def test_to_device_copies_to_the_cpu_synchronously(monkeypatch):
    """A non_blocking device-to-host copy lands in pinned memory asynchronously: torch.save could read it unfinished."""
    from livepose.core.device import to_device

    calls = []
    real_to = torch.Tensor.to

    def spy(self, *args, **kwargs):
        calls.append((args, kwargs))
        return torch.zeros(self.shape)

    monkeypatch.setattr(torch.Tensor, "to", spy)
    on_other_device = torch.empty(3, device="meta")  # stands in for a CUDA tensor on a CPU-only machine
    to_device({"w": on_other_device}, "cpu")
    monkeypatch.setattr(torch.Tensor, "to", real_to)
    assert calls and not calls[0][1].get("non_blocking", False)


class DropoutRecipe(LinearRecipe):
    """A network whose training forward draws torch randomness (dropout), so any extra draw shows in the weights."""

    clock = [0.0]

    def setup(self, ctx):
        super().setup(ctx)
        return torch.nn.Sequential(torch.nn.BatchNorm1d(3), torch.nn.Dropout(0.5), torch.nn.Linear(3, 1, bias=False))

    def loss(self, model, batch):
        DropoutRecipe.clock[0] += 60.0  # a minute a step on the fake clock
        return super().loss(model, batch)

    def validate(self, model):
        return {"weight_norm": float(model[2].weight.norm())}


def test_a_training_stopped_by_max_minutes_resumes_exactly(tmp_path, monkeypatch):
    """The early stop's BatchNorm recalibration must not move the RNG state the checkpoint carries to the resume."""
    import types

    import livepose.core.training.harness as harness

    monkeypatch.setattr(harness, "time", types.SimpleNamespace(monotonic=lambda: DropoutRecipe.clock[0]))
    DropoutRecipe.clock[0] = 0.0
    whole = run_recipe(DropoutRecipe(), _cfg(tmp_path / "whole"), None, "toy")
    DropoutRecipe.clock[0] = 0.0
    first = run_recipe(DropoutRecipe(), _cfg(tmp_path / "split", **{"optim.max_minutes": 2.5}), None, "toy")
    assert first["steps"] == 3
    DropoutRecipe.clock[0] = 0.0
    again = run_recipe(DropoutRecipe(), _cfg(tmp_path / "split"), None, "toy")
    assert again["resumed_from"] == 3 and again["steps"] == 6
    a, b = (load_final_weights(r["weights"])["state_dict"] for r in (whole, again))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("line", ["..", "."])
def test_a_split_line_naming_the_root_or_its_parent_is_refused(tmp_path, line):
    """'..' passed the name pattern, so root/.. (the folder above the scenes) became a training scene."""
    from livepose.core.errors import DataFormatError
    from livepose.core.training.data import split_scenes

    (tmp_path / "scans" / "scene0000_00").mkdir(parents=True)
    (tmp_path / "train.txt").write_text(f"scene0000_00\n{line}\n")
    with pytest.raises(DataFormatError, match=r"train.txt:2"):
        split_scenes({"file": str(tmp_path / "train.txt"), "root": str(tmp_path / "scans")}, "data.train_split")


def test_optim_amp_written_off_in_yaml_is_off_and_odd_loop_values_are_refused():
    """YAML reads ``amp: off`` as false; steps=1.5 was cut to 1, progress='false' was true, amp=null read 'None'."""
    from omegaconf import OmegaConf

    from livepose.core.training.harness import FitConfig

    assert FitConfig.from_mapping(OmegaConf.create("amp: off")).amp == "off"
    with pytest.raises(ConfigError, match=r"train\.optim\.amp: .*got None"):
        FitConfig.from_mapping({"amp": None})
    for key, value in (("steps", 1.5), ("steps", True), ("threads", 2.7), ("progress", "false"), ("progress", 1)):
        with pytest.raises(ConfigError, match=rf"train\.optim\.{key}"):
            FitConfig.from_mapping({key: value})
    assert FitConfig.from_mapping({"steps": 3.0, "lr": 1, "progress": False}).steps == 3


@pytest.mark.parametrize("value", [True, "100", float("inf"), float("nan"), -1, 0])
def test_data_cache_mb_takes_a_finite_positive_number_only(value):
    """true was a 1 MiB budget, '100' a TypeError, inf an OverflowError."""
    from livepose.core.training.data import frame_budget

    with pytest.raises(ConfigError, match="data.cache_mb"):
        with frame_budget(value):
            pass


@pytest.mark.parametrize("seed", [-1, 2**64])
def test_a_seed_numpy_or_torch_cannot_take_is_refused_naming_it(tmp_path, seed):
    """seed=-1 crashed with numpy's 'expected non-negative integer', 2**64 with torch's overflow, naming no key."""
    with pytest.raises(ConfigError, match="seed"):
        run_recipe(LinearRecipe(), _cfg(tmp_path, seed=seed), None, "toy")


def test_a_dataclass_instance_default_is_copied_deeply_for_each_settings_object():
    """dataclasses.replace copied the node shallowly: every outer instance shared the default's lists."""
    from dataclasses import dataclass, field

    from livepose.core.validation import setting

    @dataclass
    class Inner:
        scenes: list = field(default_factory=list)

    @dataclass
    class Outer:
        train: Inner = setting(Inner(scenes=[1]), "the training node")

    a, b = Outer(), Outer()
    a.train.scenes.append(2)
    assert b.train.scenes == [1] and Outer().train.scenes == [1]


def test_expand_splits_leaves_a_plain_dict_config_unchanged(tmp_path):
    """dict(cfg) was shallow: the caller's data node got the split's scenes, so a second call listed them twice."""
    from livepose.core.training.data import expand_splits

    (tmp_path / "scans" / "scene0000_00").mkdir(parents=True)
    (tmp_path / "train.txt").write_text("scene0000_00\n")
    cfg = {"data": {"train_scenes": [{"name": "synthetic"}],
                    "train_split": {"file": str(tmp_path / "train.txt"), "root": str(tmp_path / "scans")}}}
    first = expand_splits(cfg)
    assert cfg["data"]["train_scenes"] == [{"name": "synthetic"}]
    assert expand_splits(cfg) == first and len(first["data"]["train_scenes"]) == 2


class CrashingRecipe(LinearRecipe):
    """Fails at a chosen loss call: an interrupted training."""

    crash_at = [None]
    calls = [0]

    def loss(self, model, batch):
        CrashingRecipe.calls[0] += 1
        if CrashingRecipe.calls[0] == CrashingRecipe.crash_at[0]:
            raise KeyboardInterrupt
        return super().loss(model, batch)


def test_a_resumed_trainings_history_lists_each_step_once(tmp_path):
    """Steps logged after the last checkpoint of an interrupted run were logged again by the resumed run."""
    import json

    CrashingRecipe.calls[0], CrashingRecipe.crash_at[0] = 0, 4
    with pytest.raises(KeyboardInterrupt):
        run_recipe(CrashingRecipe(), _cfg(tmp_path, **{"optim.checkpoint_every": 2}), None, "toy")
    CrashingRecipe.crash_at[0] = None
    again = run_recipe(CrashingRecipe(), _cfg(tmp_path, **{"optim.checkpoint_every": 2}), None, "toy")
    assert again["resumed_from"] == 2
    records = [json.loads(s) for s in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if "loss" in r]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_weights_files_stay_readable_when_a_recipe_gives_numpy_values_or_paths(tmp_path):
    """meta()/finish() values torch's weights_only reader refuses (a Path, numpy) made final.pt or the export unreadable."""
    import numpy as np

    class Odd(LinearRecipe):
        def meta(self):
            return {"width": np.int64(3), "scale": np.float32(0.5)}

        def finish(self, model, out_dir):
            return {"where": out_dir, "f1": np.float64(0.25), "sizes": np.arange(2)}

    result = run_recipe(Odd(), _cfg(tmp_path, export=str(tmp_path / "shipped.pt")), None, "toy")
    final = load_final_weights(result["weights"])
    shipped = load_final_weights(tmp_path / "shipped.pt")
    assert final["meta"]["width"] == 3 and final["meta"]["scale"] == 0.5
    assert shipped["meta"]["where"] == str(tmp_path / "run") and shipped["meta"]["f1"] == 0.25
    assert shipped["meta"]["sizes"] == [0, 1]


def test_the_checkpoint_carries_the_cuda_generators_so_a_gpu_training_resumes_exactly(tmp_path, monkeypatch):
    """Only the CPU generator was saved: randomness drawn on the GPU (neuralrecon's torch.randperm on the
    network's device, dropout) followed another sequence after a resume. Checked with torch.cuda stood in."""
    saved_states = [torch.arange(4, dtype=torch.uint8)]
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: [s.clone() for s in saved_states])
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda states: restored.append([s.clone() for s in states]))
    run_recipe(LinearRecipe(), _cfg(tmp_path, **{"optim.bn_recalibration_batches": 0}), None, "toy")
    restored.clear()
    again = run_recipe(LinearRecipe(), _cfg(tmp_path, **{"optim.steps": 8, "optim.bn_recalibration_batches": 0}), None, "toy")
    assert again["resumed_from"] == 6
    assert restored and torch.equal(restored[0][0], saved_states[0])
