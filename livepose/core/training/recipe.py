"""Core-owned training: a learned method gives a :class:`TrainRecipe`, livepose runs it.

WHY: the three learned plugins each re-implemented the scaffolding around the loop (the
run folder, seeding, threads, BatchNorm recalibration, the exported file and its dtype)
and drifted apart. A recipe now says only what the method alone knows: how to build its
network and load its data, its batches, its loss, its validation and what the weights
file must carry to be rebuilt. :func:`run_recipe` does the rest, the same way for every
method (a third party's included):

- the scenes: ``data.train_split`` / ``val_split`` (a split file of scene folders under a
  root) join ``data.train_scenes`` / ``val_scenes``; ``data.cache_mb`` bounds the decoded
  frames kept in memory (:mod:`livepose.core.training.data`);
- the run folder: ``out_dir`` when given, else Hydra's run folder (never a fixed path);
- seeding: ``seed`` seeds torch, numpy and ``random`` *before* :meth:`TrainRecipe.setup`,
  so a network's random initialisation is reproducible (it was not, for two methods);
- threads, resume (``resume: true`` continues ``out_dir/checkpoint.pt``), the device;
- BatchNorm recalibration after the last step (``optim.bn_recalibration_batches``, or the
  recipe's own default when that is ``null``);
- the final weights, ``out_dir/final.pt`` = ``{"state_dict", "meta"}`` (plain tensors and
  values: ``torch.load(weights_only=True)`` reads it, nothing in it can run code), read
  back by :func:`load_final_weights`; ``export=PATH`` writes a copy in the recipe's
  :attr:`TrainRecipe.export_dtype`.

A recipe in a plugin::

    class MyRecipe(TrainRecipe):
        def setup(self, ctx):            # data + network; ctx.method is the checked config
            self.scenes = open_scenes(...)
            return MyNet(ctx.method.train.width)
        def batches(self, split, rng):   # endless; every random choice from rng
            while True: yield ...
        def loss(self, model, batch):    # scalar tensor, or (tensor, {name: float})
            ...
        def meta(self):                  # what rebuilding the network needs
            return {"width": ...}

    MethodSpec(..., recipe=MyRecipe)     # livepose train method=<name>
"""

from __future__ import annotations

import abc
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping, Optional

import numpy as np
import torch

from livepose.core.errors import ConfigError, DataFormatError

__all__ = ["TrainRecipe", "TrainContext", "run_recipe", "export_weights", "load_final_weights", "EXPORT_DTYPES"]

#: what :attr:`TrainRecipe.export_dtype` may be: float16 halves a shipped file (loading casts back)
EXPORT_DTYPES = ("float32", "float16")
#: the defaults of the ``data`` keys a recipe may declare it ignores (configs/train.yaml)
DATA_DEFAULTS: dict[str, Any] = {"stride": 1, "cache_mb": None, "max_frames": None}


@dataclass
class TrainContext:
    """What :meth:`TrainRecipe.setup` is given.

    Attributes:
        cfg: the whole composed ``train`` config (``data``, ``optim``, ``seed``, ...).
        method: the method's checked config: an instance of ``MethodSpec.config`` (its
            ``train`` field holds the method's training settings), or the composed node for
            a method without a typed config.
        out_dir: the run folder (``final.pt``, ``checkpoint.pt``, ``history.jsonl`` go here).
        seed: the run's seed (already applied to torch, numpy and ``random``).
        device: where the network is trained (``device=cpu|cuda``).
        data: the ``data`` node (train / validation scenes, stride, frame limits) as a plain dict.
    """

    cfg: Any
    method: Any
    out_dir: Path
    seed: int
    device: torch.device
    data: dict[str, Any] = field(default_factory=dict)


