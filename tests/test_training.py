"""The shared training harness, the depth metrics and ``livepose train``."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest
import torch

from livepose.core.errors import ConfigError, DataFormatError, UnknownNameError
from livepose.core.training import FitConfig, fit, load_final_weights
from livepose.core.training.metrics import depth_errors, mean_depth_errors

TRUE_W = torch.tensor([[2.0, -1.0, 0.5]])


def _batches(split, rng):
    while True:
        x = torch.as_tensor(rng.normal(size=(8, 3)), dtype=torch.float32)
        yield x, x @ TRUE_W.T


def _loss(model, batch):
    x, y = batch
    loss = torch.mean((model(x) - y) ** 2)
    return loss, {"mse": float(loss.detach())}


def _cfg(**kw):
    base = dict(steps=40, lr=0.05, log_every=5, checkpoint_every=10, progress=False, seed=3)
    base.update(kw)
    return base


def test_fit_learns_validates_and_writes_files(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1, bias=False)
    calls = []

    def validate(m):
        calls.append(m.training)
        return {"weight_error": float((m.weight - TRUE_W).abs().max())}

    res = fit(model, _batches, _loss, _cfg(steps=150, validate_every=50), tmp_path, validate=validate, meta={"what": "test"})
    assert res.steps == 150 and res.final_loss < 1e-2
    assert res.metrics["weight_error"] < 0.05
    assert calls == [False, False, False]  # steps 50, 100, and the end, in eval mode
    blob = load_final_weights(tmp_path / "final.pt")
    assert blob["meta"]["what"] == "test" and blob["meta"]["steps"] == 150
    assert torch.allclose(blob["state_dict"]["weight"], model.weight)
    lines = [json.loads(s) for s in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert any("loss" in r and "mse" in r for r in lines) and any("validation" in r for r in lines)


def test_fit_resume_is_exact(tmp_path):
    torch.manual_seed(0)
    straight = torch.nn.Linear(3, 1, bias=False)
    init = {k: v.clone() for k, v in straight.state_dict().items()}
    fit(straight, _batches, _loss, _cfg(steps=20), tmp_path / "a")

    part = torch.nn.Linear(3, 1, bias=False)
    part.load_state_dict(init)
    first = fit(part, _batches, _loss, _cfg(steps=10), tmp_path / "b")
    assert first.steps == 10
    again = torch.nn.Linear(3, 1, bias=False)  # a fresh process would start from other weights
    torch.nn.init.constant_(again.weight, 7.0)
    second = fit(again, _batches, _loss, _cfg(steps=20), tmp_path / "b")
    assert second.resumed_from == 10 and second.steps == 20
    assert torch.equal(again.weight, straight.weight)


def test_cosine_schedule_warms_up_decays_and_resumes_exactly(tmp_path):
    cfg = FitConfig.from_mapping({"steps": 100, "lr": 1.0, "lr_schedule": "cosine", "warmup_steps": 10, "min_lr_ratio": 0.1})
    assert cfg.lr_at(0) == pytest.approx(0.1) and cfg.lr_at(9) == pytest.approx(1.0)
    assert cfg.lr_at(10) == pytest.approx(1.0)
    assert cfg.lr_at(55) == pytest.approx(0.55)  # half way: the mean of peak and floor
    assert cfg.lr_at(100) == pytest.approx(0.1) and cfg.lr_at(500) == pytest.approx(0.1)
    rates = [cfg.lr_at(s) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(rates, rates[1:]))
    assert FitConfig.from_mapping({"lr": 0.3}).lr_at(77) == 0.3  # constant is the default

    sched = dict(lr_schedule="cosine", warmup_steps=3, min_lr_ratio=0.0)
    torch.manual_seed(0)
    straight = torch.nn.Linear(3, 1, bias=False)
    init = {k: v.clone() for k, v in straight.state_dict().items()}
    fit(straight, _batches, _loss, _cfg(steps=20, **sched), tmp_path / "a")
    part = torch.nn.Linear(3, 1, bias=False)
    part.load_state_dict(init)
    fit(part, _batches, _loss, _cfg(steps=20, max_minutes=1e-9, **sched), tmp_path / "b")  # stops after 1 step
    again = torch.nn.Linear(3, 1, bias=False)
    fit(again, _batches, _loss, _cfg(steps=20, **sched), tmp_path / "b")
    assert torch.equal(again.weight, straight.weight)
    logged = [json.loads(s) for s in (tmp_path / "a" / "history.jsonl").read_text().splitlines()]
    assert [r["lr"] for r in logged if "lr" in r][-1] == pytest.approx(FitConfig.from_mapping(_cfg(steps=20, **sched)).lr_at(19))


def test_batchnorm_recalibration_replaces_stale_running_statistics(tmp_path):
    from livepose.core.training import recalibrate_batchnorm

    def shifted_batches(split, rng):
        while True:
            x = torch.as_tensor(rng.normal(5.0, 2.0, size=(64, 3)), dtype=torch.float32)
            yield x, x.sum(1, keepdim=True)

    def make():
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.BatchNorm1d(3, momentum=0.0003), torch.nn.Linear(3, 1))

    plain = make()
    fit(plain, shifted_batches, _loss, _cfg(steps=20), tmp_path / "plain")
    assert float(plain[0].running_mean.mean()) < 0.1  # momentum 0.0003: still near 0 after 20 steps
    fixed = make()
    fit(fixed, shifted_batches, _loss, _cfg(steps=20, bn_recalibration_batches=10), tmp_path / "fixed")
    assert fixed[0].running_mean.numpy() == pytest.approx([5.0, 5.0, 5.0], abs=0.3)
    assert fixed[0].running_var.numpy() == pytest.approx([4.0, 4.0, 4.0], rel=0.2)
    assert fixed[0].momentum == 0.0003 and fixed.training  # restored
    blob = load_final_weights(tmp_path / "fixed" / "final.pt")
    assert torch.equal(blob["state_dict"]["0.running_mean"], fixed[0].running_mean)
    # the bare function: eval mode is restored, the count of layers returned
    net = make().eval()
    calls = []
    assert recalibrate_batchnorm(net, lambda: calls.append(net(torch.full((4, 3), 2.0) + torch.arange(4.0)[:, None])), 3) == 1
    assert len(calls) == 3 and not net.training
    assert net[0].running_mean.numpy() == pytest.approx([3.5, 3.5, 3.5])


def test_fit_rejects_bad_config_and_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match="bn_recalibration_batches"):
        FitConfig.from_mapping({"bn_recalibration_batches": -1})
    with pytest.raises(ConfigError, match="lr_schedule"):
        FitConfig.from_mapping({"lr_schedule": "linear"})
    with pytest.raises(ConfigError, match="min_lr_ratio"):
        FitConfig.from_mapping({"min_lr_ratio": 2.0})
    with pytest.raises(ConfigError, match="unknown key"):
        FitConfig.from_mapping({"stepz": 3})
    with pytest.raises(ConfigError, match="train.optim.lr"):
        FitConfig.from_mapping({"lr": "fast"})
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataFormatError, match="checkpoint.pt"):
        fit(torch.nn.Linear(3, 1), _batches, _loss, _cfg(steps=2), tmp_path)
    with pytest.raises(DataFormatError, match="not found"):
        load_final_weights(tmp_path / "missing.pt")


def test_fit_stops_on_nan_loss(tmp_path):
    def bad_loss(model, batch):
        return model(batch[0]).sum() * float("nan")

    with pytest.raises(FloatingPointError, match="step 1"):
        fit(torch.nn.Linear(3, 1), _batches, bad_loss, _cfg(steps=3), tmp_path)


def test_depth_errors_by_hand():
    gt = np.array([[1.0, 2.0], [0.0, 4.0]])
    pred = np.array([[1.5, 2.0], [3.0, 2.0]])
    e = depth_errors(pred, gt)  # valid: 1, 2, 4 (0 is invalid, < 0.5 m)
    assert e["valid_pixels"] == 3
    assert e["abs_error"] == pytest.approx((0.5 + 0 + 2) / 3)
    assert e["abs_rel"] == pytest.approx((0.5 + 0 + 0.5) / 3)
    assert e["rmse"] == pytest.approx(np.sqrt((0.25 + 0 + 4) / 3))
    assert e["abs_inv"] == pytest.approx((abs(1 - 1 / 1.5) + 0 + abs(0.25 - 0.5)) / 3)
    assert e["delta_125"] == pytest.approx(1 / 3)  # only the exact pixel; 1.5 and 2x fail
    assert e["delta_125_2"] == pytest.approx(2 / 3)
    empty = depth_errors(pred, np.zeros_like(gt))
    assert empty["valid_pixels"] == 0 and np.isnan(empty["rmse"])
    mean = mean_depth_errors([e, empty])
    assert mean["frames"] == 1 and mean["rmse"] == pytest.approx(e["rmse"])
    with pytest.raises(ValueError, match="shape"):
        depth_errors(pred, gt[:1])


# ----------------------------------------------------------------------------- livepose train


def _fake_plugin(tmp_path, trainable: bool):
    from livepose import hookimpl
    from livepose.core.interfaces import MethodSpec

    (tmp_path / "method").mkdir(exist_ok=True)
    (tmp_path / "method" / "toy.yaml").write_text("name: toy\nscale: 2\n")
    seen = {}

    def train(cfg):
        seen["cfg"] = cfg
        return {"steps": int(cfg.optim.steps), "scale": int(cfg.method.scale)}

    mod = types.ModuleType("toy_plugin")
    mod.register_methods = hookimpl(lambda: [MethodSpec("toy", "toy", build=lambda c: None, train=train if trainable else None)])
    mod.register_config_dirs = hookimpl(lambda: [str(tmp_path)])
    return mod, seen


def test_train_command_runs_spec_train(tmp_path, capsys, monkeypatch):
    from livepose.core.commands import train as train_cmd
    from livepose.core.plugins import register_plugin

    mod, seen = _fake_plugin(tmp_path, trainable=True)
    register_plugin(mod, name="toy_plugin")
    monkeypatch.chdir(tmp_path)
    rc = train_cmd.main(["method=toy", "optim.steps=7", "method.scale=5", f"hydra.run.dir={tmp_path / 'run'}"])
    assert rc == 0
    assert seen["cfg"].optim.steps == 7 and seen["cfg"].data.stride == 1
    out = json.loads(capsys.readouterr().out)
    assert out == {"steps": 7, "scale": 5}


def test_train_command_errors_name_the_problem(tmp_path):
    from livepose.core.commands import train as train_cmd
    from livepose.core.plugins import register_plugin

    with pytest.raises(ConfigError, match="method=<name>"):
        train_cmd.main([])
    with pytest.raises(UnknownNameError, match="unknown method 'nope'"):
        train_cmd.main(["method=nope"])
    mod, _ = _fake_plugin(tmp_path, trainable=False)
    register_plugin(mod, name="toy_plugin")
    with pytest.raises(ConfigError, match="'toy' cannot be trained"):
        train_cmd.main(["method=toy"])


def test_the_training_folder_is_out_dir_or_hydras_never_a_fixed_one(tmp_path, monkeypatch):
    """One resolution for every learned method: a second training never resumes the first by accident."""
    from livepose.core.training import training_out_dir

    from hydra.core.hydra_config import HydraConfig

    assert training_out_dir({"out_dir": str(tmp_path / "x")}, "neuralrecon") == tmp_path / "x"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(HydraConfig.instance(), "cfg", None)  # no @hydra.main in this process (or a stale one)
    a = training_out_dir({"out_dir": None}, "neuralrecon")
    b = training_out_dir({}, "neuralrecon")
    assert a != b and a.parent == b.parent == __import__("pathlib").Path("outputs/train") and a.name.endswith("_neuralrecon")


def test_every_learned_plugin_resolves_its_folder_through_the_core():
    import inspect

    import livepose.plugins.atlas.train as atlas
    import livepose.plugins.deepvideomvs.train as dvmvs
    import livepose.plugins.neuralrecon.train as nr

    from livepose.core.plugins import get_method

    for name, module in (("atlas", atlas), ("deepvideomvs", dvmvs), ("neuralrecon", nr)):
        src = inspect.getsource(module)
        # a recipe's folder is run_recipe's own; a train(cfg) of its own must ask the core
        assert get_method(name).recipe is not None or "training_out_dir(cfg" in src, module.__name__
        assert "outputs/train" not in src, module.__name__


@pytest.mark.parametrize("method, key, value", [("neuralrecon", "stride", "2"), ("atlas", "cache_mb", "100")])
def test_a_data_key_the_recipe_does_not_read_is_refused_before_anything_loads(tmp_path, method, key, value):
    """data.stride did nothing for neuralrecon (its scenes are replayed frame by frame through the
    scheduler), data.cache_mb nothing for atlas (it keeps every scene): a setting that silently does
    nothing is an error naming it; the default value and the methods that read the key are fine."""
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method
    from livepose.core.training.recipe import DATA_DEFAULTS

    cfg = compose("train", [f"method={method}", f"data.{key}={value}", f"out_dir={tmp_path / 'run'}"])
    with pytest.raises(ConfigError, match=rf"data\.{key}={value}.*training recipe does not use it"):
        train_method(get_method(method), cfg)
    assert not (tmp_path / "run").exists()  # refused before the run folder was made
    recipe = get_method(method).recipe()
    assert set(recipe.ignored_data_keys) <= set(DATA_DEFAULTS)
    assert key not in get_method("deepvideomvs").recipe().ignored_data_keys  # it reads both
