"""ResNet (bottleneck) backbones with torchvision's ``state_dict`` key names.

torchvision cannot be used here, so learned methods that want a ResNet build it from
this module; keeping torchvision's names (``conv1``, ``bn1``, ``layer1`` ..
``layer4``, ``layerN.M.conv1/bn1/conv2/bn2/conv3/bn3/downsample.0/1``) means an
ImageNet ``resnet50`` state dict loads with ``load_state_dict`` unchanged.

Two knobs that torchvision lacks, both needed to reproduce other code bases:

- ``width``: the stem width (64 in ResNet-50); all stages scale with it, so a tiny
  network with the same key layout trains on a CPU.
- ``stride_in_1x1``: put a stage's stride on the first 1x1 conv (detectron2 / the
  original MSRA models, as Atlas uses) instead of on the 3x3 conv (torchvision).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = ["Bottleneck", "ResNet", "resnet50"]


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3, 1x1 expand (x4), with a projected shortcut when shapes change."""

    expansion = 4

    def __init__(self, in_channels: int, mid_channels: int, stride: int = 1, stride_in_1x1: bool = False) -> None:
        super().__init__()
        out_channels = mid_channels * self.expansion
        stride_1x1, stride_3x3 = (stride, 1) if stride_in_1x1 else (1, stride)
        self.conv1 = nn.Conv2d(in_channels, mid_channels, 1, stride=stride_1x1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid_channels)
        self.conv2 = nn.Conv2d(mid_channels, mid_channels, 3, stride=stride_3x3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(mid_channels)
        self.conv3 = nn.Conv2d(mid_channels, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """A bottleneck ResNet that returns the four stage outputs (strides 4, 8, 16, 32).

    Args:
        layers: blocks per stage, (3, 4, 6, 3) for ResNet-50.
        width: stem channels (64 for ResNet-50); stage ``i`` has ``width * 2**i`` mid
            channels and ``4 * width * 2**i`` output channels.
        stride_in_1x1: detectron2-style stride placement (see the module docstring).
    """

    def __init__(self, layers: Sequence[int] = (3, 4, 6, 3), width: int = 64, stride_in_1x1: bool = False) -> None:
        super().__init__()
        if len(layers) != 4 or any(int(n) < 1 for n in layers):
            raise ValueError(f"ResNet layers: expected four positive block counts, got {list(layers)}")
        if int(width) < 1:
            raise ValueError(f"ResNet width: expected a positive channel count, got {width}")
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_channels = width
        self.out_channels: list[int] = []
        for i, n_blocks in enumerate(layers):
            mid = width * 2**i
            blocks = []
            for b in range(int(n_blocks)):
                stride = 2 if (b == 0 and i > 0) else 1
                blocks.append(Bottleneck(in_channels, mid, stride=stride, stride_in_1x1=stride_in_1x1))
                in_channels = mid * Bottleneck.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(in_channels)
        self.strides = [4, 8, 16, 32]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x: (B, 3, H, W) normalised image -> [c2 (B, 4w, H/4, W/4), c3, c4, c5 (B, 32w, H/32, W/32)]."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
            outs.append(x)
        return outs


def resnet50(width: int = 64, stride_in_1x1: bool = False) -> ResNet:
    """ResNet-50 (3, 4, 6, 3 bottlenecks); ``width=64`` is the standard network."""
    return ResNet((3, 4, 6, 3), width=width, stride_in_1x1=stride_in_1x1)
