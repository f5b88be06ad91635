"""Feature pyramid network (Lin et al. 2017) with torchvision's legacy key layout.

DeepVideoMVS shrinks its MNASNet stages to 32 channels with torchvision's
``FeaturePyramidNetwork``; its published ``1_feature_pyramid`` file keys the weights
``fpn.inner_blocks.i.weight`` / ``fpn.layer_blocks.i.weight`` (torchvision < 0.13,
a bare Conv2d per level). :class:`FeaturePyramid` keeps that layout so the file loads
strictly; :func:`upgrade_fpn_keys` maps newer torchvision names (``inner_blocks.i.0.*``)
onto it.
"""

from __future__ import annotations

import re
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["FeaturePyramid", "FeatureShrinker", "upgrade_fpn_keys"]


class FeaturePyramid(nn.Module):
    """Top-down pyramid: 1x1 lateral convs, nearest upsampling + sum, 3x3 output convs.

    Args:
        in_channels: channels of the input maps, finest first.
        out_channels: channels of every output map.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        if not in_channels:
            raise ValueError("FeaturePyramid needs at least one input level")
        self.inner_blocks = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.layer_blocks = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        for m in self.modules():  # torchvision's init, so fresh models train alike
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.constant_(m.bias, 0)

    def forward(self, features: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """``features``: (B, C_i, H_i, W_i) maps, finest first -> (B, out, H_i, W_i) maps, finest first."""
        if len(features) != len(self.inner_blocks):
            raise ValueError(f"FeaturePyramid expects {len(self.inner_blocks)} levels, got {len(features)}")
        last = self.inner_blocks[-1](features[-1])
        results = [self.layer_blocks[-1](last)]
        for idx in range(len(features) - 2, -1, -1):
            lateral = self.inner_blocks[idx](features[idx])
            last = lateral + F.interpolate(last, size=lateral.shape[-2:], mode="nearest")
            results.insert(0, self.layer_blocks[idx](last))
        return results


class FeatureShrinker(nn.Module):
    """DVMVS's feature shrinker: a :class:`FeaturePyramid` under the attribute ``fpn``.

    Defaults (16, 24, 40, 96, 320) -> 32 match the official ``1_feature_pyramid`` file.
    ``forward`` returns the 4 finest levels (half, quarter, 1/8, 1/16 of the image), as
    the original drops the 1/32 level.
    """

    def __init__(self, in_channels: Sequence[int] = (16, 24, 40, 96, 320), out_channels: int = 32) -> None:
        super().__init__()
        self.in_channels = tuple(int(c) for c in in_channels)
        self.out_channels = int(out_channels)
        self.fpn = FeaturePyramid(self.in_channels, self.out_channels)

    def forward(self, *features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """5 maps (B, C_i, H/2^(i+1), W/2^(i+1)) -> 4 maps (B, out, H/2^(i+1), W/2^(i+1)), i = 0..3."""
        return tuple(self.fpn(list(features))[:-1])


_MODERN = re.compile(r"^(.*(?:inner_blocks|layer_blocks)\.\d+)\.0\.(weight|bias)$")


def upgrade_fpn_keys(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename torchvision >= 0.13 FPN keys (``inner_blocks.i.0.weight``) to the legacy layout."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        m = _MODERN.match(key)
        out[f"{m.group(1)}.{m.group(2)}" if m else key] = value
    return out
