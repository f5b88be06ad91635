"""MNASNet (Tan et al. 2019) with torchvision's module layout, returning named stages.

torchvision cannot be used here, but the published DeepVideoMVS and NeuralRecon
checkpoints were made from ``torchvision.models.mnasnet1_0().layers``. This module
rebuilds that ``layers`` Sequential with the same 17 children, so a state dict keyed
``layers.N.*`` (torchvision) loads unchanged, and methods can slice ``model.layers``
exactly as the originals did (DVMVS: ``layers[0:8]``, ``[8]``, ``[9]``, ``[10:12]``,
``[12:14]``; NeuralRecon: ``layers[0:9]``, ``[9]``, ``[10]``).

``forward`` returns a dict of stage outputs. Stages (depth multiplier ``alpha=1.0``):

============  ==============  ========  ======  ================================
stage         layers slice    channels  stride  used by
============  ==============  ========  ======  ================================
``stage1``    ``[0:8]``       16        2       DVMVS ``layer1``
``stage2``    ``[8]``         24        4       DVMVS ``layer2``, NeuralRecon
``stage3``    ``[9]``         40        8       DVMVS ``layer3``, NeuralRecon
``stage4``    ``[10]``        80        16      NeuralRecon
``stage5``    ``[11]``        96        16      DVMVS ``layer4`` (= ``[10:12]``)
``stage6``    ``[12:14]``     320       32      DVMVS ``layer5``
``head``      ``[14:17]``     1280      32      ImageNet classifier input
============  ==============  ========  ======  ================================

``MNASNet(alpha).stage_channels`` gives the channels for other multipliers.
"""

from __future__ import annotations

from typing import Iterable, Optional

import torch
from torch import nn

__all__ = ["MNASNet", "STAGES", "stage_depths", "mnasnet_depths"]

#: torchvision's BatchNorm momentum for MNASNet (1 - 0.9997); kept so training matches.
BN_MOMENTUM = 1.0 - 0.9997

#: stage name -> (first layer index, last layer index + 1) in ``MNASNet.layers``.
STAGES: dict[str, tuple[int, int]] = {
    "stage1": (0, 8),
    "stage2": (8, 9),
    "stage3": (9, 10),
    "stage4": (10, 11),
    "stage5": (11, 12),
    "stage6": (12, 14),
    "head": (14, 17),
}

_STRIDES = {"stage1": 2, "stage2": 4, "stage3": 8, "stage4": 16, "stage5": 16, "stage6": 32, "head": 32}

# (kernel, stride, expansion, repeats) of the six inverted-residual stacks, layers[8..13].
_STACKS = [(3, 2, 3, 3), (5, 2, 3, 3), (5, 2, 6, 3), (3, 1, 6, 2), (5, 2, 6, 4), (3, 1, 6, 1)]


def _round_to_multiple_of(value: float, divisor: int = 8, round_up_bias: float = 0.9) -> int:
    """Round to a multiple of ``divisor`` without going below ``round_up_bias * value``."""
    new_value = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return new_value if new_value >= round_up_bias * value else new_value + divisor


def mnasnet_depths(alpha: float) -> list[int]:
    """The 8 channel counts of MNASNet for depth multiplier ``alpha`` (1.0: 32,16,24,40,80,96,192,320)."""
    base = [32, 16, 24, 40, 80, 96, 192, 320]
    return [_round_to_multiple_of(d * alpha, 8) for d in base]


def stage_depths(alpha: float) -> dict[str, int]:
    """Output channels of each named stage for depth multiplier ``alpha``."""
    d = mnasnet_depths(alpha)
    return {"stage1": d[1], "stage2": d[2], "stage3": d[3], "stage4": d[4], "stage5": d[5], "stage6": d[7], "head": 1280}


