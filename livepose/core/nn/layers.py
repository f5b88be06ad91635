"""Small conv/norm helpers shared by the learned methods.

The helpers build plain ``nn.Sequential`` stacks so that the state-dict keys of a
module made from them are ``<name>.0.weight`` (conv), ``<name>.1.*`` (norm), exactly
the layout the published DeepVideoMVS checkpoints use; that is WHY they are not
wrapped in classes of their own.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = [
    "conv_bn_relu",
    "conv_only",
    "sigmoid_head",
    "count_parameters",
    "state_dict_mismatches",
    "load_state_dict_reporting",
    "as_tuple",
]


def conv_bn_relu(in_ch: int, out_ch: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    """``Conv2d(bias=False) -> BatchNorm2d -> ReLU`` with 'same' padding (keys ``0.*``, ``1.*``)."""
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel_size, stride=stride, padding=(kernel_size - 1) // 2, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
    )


def conv_only(in_ch: int, out_ch: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    """A bias-free 'same'-padded ``Conv2d`` inside a Sequential (key ``0.weight``)."""
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel_size, stride=stride, padding=(kernel_size - 1) // 2, bias=False))


def sigmoid_head(in_ch: int, kernel_size: int = 3) -> nn.Sequential:
    """``Conv2d(in_ch -> 1, bias=True) -> Sigmoid``: a per-pixel value in (0, 1)."""
    return nn.Sequential(nn.Conv2d(in_ch, 1, kernel_size, padding=(kernel_size - 1) // 2), nn.Sigmoid())


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters (buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def state_dict_mismatches(module: nn.Module, state: dict) -> list[str]:
    """Human-readable differences between ``module.state_dict()`` and ``state``.

    One line per missing key, unexpected key and shape mismatch, each naming the key,
    so a user who points livepose at the wrong file learns exactly what differs.
    """
    own = module.state_dict()
    problems: list[str] = []
    for key in own:
        if key not in state:
            problems.append(f"missing key {key!r} (expected shape {tuple(own[key].shape)})")
        elif tuple(own[key].shape) != tuple(torch.as_tensor(state[key]).shape):
            problems.append(
                f"shape mismatch for {key!r}: file has {tuple(torch.as_tensor(state[key]).shape)}, "
                f"model expects {tuple(own[key].shape)}"
            )
    for key in state:
        if key not in own:
            problems.append(f"unexpected key {key!r} (shape {tuple(torch.as_tensor(state[key]).shape)})")
    return problems


def load_state_dict_reporting(module: nn.Module, state: dict, source: str = "state dict") -> None:
    """Strictly load ``state`` into ``module``; on any mismatch raise one error listing all.

    Raises :class:`livepose.core.errors.DataFormatError` naming ``source`` and every key.
    """
    from livepose.core.errors import DataFormatError

    if not isinstance(state, dict):
        raise DataFormatError(f"{source}: expected a state dict (mapping of tensors), got {type(state).__name__}")
    problems = state_dict_mismatches(module, state)
    if problems:
        shown = "\n  ".join(problems[:40])
        more = f"\n  ... and {len(problems) - 40} more" if len(problems) > 40 else ""
        raise DataFormatError(
            f"{source} does not match {type(module).__name__} ({len(problems)} problems):\n  {shown}{more}"
        )
    module.load_state_dict(state, strict=True)


def as_tuple(values: Sequence[int] | int, n: int) -> tuple[int, ...]:
    """``values`` as an n-tuple (a scalar is repeated)."""
    if isinstance(values, int):
        return (values,) * n
    out = tuple(int(v) for v in values)
    if len(out) != n:
        raise ValueError(f"expected {n} values, got {len(out)}: {out}")
    return out
