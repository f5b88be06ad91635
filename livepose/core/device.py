"""The ``device`` setting: which torch device a run asks for.

One function, so that the GPU path (when a method gains one) reads the setting in one
place: :func:`resolve_device` turns ``cpu`` / ``cuda`` / ``cuda:N`` into a
``torch.device`` and refuses anything else, and CUDA where torch sees no GPU.
"""

from __future__ import annotations

import re
from typing import Any

from livepose.core.errors import ConfigError

__all__ = ["resolve_device", "VALID_DEVICES"]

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
