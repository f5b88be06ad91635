"""The ``device`` setting: which torch device a run asks for.

:func:`resolve_device` turns ``cpu`` / ``cuda`` / ``cuda:N`` into a ``torch.device`` and
refuses anything else, and CUDA where torch sees no GPU; :func:`to_device` moves a batch
(tensors nested in dicts, lists and tuples) to it, and :func:`autocast` is the mixed
precision of ``optim.amp``. The training loop uses all three, so a recipe's code stays
device-agnostic: on the CPU they change nothing (no copies), which the tests check.
"""

from __future__ import annotations

import re
from typing import Any

from livepose.core.errors import ConfigError

__all__ = ["resolve_device", "to_device", "nested_leaves", "autocast", "AMP_MODES", "VALID_DEVICES"]

VALID_DEVICES = "cpu, cuda or cuda:N"
_CUDA = re.compile(r"^cuda(?::(\d+))?$")


def resolve_device(value: Any, key: str = "device"):  # -> torch.device
    """``torch.device`` for ``value``; ConfigError naming ``key`` for an unknown value or an absent GPU."""
    text = value if isinstance(value, str) else None
    if text is None or not (text == "cpu" or _CUDA.match(text)):
        raise ConfigError(f"{key}: expected {VALID_DEVICES}, got {value!r}")
    import torch

    if text == "cpu":
        return torch.device("cpu")
    index = _CUDA.match(text).group(1)
    if not torch.cuda.is_available():
        raise ConfigError(f"{key}={text}: torch sees no CUDA GPU on this machine (torch {torch.__version__}); use {key}=cpu")
    count = torch.cuda.device_count()
    if index is not None and int(index) >= count:
        raise ConfigError(f"{key}={text}: this machine has {count} CUDA device(s), numbered 0..{count - 1}")
    return torch.device(text)


def to_device(batch: Any, device: Any) -> Any:
    """``batch`` with every tensor in it (nested dicts, lists, tuples) on ``device``; other values unchanged.

    A tensor already there is returned as is (on the CPU nothing is copied).
    """
    import torch

    if isinstance(batch, torch.Tensor):
        target = torch.device(device)
        if batch.device == target:
            return batch
        # non_blocking only towards an accelerator: a non_blocking copy to the CPU returns before the data
        # has arrived (pinned memory), and a checkpoint written from it could hold a partial copy
        return batch.to(target, non_blocking=target.type != "cpu")
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, tuple) and hasattr(batch, "_fields"):  # a namedtuple
        return type(batch)(*(to_device(v, device) for v in batch))
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def nested_leaves(value: Any):
    """Every leaf of ``value`` (nested dicts, lists, tuples), in order: what :func:`to_device` would visit.

    Checks such as "a saved state holds no GPU tensor" walk a state with it.
    """
    if isinstance(value, dict):
        for v in value.values():
            yield from nested_leaves(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from nested_leaves(v)
    else:
        yield value


#: ``optim.amp``: off, or the autocast dtype (bf16 on CPUs and recent GPUs; fp16 with a gradient scaler on CUDA)
AMP_MODES = ("off", "bf16", "fp16")


def autocast(device: Any, mode: str):
    """A context manager: torch autocast in ``mode`` (``bf16`` | ``fp16``) on ``device``'s type, or nothing for ``off``."""
    import contextlib

    import torch

    if mode not in AMP_MODES:
        raise ConfigError(f"optim.amp: expected one of {', '.join(AMP_MODES)}, got {mode!r}")
    if mode == "off":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if mode == "bf16" else torch.float16
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)
