"""A small, generic training loop: seeded, resumable, with progress and validation.

WHY a harness of our own: the three learned methods train on 2 CPU cores for minutes,
so the loop must be cheap, exactly resumable after an interruption and identical from
one method to the next. It knows nothing of any method: the caller passes the model,
a batch source, a loss and (optionally) a validation function.

Exact resumption rests on one rule for ``make_batches(split, rng)``: every random
choice is drawn from ``rng`` and nothing else carries state from one batch to the
next. The checkpoint stores the generator's state, so the batches after a resume are
the batches the uninterrupted run would have seen.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional

import numpy as np
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.training.recipe import load_final_weights

__all__ = ["FitConfig", "FitResult", "fit", "batchnorm_recalibration", "recalibrate_batchnorm", "seed_everything", "load_final_weights", "load_checkpoint", "save_checkpoint", "CHECKPOINT_NAME", "FINAL_NAME"]

CHECKPOINT_NAME = "checkpoint.pt"
FINAL_NAME = "final.pt"
HISTORY_NAME = "history.jsonl"


@dataclass
class FitConfig:
    """Loop settings (the ``train`` config node's ``optim``/loop keys).

    Attributes:
        steps: optimiser steps in total (a resumed run continues up to this number).
        lr, weight_decay, betas: Adam(W) settings; ``lr`` is the peak learning rate.
        lr_schedule: ``constant`` or ``cosine`` (linear warm-up, then cosine decay to
            ``lr * min_lr_ratio`` at ``steps``). The rate is a function of the step only,
            so a resumed run follows the same curve as an uninterrupted one.
        warmup_steps: steps of linear warm-up from ``lr / warmup_steps`` (0 = none).
        min_lr_ratio: the cosine schedule's final rate as a fraction of ``lr``.
        grad_clip: max global gradient norm (0 = off).
        seed: seeds numpy, torch and ``random``; the batch generator is ``default_rng(seed)``.
        log_every: steps between loss lines in the history file.
        validate_every: steps between validations (0 = only at the end).
        checkpoint_every: steps between checkpoints (0 = only at the end).
        max_minutes: stop early (after a checkpoint) when this wall time is used; 0 = no limit.
        threads: torch intra-op threads (the shared CI machines have 2 cores).
        progress: show a tqdm bar on stderr.
        bn_recalibration_batches: after the last step, re-estimate every BatchNorm's running
            statistics as the plain average over this many training batches (forward
            only, train mode, no gradients); 0 = keep the running averages. WHY: a
            backbone that keeps torchvision's BatchNorm momentum (MNASNet: 0.0003) and is
            trained from scratch for a few thousand steps ends with running statistics
            still near their initial values, so eval mode computes other features than
            training did.
        amp: mixed precision of the forward pass and loss: ``off``, ``bf16`` or ``fp16``
            (torch autocast on the model's device; ``fp16`` on CUDA adds a gradient scaler;
            the originals trained Atlas with fp16). Weights and optimiser stay float32.
    """

    steps: int = 100
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.05
    grad_clip: float = 0.0
    seed: int = 0
    log_every: int = 10
    validate_every: int = 0
    checkpoint_every: int = 50
    max_minutes: float = 0.0
    threads: int = 1
    progress: bool = True
    bn_recalibration_batches: int = 0
    amp: str = "off"

    @classmethod
    def from_mapping(cls, values: Optional[Mapping[str, Any]]) -> "FitConfig":
        """From a config mapping; unknown keys and bad values are errors naming the key."""
        values = dict(values or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfigError(f"train.optim: unknown key(s) {unknown}; expected some of {sorted(known)}")
        out = cls()
        if values.get("bn_recalibration_batches", 0) is None:  # null: the recipe's default (run_recipe fills it in)
            values.pop("bn_recalibration_batches")
        from livepose.core.device import AMP_MODES

        if values.get("amp") is False:  # YAML 1.1 reads an unquoted ``amp: off`` as false
            values["amp"] = "off"
        for key, value in values.items():
            default = getattr(out, key)
            if isinstance(default, bool) and not isinstance(value, bool):
                raise ConfigError(f"train.optim.{key}: expected true or false, got {value!r}")
            if isinstance(default, str) and not isinstance(value, str):
                expected = f"one of {', '.join(AMP_MODES)}" if key == "amp" else "a string"
                raise ConfigError(f"train.optim.{key}: expected {expected}, got {value!r}")
            if isinstance(default, int) and not isinstance(default, bool) and (
                    isinstance(value, bool) or (isinstance(value, float) and not value.is_integer())):
                raise ConfigError(f"train.optim.{key}: expected an integer, got {value!r}")
            try:
                if isinstance(default, bool):
                    value = bool(value)
                elif isinstance(default, tuple):
                    value = tuple(float(v) for v in value)
                else:
                    value = type(default)(value)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"train.optim.{key}: expected {type(default).__name__}, got {value!r}") from exc
            setattr(out, key, value)
        if out.steps < 0 or out.lr <= 0 or out.threads < 1:
            raise ConfigError(f"train.optim: need steps >= 0, lr > 0, threads >= 1 (got {out.steps}, {out.lr}, {out.threads})")

        if out.amp not in AMP_MODES:
            raise ConfigError(f"train.optim.amp: expected one of {', '.join(AMP_MODES)}, got {out.amp!r}")
        if out.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"train.optim.lr_schedule: expected one of {list(LR_SCHEDULES)}, got {out.lr_schedule!r}")
        if out.bn_recalibration_batches < 0:
            raise ConfigError(f"train.optim.bn_recalibration_batches must be >= 0, got {out.bn_recalibration_batches}")
        if out.warmup_steps < 0 or not 0.0 <= out.min_lr_ratio <= 1.0:
            raise ConfigError(f"train.optim: need warmup_steps >= 0 and 0 <= min_lr_ratio <= 1 "
                              f"(got {out.warmup_steps}, {out.min_lr_ratio})")
        return out

    def lr_at(self, step: int) -> float:
        """Learning rate for optimiser step ``step`` (0-based: the step about to be taken)."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        span = max(self.steps - self.warmup_steps, 1)
        progress = min(max(step - self.warmup_steps, 0) / span, 1.0)
        low = self.lr * self.min_lr_ratio
        return low + 0.5 * (self.lr - low) * (1.0 + math.cos(math.pi * progress))


LR_SCHEDULES = ("constant", "cosine")


@dataclass
class FitResult:
    """What :func:`fit` returns."""

    steps: int
    final_loss: float
    metrics: dict[str, float] = field(default_factory=dict)
    checkpoint: Optional[Path] = None
    weights: Optional[Path] = None
    seconds: float = 0.0
    resumed_from: int = 0


def training_out_dir(cfg: Any, method: str) -> Path:
    """Where ``livepose train`` writes: ``cfg.out_dir`` when given, else Hydra's run folder.

    WHY one function: each learned method resolved it on its own and they drifted (one
    ignored Hydra's run folder for a fixed ``outputs/train/<method>``, so with ``resume:
    true`` a second training silently resumed the first). Outside ``@hydra.main`` (a
    composed config in a script or test) a new timestamped folder is used, never a fixed one.
    """
    from livepose.core.config import get

    out = get(cfg, "out_dir")
    if out:
        return Path(str(out))
    from hydra.core.hydra_config import HydraConfig
    from omegaconf.errors import OmegaConfBaseException

    if HydraConfig.initialized():
        try:
            return Path(HydraConfig.get().runtime.output_dir)
        except OmegaConfBaseException:  # a Hydra config without a run folder (compose())
            pass
    import datetime

    stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S-%f")
    return Path("outputs") / "train" / f"{stamp}_{method}"


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch, numpy's legacy global and ``random``; return a fresh numpy Generator."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    random.seed(seed)
    return np.random.default_rng(seed)


def _rng_state(rng: np.random.Generator) -> dict:
    state = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(), "random": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # draws on the GPU (dropout, randperm there)
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def _set_rng_state(rng: np.random.Generator, state: Mapping[str, Any]) -> None:
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    rs = state["random"]
    random.setstate((rs[0], tuple(rs[1]), rs[2]))
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available() and len(cuda) <= torch.cuda.device_count():
        torch.cuda.set_rng_state_all([torch.as_tensor(s, dtype=torch.uint8) for s in cuda])


def _save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file, then rename (final.pt: plain tensors and values, read with weights_only=True)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_checkpoint(state: Mapping[str, Any], path: Path) -> Path:
    """Write a harness checkpoint atomically as a livepose state file (never a pickle).

    ``state``: model and optimizer state dicts, step, rng states (see :func:`fit`).
    """
    from livepose.core.statefile import write_state

    return write_state(path, dict(state), kind="training")


def load_checkpoint(path: Path) -> dict:
    """Read a harness checkpoint (model, optimizer, step, rng, history).

    Only livepose state files are read (:mod:`livepose.core.statefile`); a pickled
    checkpoint of an older livepose is refused with a :class:`DataFormatError`, because
    reading a pickle can run code.
    """
    from livepose.core.statefile import read_state

    ckpt = read_state(path, kind="training", what="training checkpoint")
    if not isinstance(ckpt, dict):
        raise DataFormatError(f"{path}: a training checkpoint must hold a dict, got {type(ckpt).__name__}")
    for key in ("model", "optimizer", "step", "rng"):
        if key not in ckpt:
            raise DataFormatError(f"{path}: training checkpoint lacks {key!r}")
    return ckpt


def _on_cpu(value: Any) -> Any:
    """``value`` with its tensors (nested in dicts and lists) on the CPU: files never hold device tensors."""
    from livepose.core.device import to_device

    return to_device(value, "cpu")


def _trim_history(path: Path, step: int) -> None:
    """Drop the history records of steps after ``step`` (an interrupted run's, past its last checkpoint)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record_step = json.loads(line).get("step")
        except (ValueError, AttributeError):
            record_step = None
        if not isinstance(record_step, int) or record_step <= step:
            kept.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(f"{line}\n" for line in kept))
    os.replace(tmp, path)


def _batchnorms(model: torch.nn.Module) -> list[torch.nn.Module]:
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


@contextlib.contextmanager
def batchnorm_recalibration(model: torch.nn.Module) -> Iterator[int]:
    """Inside: every BatchNorm's running statistics are reset and accumulate as a plain average.

    The model runs in train mode under ``torch.no_grad``; whatever it is run on inside the
    block becomes the statistics. On exit the momenta and the previous train/eval mode are
    restored. Yields the number of BatchNorm layers.
    """
    bns = _batchnorms(model)
    momenta = [m.momentum for m in bns]
    was_training = model.training
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    try:
        with torch.no_grad():
            yield len(bns)
    finally:
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        model.train(was_training)


def recalibrate_batchnorm(model: torch.nn.Module, forward: Callable[[], Any], n_batches: int) -> int:
    """Re-estimate every BatchNorm's running statistics over ``n_batches`` calls of ``forward()``.

    ``forward()`` runs the model on one batch (its output is ignored), inside
    :func:`batchnorm_recalibration`. Returns the number of BatchNorm layers.
    """
    if n_batches <= 0 or not _batchnorms(model):
        return len(_batchnorms(model))
    with batchnorm_recalibration(model) as n_layers:
        for _ in range(n_batches):
            forward()
    return n_layers


def fit(
    model: torch.nn.Module,
    make_batches: Callable[[str, np.random.Generator], Iterable[Any]],
    loss_fn: Callable[[torch.nn.Module, Any], Any],
    cfg: FitConfig | Mapping[str, Any],
    out_dir: Path | str,
    validate: Optional[Callable[[torch.nn.Module], Mapping[str, float]]] = None,
    parameters: Optional[Iterable[torch.nn.Parameter]] = None,
    meta: Optional[Mapping[str, Any]] = None,
    resume: bool = True,
    final_state: Optional[Callable[[torch.nn.Module], Mapping[str, torch.Tensor]]] = None,
    recalibrate: Optional[Callable[[torch.nn.Module, int, np.random.Generator], Any]] = None,
) -> FitResult:
    """Train ``model`` and write ``out_dir/{checkpoint.pt, final.pt, history.jsonl}``.

    Args:
        model: any ``nn.Module``; put in train mode for steps, eval mode for validation.
        make_batches: ``make_batches("train", rng)`` returns an (endless) iterable of
            batches; all randomness must come from ``rng`` (see the module docstring).
        loss_fn: ``loss_fn(model, batch)`` returns a scalar tensor or
            ``(tensor, {name: float})`` of extra figures to log.
        cfg: :class:`FitConfig` or a mapping of its fields.
        out_dir: run folder; an existing ``checkpoint.pt`` there is resumed when ``resume``.
        validate: ``validate(model) -> {metric: value}``, run under ``torch.no_grad``.
        parameters: what the optimiser updates (default all trainable parameters).
        meta: plain values stored in ``final.pt`` beside the weights (config, figures).
        final_state: what to store as the final ``state_dict`` (default ``model.state_dict()``).
        recalibrate: ``recalibrate(model, n_batches, rng)`` re-estimates BatchNorm statistics
            after the last step (default: :func:`recalibrate_batchnorm` over ``loss_fn`` on
            training batches drawn from ``rng``).

    Returns:
        :class:`FitResult` with the last loss, the last validation metrics and the paths.
    """
    from livepose.core.device import autocast, to_device

    cfg = cfg if isinstance(cfg, FitConfig) else FitConfig.from_mapping(cfg)
    device = next((p.device for p in model.parameters()), torch.device("cpu"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    rng = seed_everything(cfg.seed)
    params = [p for p in (parameters if parameters is not None else model.parameters()) if p.requires_grad]
    if not params:
        raise ConfigError("train: nothing to optimise (no trainable parameters)")
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler(device.type) if cfg.amp == "fp16" and device.type == "cuda" else None
    step = 0
    history_path = out / HISTORY_NAME
    ckpt_path = out / CHECKPOINT_NAME
    resumed_from = 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        try:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            if scaler is not None and "grad_scaler" in ckpt:
                scaler.load_state_dict(ckpt["grad_scaler"])
            step = resumed_from = int(ckpt["step"])
            _set_rng_state(rng, ckpt["rng"])
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as exc:
            raise DataFormatError(f"{ckpt_path}: the training checkpoint does not fit this model and optimiser "
                                  f"({type(exc).__name__}: {exc}); train into a new out_dir or set resume=false") from None
        _trim_history(history_path, resumed_from)  # the steps after the checkpoint are trained (and logged) again
    elif history_path.exists():
        history_path.unlink()

    def checkpoint() -> None:
        state = {"model": _on_cpu(model.state_dict()), "optimizer": _on_cpu(optimizer.state_dict()), "step": step,
                 "rng": _rng_state(rng)}
        if scaler is not None:
            state["grad_scaler"] = scaler.state_dict()
        save_checkpoint(state, ckpt_path)

    def log(record: dict) -> None:
        with history_path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")

    def run_validation() -> dict[str, float]:
        if validate is None:
            return {}
        was_training = model.training
        model.eval()
        with torch.no_grad():
            metrics = {k: float(v) for k, v in dict(validate(model)).items()}
        model.train(was_training)
        log({"step": step, "validation": metrics})
        return metrics

    start = time.monotonic()
    batches: Iterator[Any] = iter(make_batches("train", rng))
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {out.name}", leave=False, dynamic_ncols=True)
    last_loss = math.nan
    metrics: dict[str, float] = {}
    window: list[float] = []
    model.train()
    stopped_early = False
    try:
        while step < cfg.steps:
            batch = to_device(next(batches), device)
            with autocast(device, cfg.amp):
                result = loss_fn(model, batch)
            loss, extra = (result if isinstance(result, tuple) else (result, {}))
            loss = loss.float()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"train: loss became {float(loss.detach())} at step {step + 1}")
            optimizer.zero_grad(set_to_none=True)
            (scaler.scale(loss) if scaler is not None else loss).backward()
            lr_now = cfg.lr_at(step)
            for group in optimizer.param_groups:
                group["lr"] = lr_now
            if scaler is not None:
                scaler.unscale_(optimizer)
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            step += 1
            last_loss = float(loss.detach())
            window.append(last_loss)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last_loss:.4f}")
            if step % max(cfg.log_every, 1) == 0 or step == cfg.steps:
                log({"step": step, "loss": float(np.mean(window)), "seconds": round(time.monotonic() - start, 2), "lr": lr_now,
                     **{k: float(v) for k, v in extra.items()}})
                window = []
            if cfg.validate_every and step % cfg.validate_every == 0 and step < cfg.steps:
                metrics = run_validation()
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                checkpoint()
            if cfg.max_minutes and (time.monotonic() - start) > cfg.max_minutes * 60.0:
                stopped_early = True
                break
    finally:
        if bar is not None:
            bar.close()
    if cfg.bn_recalibration_batches and step > resumed_from:
        # a separate generator: the training batches after a resume stay those of one long run
        bn_rng = np.random.default_rng([cfg.seed, step])
        # the forwards draw torch / random numbers (dropout); the checkpoint after them must carry the state of
        # the training's last step, or a run stopped by max_minutes resumes on other draws than one long run
        before_recalibration = _rng_state(rng)
        if recalibrate is not None:
            recalibrate(model, cfg.bn_recalibration_batches, bn_rng)
        else:
            bn_batches = iter(make_batches("train", bn_rng))
            recalibrate_batchnorm(model, lambda: loss_fn(model, to_device(next(bn_batches), device)), cfg.bn_recalibration_batches)
        _set_rng_state(rng, before_recalibration)
        log({"step": step, "bn_recalibration_batches": cfg.bn_recalibration_batches})
    checkpoint()
    metrics = run_validation()
    final_path = out / FINAL_NAME
    state = _on_cpu(dict(final_state(model) if final_state is not None else model.state_dict()))
    _save_atomic(
        {"state_dict": state, "meta": {**dict(meta or {}), "steps": step, "final_loss": last_loss, "metrics": metrics,
                                       "stopped_early": stopped_early}},
        final_path,
    )
    return FitResult(step, last_loss, metrics, ckpt_path, final_path, time.monotonic() - start, resumed_from)