class _InvertedResidual(nn.Module):
    """Expand (1x1) -> depthwise (k x k, stride) -> project (1x1, linear); residual when shapes agree.

    Submodule ``layers`` holds the 8 children torchvision has (keys ``layers.0..7``).
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, stride: int, expansion: int) -> None:
        super().__init__()
        mid = in_ch * expansion
        self.apply_residual = in_ch == out_ch and stride == 1
        self.layers = nn.Sequential(
            nn.Conv2d(in_ch, mid, 1, bias=False),
            nn.BatchNorm2d(mid, momentum=BN_MOMENTUM),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, kernel_size, padding=kernel_size // 2, stride=stride, groups=mid, bias=False),
            nn.BatchNorm2d(mid, momentum=BN_MOMENTUM),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch, momentum=BN_MOMENTUM),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.layers(x)
        return out + x if self.apply_residual else out


def _stack(in_ch: int, out_ch: int, kernel_size: int, stride: int, expansion: int, repeats: int) -> nn.Sequential:
    blocks = [_InvertedResidual(in_ch, out_ch, kernel_size, stride, expansion)]
    blocks += [_InvertedResidual(out_ch, out_ch, kernel_size, 1, expansion) for _ in range(repeats - 1)]
    return nn.Sequential(*blocks)


class MNASNet(nn.Module):
    """MNASNet-``alpha`` feature extractor (no classifier), torchvision key layout.

    Args:
        alpha: depth multiplier; 1.0 is ``mnasnet1_0`` (what the official checkpoints use).
        include_head: build ``layers[14:17]`` (the 1x1 conv to 1280 channels). Methods that
            only need features leave it out; the stage table in the module docstring holds.
    """

    def __init__(self, alpha: float = 1.0, include_head: bool = False) -> None:
        super().__init__()
        if alpha <= 0:
            raise ValueError(f"MNASNet alpha must be > 0, got {alpha}")
        self.alpha = float(alpha)
        d = mnasnet_depths(alpha)
        layers: list[nn.Module] = [
            nn.Conv2d(3, d[0], 3, padding=1, stride=2, bias=False),
            nn.BatchNorm2d(d[0], momentum=BN_MOMENTUM),
            nn.ReLU(inplace=True),
            nn.Conv2d(d[0], d[0], 3, padding=1, stride=1, groups=d[0], bias=False),
            nn.BatchNorm2d(d[0], momentum=BN_MOMENTUM),
            nn.ReLU(inplace=True),
            nn.Conv2d(d[0], d[1], 1, padding=0, stride=1, bias=False),
            nn.BatchNorm2d(d[1], momentum=BN_MOMENTUM),
        ]
        in_ch = d[1]
        for out_ch, (k, s, e, r) in zip([d[2], d[3], d[4], d[5], d[6], d[7]], _STACKS):
            layers.append(_stack(in_ch, out_ch, k, s, e, r))
            in_ch = out_ch
        if include_head:
            layers += [nn.Conv2d(d[7], 1280, 1, bias=False), nn.BatchNorm2d(1280, momentum=BN_MOMENTUM), nn.ReLU(inplace=True)]
        self.layers = nn.Sequential(*layers)
        self.include_head = include_head
        self.stage_channels = stage_depths(alpha)
        self.stage_strides = dict(_STRIDES)

    def stage_modules(self, name: str) -> list[nn.Module]:
        """The children of ``layers`` that make up stage ``name`` (shared, not copied)."""
        if name not in STAGES:
            raise KeyError(f"unknown MNASNet stage {name!r}; stages: {', '.join(STAGES)}")
        start, stop = STAGES[name]
        if stop > len(self.layers):
            raise KeyError(f"stage {name!r} needs include_head=True")
        return list(self.layers)[start:stop]

    def forward(self, image: torch.Tensor, stages: Optional[Iterable[str]] = None) -> dict[str, torch.Tensor]:
        """Run the backbone and return the requested stage outputs.

        Args:
            image: (B, 3, H, W) normalised RGB (ImageNet mean/std); H, W multiples of 32.
            stages: names from :data:`STAGES`; default all stages that were built.
                Computation stops after the last requested stage.

        Returns:
            ``{stage: (B, C_stage, H / stride, W / stride)}`` in stage order.
        """
        available = [n for n in STAGES if STAGES[n][1] <= len(self.layers)]
        wanted = list(available if stages is None else stages)
        for name in wanted:
            if name not in available:
                raise KeyError(f"unknown or unbuilt MNASNet stage {name!r}; available: {', '.join(available)}")
        last = max(STAGES[n][1] for n in wanted) if wanted else 0
        out: dict[str, torch.Tensor] = {}
        x = image
        ends = {STAGES[n][1]: n for n in available}
        for i in range(last):
            x = self.layers[i](x)
            name = ends.get(i + 1)
            if name is not None and name in wanted:
                out[name] = x
        return {n: out[n] for n in available if n in out}