class TrainRecipe(abc.ABC):
    """What a learned method tells livepose about its training (see the module docstring).

    Attributes:
        export_dtype: the float dtype of the file ``export=`` writes (``float16``: half the
            size of a shipped file; :func:`load_final_weights` casts it back to float32).
        bn_recalibration_batches: BatchNorm recalibration batches after the last step when
            the config's ``optim.bn_recalibration_batches`` is ``null`` (0 = none).
        devices: the device types the recipe's code runs on (``("cpu", "cuda")`` once its
            loss and validation create their tensors on the model's device); ``device=cuda``
            for a recipe without ``"cuda"`` is refused, naming the method, never run half on the CPU.
        ignored_data_keys: ``data.*`` keys of configs/train.yaml the recipe does not read,
            each with the reason; a value other than the default is refused before anything
            is loaded (a setting that silently does nothing would mislead).
    """

    export_dtype: Literal["float32", "float16"] = "float32"
    bn_recalibration_batches: int = 0
    devices: tuple[str, ...] = ("cpu",)
    ignored_data_keys: Mapping[str, str] = {}

    @abc.abstractmethod
    def setup(self, ctx: TrainContext) -> torch.nn.Module:
        """Load the training data and build the network (or start it from ``init`` weights); return it."""

    @abc.abstractmethod
    def batches(self, split: str, rng: np.random.Generator) -> Iterable[Any]:
        """An endless iterable of batches of ``split`` (``"train"``); every random choice drawn from ``rng``."""

    @abc.abstractmethod
    def loss(self, model: torch.nn.Module, batch: Any) -> Any:
        """A scalar loss tensor, or ``(tensor, {name: float})`` with extra figures for the history."""

    def validate(self, model: torch.nn.Module) -> Optional[Mapping[str, float]]:
        """Held-out figures (run in eval mode under ``torch.no_grad``); None = the recipe has no validation."""
        return None

    def meta(self) -> dict[str, Any]:
        """Plain values stored in ``final.pt`` beside the weights: what rebuilding the network needs."""
        return {}

    def parameters(self, model: torch.nn.Module) -> Optional[Iterable[torch.nn.Parameter]]:
        """What the optimiser updates (None = every trainable parameter)."""
        return None

    def recalibrate(self, model: torch.nn.Module, n_batches: int, rng: np.random.Generator) -> int:
        """Re-estimate BatchNorm statistics over ``n_batches`` training batches (forward only); returns the layers.

        The default runs :meth:`loss` on batches of :meth:`batches`; a method whose
        training batch is not a plain forward (an episode with a de-integration) overrides it.
        """
        from livepose.core.device import to_device
        from livepose.core.training.harness import recalibrate_batchnorm

        device = next((p.device for p in model.parameters()), torch.device("cpu"))
        source = iter(self.batches("train", rng))
        return recalibrate_batchnorm(model, lambda: self.loss(model, to_device(next(source), device)), n_batches)

    def finish(self, model: torch.nn.Module, out_dir: Path) -> dict[str, Any]:
        """After training: write any extra files to ``out_dir``; return figures for the result and the export's meta."""
        return {}


def _optim_settings(cfg: Any, recipe: TrainRecipe) -> dict[str, Any]:
    from livepose.core.config import get, to_plain

    optim = dict(to_plain(get(cfg, "optim")) or {})
    if optim.get("bn_recalibration_batches") is None:
        optim["bn_recalibration_batches"] = int(recipe.bn_recalibration_batches)
    seed = get(cfg, "seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ConfigError(f"seed: expected an integer from 0 to 2**63-1 (numpy and torch take no other), got {seed!r}")
    optim["seed"] = seed
    return optim


def run_recipe(recipe: TrainRecipe, cfg: Any, method_config: Any, method: str) -> dict[str, Any]:
    """Train with ``recipe`` under the composed ``train`` config; returns the figures ``livepose train`` prints.

    Args:
        recipe: the method's :class:`TrainRecipe` (a fresh instance).
        cfg: the composed ``train`` config.
        method_config: the method's checked config (see :attr:`TrainContext.method`).
        method: the method's registry name (the default run folder's name).
    """
    from livepose.core.config import get, to_plain
    from livepose.core.device import resolve_device
    from livepose.core.training.data import expand_splits, frame_budget
    from livepose.core.training.harness import FitConfig, seed_everything, training_out_dir

    if recipe.export_dtype not in EXPORT_DTYPES:
        raise ConfigError(f"method {method}: TrainRecipe.export_dtype must be one of {EXPORT_DTYPES}, got {recipe.export_dtype!r}")
    for key, why in recipe.ignored_data_keys.items():
        value, default = get(cfg, f"data.{key}", None), DATA_DEFAULTS.get(key)
        if value != default:
            raise ConfigError(f"data.{key}={value!r}: method {method}'s training recipe does not use it ({why}); "
                              f"leave it at {'null' if default is None else default!r}")
    cfg = expand_splits(cfg)  # data.train_split / val_split: every scene of a split file, as scene nodes
    fit_cfg = FitConfig.from_mapping(_optim_settings(cfg, recipe))
    device = resolve_device(get(cfg, "device", "cpu"), "device")
    if device.type not in recipe.devices:
        raise ConfigError(f"device={get(cfg, 'device')}: method {method}'s training recipe runs on "
                          f"{' or '.join(recipe.devices)} only (TrainRecipe.devices); use device=cpu")
    out_dir = training_out_dir(cfg, method)
    _check_export_target(get(cfg, "export", None), out_dir)
    torch.set_num_threads(fit_cfg.threads)
    seed_everything(fit_cfg.seed)  # before setup: the network's initial weights follow the seed
    ctx = TrainContext(cfg, method_config, out_dir, fit_cfg.seed, device, dict(to_plain(get(cfg, "data")) or {}))
    with frame_budget(get(cfg, "data.cache_mb", None)):
        return _train(recipe, cfg, ctx, fit_cfg, device, out_dir, method)


def _check_export_target(export: Any, out_dir: Path) -> None:
    """``export=`` must name a file that is not the run folder's own (checked before any step).

    WHY: ``export=out_dir/final.pt`` overwrote the float32 weights with the (float16) copy and
    ``out_dir/checkpoint.pt`` the resumable checkpoint; a folder failed only after the training.
    """
    from livepose.core.training.harness import CHECKPOINT_NAME, FINAL_NAME, HISTORY_NAME

    if not export:
        return
    dest = Path(str(export)).resolve()
    run = out_dir.resolve()
    if dest == run or (dest.parent == run and dest.name in (FINAL_NAME, CHECKPOINT_NAME, HISTORY_NAME)):
        raise ConfigError(f"export={export}: that is the run folder {out_dir} or one of its own files "
                          f"({FINAL_NAME}, {CHECKPOINT_NAME}, {HISTORY_NAME}); export to another file")
    if dest.is_dir():
        raise ConfigError(f"export={export}: is a folder; export names the weights file to write (e.g. {Path(str(export)) / 'weights.pt'})")


def _train(recipe: TrainRecipe, cfg: Any, ctx: TrainContext, fit_cfg: Any, device: torch.device, out_dir: Path,
           method: str) -> dict[str, Any]:
    from livepose.core.config import get
    from livepose.core.training.harness import fit

    model = recipe.setup(ctx)
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"method {method}: TrainRecipe.setup returned {type(model).__name__}, expected a torch.nn.Module")
    model.to(device)
    has_validation = type(recipe).validate is not TrainRecipe.validate
    result = fit(
        model, recipe.batches, recipe.loss, fit_cfg, out_dir,
        validate=(lambda m: recipe.validate(m) or {}) if has_validation else None,
        parameters=recipe.parameters(model), meta=_plain_meta({"method": method, **recipe.meta()}),
        resume=bool(get(cfg, "resume", True)), recalibrate=recipe.recalibrate,
    )
    extra = dict(recipe.finish(model, out_dir) or {})
    export = get(cfg, "export", None)
    exported = None
    if export:
        exported = export_weights(result.weights, Path(str(export)), recipe.export_dtype, extra_meta=extra)
    return {"steps": result.steps, "final_loss": result.final_loss, **result.metrics, **_json_safe(extra),
            "seconds": round(result.seconds, 1), "resumed_from": result.resumed_from,
            "weights": str(result.weights), "export": str(exported) if exported else None}


