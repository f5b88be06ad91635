"""NeuralRecon's 2D backbone: MNASNet stages with a small top-down FPN.

The module names (``conv0/conv1/conv2``, ``out1..3``, ``inner1/2``) are the original's,
so that its checkpoint keys ``backbone2d.*`` map one to one (see ``checkpoint.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from livepose.core.nn.mnasnet import MNASNet, mnasnet_depths

__all__ = ["MnasMulti", "normalise_image", "PIXEL_MEAN"]

#: the original normalises RGB 0..255 with these (Caffe BGR) means and std 1; kept so
#: that the official weights see what they were trained on.
PIXEL_MEAN = (103.53, 116.28, 123.675)


def normalise_image(images: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float, mean subtracted (std 1)."""
    x = images.permute(0, 3, 1, 2).float()
    mean = torch.tensor(PIXEL_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return x - mean


class MnasMulti(nn.Module):
    """Features at strides 4, 8, 16 (24, 40, 80 channels for alpha 1.0).

    Args:
        alpha: MNASNet depth multiplier (1.0 = the original's ``mnasnet1_0``).
    """

    def __init__(self, alpha: float = 1.0) -> None:
        super().__init__()
        layers = list(MNASNet(alpha).layers)
        d = mnasnet_depths(alpha)
        self.conv0 = nn.Sequential(*layers[0:9])
        self.conv1 = nn.Sequential(layers[9])
        self.conv2 = nn.Sequential(layers[10])
        self.out1 = nn.Conv2d(d[4], d[4], 1, bias=False)
        self.inner1 = nn.Conv2d(d[3], d[4], 1, bias=True)
        self.inner2 = nn.Conv2d(d[2], d[4], 1, bias=True)
        self.out2 = nn.Conv2d(d[4], d[3], 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(d[4], d[2], 3, padding=1, bias=False)
        #: channels of the returned maps, finest first
        self.out_channels = [d[2], d[3], d[4]]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(N, 3, H, W) normalised images, H and W multiples of 16 ->
        [(N, c0, H/4, W/4), (N, c1, H/8, W/8), (N, c2, H/16, W/16)]."""
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        o1 = self.out1(c2)
        top = F.interpolate(c2, scale_factor=2, mode="nearest") + self.inner1(c1)
        o2 = self.out2(top)
        top = F.interpolate(top, scale_factor=2, mode="nearest") + self.inner2(c0)
        o3 = self.out3(top)
        return [o3, o2, o1]