def _json_safe(values: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in values.items():
        try:
            json.dumps(value)
        except TypeError:
            value = str(value)
        out[key] = value
    return out


def _plain_meta(value: Any) -> Any:
    """``value`` as what ``torch.load(weights_only=True)`` reads back: numpy values as Python ones, paths as text."""
    if isinstance(value, Mapping):
        return {str(k): _plain_meta(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain_meta(v) for v in value) if type(value) in (list, tuple) else [_plain_meta(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    return str(value)


def export_weights(final: Path, dest: Path, dtype: str = "float32", extra_meta: Optional[Mapping[str, Any]] = None) -> Path:
    """Write ``final.pt`` to ``dest`` with its float tensors in ``dtype`` and ``extra_meta`` added (atomic)."""
    import os

    if dtype not in EXPORT_DTYPES:
        raise ConfigError(f"export dtype: expected one of {EXPORT_DTYPES}, got {dtype!r}")
    blob = load_final_weights(final, as_float32=False)
    target = getattr(torch, dtype)
    blob["state_dict"] = {k: (v.to(target) if v.is_floating_point() else v) for k, v in blob["state_dict"].items()}
    blob["meta"] = {**blob["meta"], **_plain_meta(dict(extra_meta or {}))}
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, dest)
    return dest


def load_final_weights(path: Path | str, as_float32: bool = True) -> dict[str, Any]:
    """Read a livepose weights file (``final.pt`` or an export): ``{"state_dict", "meta"}``.

    Read with ``weights_only=True`` (a pickle that would run code is refused); float16
    tensors of an export come back as float32 unless ``as_float32`` is false. Raises
    :class:`DataFormatError` naming the file when it is missing or not such a file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: weights file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise DataFormatError(f"{path}: not a readable livepose weights file ({exc})") from exc
    if not isinstance(blob, dict) or not isinstance(blob.get("state_dict"), Mapping):
        raise DataFormatError(f"{path}: expected a livepose weights file {{'state_dict': ..., 'meta': ...}}, "
                              f"got {type(blob).__name__}")
    state = dict(blob["state_dict"])
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise DataFormatError(f"{path}: state_dict entries that are not tensors: {', '.join(map(str, bad[:5]))}")
    if as_float32:
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    meta = blob.get("meta") or {}
    if not isinstance(meta, dict):
        raise DataFormatError(f"{path}: 'meta' must be a mapping, got {type(meta).__name__}")
    return {"state_dict": state, "meta": dict(meta)}
