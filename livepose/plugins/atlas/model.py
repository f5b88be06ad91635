"""The Atlas network (Murez et al. 2020), re-written so every width and depth is a knob.

Pieces, named so that the module tree matches the official Lightning checkpoint
(``backbone2d.0`` ResNet+FPN, ``backbone2d.1`` the FPN collapse, ``backbone3d``,
``heads3d.heads.0``); :mod:`livepose.plugins.atlas.checkpoint` maps the official keys:

- :class:`ResNetFPN`: a ResNet-50 (torchvision key names, detectron2 stride placement)
  and a detectron2-style FPN (``fpn_lateral{2..5}``, ``fpn_output{2..5}``, sum fusion).
- :class:`FPNFeature`: collapses p2..p5 to one ``C``-channel map at stride 4.
- :class:`EncoderDecoder`: the dense 3D U-Net over the averaged feature volume.
- :class:`TSDFHeads`: a TSDF per decoder scale with coarse-to-fine sparsification.

TSDF sign follows livepose (positive in front of the surface), the opposite of the
original code; the checkpoint loader negates the official head weights (tanh is odd, so
this flips the prediction exactly).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from livepose.core.errors import ConfigError
from livepose.core.nn.resnet import ResNet

# Atlas normalises RGB 0..255 with detectron2's BGR means and unit std (its released
# model was trained that way, see METHODS.md 1.1); kept for checkpoint compatibility.
PIXEL_MEAN = (103.53, 116.28, 123.675)
PIXEL_STD = (1.0, 1.0, 1.0)
TSDF_SCALE = 1.05  # tanh(.) * 1.05: Atlas's label smoothing
SPARSE_THRESHOLD = 0.99


@dataclass
class AtlasConfig:
    """Architecture and geometry of one Atlas network (the official values are defaults).

    Attributes:
        backbone_width: ResNet stem channels (64 = ResNet-50).
        backbone_layers: bottleneck blocks per ResNet stage ((3, 4, 6, 3) = ResNet-50).
        stride_in_1x1: detectron2 stride placement, as the official backbone uses.
        fpn_channels: FPN output channels (256).
        channels: 3D channels per encoder level; ``channels[0]`` is also the 2D feature
            width that is back-projected (32).
        layers_down: residual blocks per encoder level.
        layers_up: residual blocks per decoder level (coarse to fine).
        voxel_size: finest voxel edge in metres (0.04); the heads run at
            ``voxel_size * 2**k`` for the decoder levels (16, 8, 4 cm by default).
        image_size: (width, height) the images are resized to; multiples of 32.
        max_depth: rays are back-projected up to this camera depth in metres (the
            original fills its fixed volume; a sparse grid needs a bound).
    """

    backbone_width: int = 64
    backbone_layers: Sequence[int] = (3, 4, 6, 3)
    stride_in_1x1: bool = True
    fpn_channels: int = 256
    channels: Sequence[int] = (32, 64, 128, 256)
    layers_down: Sequence[int] = (1, 2, 3, 4)
    layers_up: Sequence[int] = (3, 2, 1)
    voxel_size: float = 0.04
    image_size: Sequence[int] = (640, 480)
    max_depth: float = 3.0

    def __post_init__(self) -> None:
        self.backbone_layers = tuple(int(v) for v in self.backbone_layers)
        self.channels = tuple(int(v) for v in self.channels)
        self.layers_down = tuple(int(v) for v in self.layers_down)
        self.layers_up = tuple(int(v) for v in self.layers_up)
        self.image_size = tuple(int(v) for v in self.image_size)
        if len(self.channels) < 2:
            raise ConfigError(f"method.model.channels: expected at least 2 levels, got {list(self.channels)}")
        if len(self.layers_down) != len(self.channels):
            raise ConfigError(
                f"method.model.layers_down: expected {len(self.channels)} entries (one per level of "
                f"channels={list(self.channels)}), got {list(self.layers_down)}"
            )
        if len(self.layers_up) != len(self.channels) - 1:
            raise ConfigError(
                f"method.model.layers_up: expected {len(self.channels) - 1} entries, got {list(self.layers_up)}"
            )
        if len(self.image_size) != 2 or any(v <= 0 or v % 32 for v in self.image_size):
            raise ConfigError(f"method.model.image_size: expected [width, height], multiples of 32, got {list(self.image_size)}")
        if not self.voxel_size > 0:
            raise ConfigError(f"method.model.voxel_size: expected a positive size in metres, got {self.voxel_size}")
        if not self.max_depth > 0:
            raise ConfigError(f"method.model.max_depth: expected a positive depth in metres, got {self.max_depth}")

    @property
    def feature_channels(self) -> int:
        return self.channels[0]

    @property
    def n_scales(self) -> int:
        """Number of TSDF heads (decoder levels)."""
        return len(self.channels) - 1

    @property
    def divisor(self) -> int:
        """Volume dims must be multiples of this (one halving per encoder level)."""
        return 2 ** (len(self.channels) - 1)

    def head_voxel_sizes(self) -> list[float]:
        """Voxel edge (m) of each head, coarse to fine."""
        return [self.voxel_size * 2 ** (self.n_scales - 1 - i) for i in range(self.n_scales)]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_mapping(cls, cfg: Optional[Mapping[str, Any]]) -> "AtlasConfig":
        """Build from a config node, naming any unknown field."""
        cfg = dict(cfg or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ConfigError(f"method.model: unknown field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**cfg)


#: The reduced model that livepose trains on 2 CPU cores and ships as the default
#: weights (docs/atlas.md): same pieces, narrower and shallower, 8 cm finest voxels.
REDUCED_MODEL = dict(
    backbone_width=8,
    backbone_layers=(1, 1, 1, 1),
    fpn_channels=32,
    channels=(8, 16, 32, 32),
    layers_down=(1, 1, 1, 1),
    layers_up=(1, 1, 1),
    image_size=(256, 192),
    voxel_size=0.08,
    max_depth=3.0,
)


# ----------------------------------------------------------------------------- 2D


class ConvNorm2d(nn.Conv2d):
    """3x3 conv + BatchNorm (kept as ``.norm``, as detectron2 does) + ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm(super().forward(x)))


class ResNetFPN(nn.Module):
    """ResNet bottom-up path plus a detectron2-style top-down FPN (sum fusion).

    Returns p2..p5 (strides 4..32), each with ``fpn_channels`` channels.
    """

    def __init__(self, cfg: AtlasConfig) -> None:
        super().__init__()
        self.bottom_up = ResNet(cfg.backbone_layers, width=cfg.backbone_width, stride_in_1x1=cfg.stride_in_1x1)
        for level, c_in in zip(range(2, 6), self.bottom_up.out_channels):
            setattr(self, f"fpn_lateral{level}", nn.Conv2d(c_in, cfg.fpn_channels, 1))
            setattr(self, f"fpn_output{level}", nn.Conv2d(cfg.fpn_channels, cfg.fpn_channels, 3, padding=1))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x: (B, 3, H, W) -> [p2 (B, F, H/4, W/4), p3, p4, p5 (B, F, H/32, W/32)]."""
        feats = self.bottom_up(x)
        prev = self.fpn_lateral5(feats[3])
        outs = [self.fpn_output5(prev)]
        for level in (4, 3, 2):
            lateral = getattr(self, f"fpn_lateral{level}")(feats[level - 2])
            prev = lateral + F.interpolate(prev, size=lateral.shape[-2:], mode="nearest")
            outs.insert(0, getattr(self, f"fpn_output{level}")(prev))
        return outs


class FPNFeature(nn.Module):
    """Collapse p2..p5 into one map at stride 4: per level ``max(1, log2(s) - 2)``
    conv blocks, each followed by a x2 bilinear upsample unless the level is stride 4."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        for level in range(2, 6):
            ops: list[nn.Module] = []
            for k in range(max(1, level - 2)):
                ops.append(ConvNorm2d(in_channels if k == 0 else out_channels, out_channels))
                if level != 2:
                    ops.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
            setattr(self, f"p{level}", nn.Sequential(*ops))

    def forward(self, pyramid: Sequence[torch.Tensor]) -> torch.Tensor:
        """pyramid: [p2..p5] -> (B, C, H/4, W/4)."""
        out = self.p2(pyramid[0])
        for level, p in zip((3, 4, 5), pyramid[1:]):
            out = out + getattr(self, f"p{level}")(p)
        return out


# ----------------------------------------------------------------------------- 3D


class BasicBlock3d(nn.Module):
    """Two 3x3x3 convs with BN and a residual; the last BN starts at zero (identity)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm3d(channels)
        self.conv2 = nn.Conv3d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm3d(channels)
        nn.init.zeros_(self.bn2.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + x)


class ConditionalProjection(nn.Module):
    """1x1x1 conv + BN + ReLU on an encoder skip feature."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, 1, bias=False)
        self.norm = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm(self.conv(x)))


class EncoderDecoder(nn.Module):
    """Atlas's 3D U-Net: strided-conv encoder, trilinear-upsampling decoder with averaged skips.

    ``layers_down.i`` is [Conv3d s2, BN, Dropout, ReLU, blocks...] for i > 0 (index
    layout as in the original, so checkpoint keys line up).
    """

    def __init__(self, cfg: AtlasConfig) -> None:
        super().__init__()
        ch = list(cfg.channels)
        self.layers_down = nn.ModuleList([nn.Sequential(*[BasicBlock3d(ch[0]) for _ in range(cfg.layers_down[0])])])
        proj = [ConditionalProjection(ch[0], ch[0])]
        for i in range(1, len(ch)):
            ops: list[nn.Module] = [
                nn.Conv3d(ch[i - 1], ch[i], 3, stride=2, padding=1, bias=False),
                nn.BatchNorm3d(ch[i]),
                nn.Dropout(0.0),
                nn.ReLU(inplace=True),
            ]
            ops += [BasicBlock3d(ch[i]) for _ in range(cfg.layers_down[i])]
            self.layers_down.append(nn.Sequential(*ops))
            if i < len(ch) - 1:
                proj.append(ConditionalProjection(ch[i], ch[i]))
        self.proj = nn.ModuleList(proj[::-1])
        rev = ch[::-1]
        self.layers_up_conv = nn.ModuleList(nn.Conv3d(rev[i - 1], rev[i], 1, bias=False) for i in range(1, len(rev)))
        self.layers_up_res = nn.ModuleList(
            nn.Sequential(*[BasicBlock3d(rev[i]) for _ in range(cfg.layers_up[i - 1])]) for i in range(1, len(rev))
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x: (B, C0, X, Y, Z), dims multiples of ``2**(levels-1)`` -> decoder outputs,
        coarse to fine: [(B, C_{L-2}, X/2**(L-2), ...), ..., (B, C0, X, Y, Z)]."""
        skips = []
        for layer in self.layers_down:
            x = layer(x)
            skips.append(x)
        skips = skips[:-1][::-1]
        outs = []
        for up_conv, up_res, proj, skip in zip(self.layers_up_conv, self.layers_up_res, self.proj, skips):
            x = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
            x = up_conv(x)
            x = (x + proj(skip)) / 2.0
            x = up_res(x)
            outs.append(x)
        return outs


class TSDFHead(nn.Module):
    """A 1x1x1 conv to one TSDF channel per scale, ``tanh * 1.05``, coarse-to-fine sparsified."""

    def __init__(self, channels_coarse_to_fine: Sequence[int]) -> None:
        super().__init__()
        self.decoders = nn.ModuleList(nn.Conv3d(c, 1, 1, bias=False) for c in channels_coarse_to_fine)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """feats coarse to fine -> TSDFs (B, 1, X_k, Y_k, Z_k), coarse to fine.

        At each finer scale, voxels whose (nearest-upsampled) coarser prediction is
        confidently empty or solid (|tsdf| >= 0.99) are overwritten with
        ``sign(prev) * 0.999`` (Atlas's ``LOSS_SPLIT='pred'`` sparsification).
        """
        outs: list[torch.Tensor] = []
        for i, (dec, x) in enumerate(zip(self.decoders, feats)):
            tsdf = torch.tanh(dec(x)) * TSDF_SCALE
            if i > 0:
                prev = F.interpolate(outs[-1], size=tsdf.shape[-3:], mode="nearest")
                far = prev.abs() >= SPARSE_THRESHOLD
                tsdf = torch.where(far, torch.sign(prev) * 0.999, tsdf)
            outs.append(tsdf)
        return outs


class TSDFHeads(nn.Module):
    """Holder so that keys read ``heads3d.heads.0.decoders.k`` as in the original."""

    def __init__(self, channels_coarse_to_fine: Sequence[int]) -> None:
        super().__init__()
        self.heads = nn.ModuleList([TSDFHead(channels_coarse_to_fine)])

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        return self.heads[0](feats)


class AtlasNet(nn.Module):
    """The whole network; the back-projection between the 2D and 3D halves lives in
    :mod:`livepose.plugins.atlas.volume` because livepose accumulates it sparsely."""

    def __init__(self, cfg: AtlasConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone2d = nn.Sequential(ResNetFPN(cfg), FPNFeature(cfg.fpn_channels, cfg.feature_channels))
        self.backbone3d = EncoderDecoder(cfg)
        self.heads3d = TSDFHeads(list(cfg.channels[:-1])[::-1])
        self.register_buffer("pixel_mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)

    def features2d(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) float RGB 0..255 at ``cfg.image_size`` -> (B, C, H/4, W/4)."""
        x = (images - self.pixel_mean) / self.pixel_std
        return self.backbone2d(x)

    def forward3d(self, volume: torch.Tensor) -> list[torch.Tensor]:
        """volume: (B, C, X, Y, Z) averaged features -> TSDFs coarse to fine."""
        return self.heads3d(self.backbone3d(volume))

    def receptive_radius_voxels(self) -> int:
        """Theoretical receptive-field radius of the finest output, in finest voxels.

        Used to size how far a change in the feature volume can reach the prediction.
        """
        cfg = self.cfg
        r = 2 * cfg.layers_down[0]
        for i in range(1, len(cfg.channels)):
            r += 2 ** (i - 1) + 2 * cfg.layers_down[i] * 2**i
        for j, n in enumerate(cfg.layers_up):
            level = len(cfg.channels) - 2 - j
            r += 2**level + 2 * n * 2**level
        return int(r)


def count_parameters(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


def log_transform(x: torch.Tensor, shift: float = 1.0) -> torch.Tensor:
    """sign(x) * log(1 + |x| / shift): Atlas's loss space, emphasising values near 0."""
    return torch.sign(x) * torch.log(1.0 + x.abs() / shift)


def tsdf_loss(
    preds: Sequence[torch.Tensor],
    targets: Sequence[torch.Tensor],
    observed: Sequence[torch.Tensor],
    balance: bool = False,
    valid: Optional[Sequence[torch.Tensor]] = None,
) -> tuple[torch.Tensor, list[float]]:
    """Atlas's multi-scale loss: L1 on log-TSDF over observed voxels and fully unobserved
    z-columns, at finer scales only where the coarser prediction is not sparsified away.

    preds/targets: (B, 1, X_k, Y_k, Z_k) coarse to fine, livepose sign; observed: bool of
    the same shapes (the original reads "observed" off its sign convention, target < 1;
    in livepose's sign unobserved is -1, like solid, so it is passed in). Targets of
    unobserved voxels must be -1 (behind), as the original's +1 in its sign: the z-column
    rule trains them, and +1 would teach "free space behind every wall".
    ``balance``: average the mean over the truncation band (|target| < 1) and the mean
    over the rest, instead of one mean over all voxels. Free space outnumbers the band
    by far; in a few hundred CPU steps the plain mean teaches "everything is empty"
    (and the coarse head then sparsifies every finer voxel away), so the reduced model
    trains with it on (a livepose deviation; the original trains with it off).
    ``valid``: optional bool masks ANDed in last (livepose: voxels that got features).
    Returns the summed loss and the per-scale values.
    """
    total = preds[0].new_zeros(())
    per_scale: list[float] = []
    prev_pred = None
    for i, (pred, trgt, obs) in enumerate(zip(preds, targets, observed)):
        mask = obs | (~obs).all(dim=-1, keepdim=True)
        if valid is not None:
            mask = mask & valid[i]
        if prev_pred is not None:
            keep = F.interpolate(prev_pred.detach(), size=pred.shape[-3:], mode="nearest").abs() < SPARSE_THRESHOLD
            mask = mask & keep
        err = (log_transform(pred) - log_transform(trgt)).abs()
        if balance:
            band = mask & (trgt.abs() < 1)
            rest = mask & ~band
            parts = [err[m].mean() for m in (band, rest) if m.any()]
            loss = sum(parts) / len(parts) if parts else pred.sum() * 0.0
        else:
            loss = err[mask].mean() if mask.any() else pred.sum() * 0.0
        total = total + loss
        per_scale.append(float(loss.detach()))
        prev_pred = pred
    return total, per_scale


def round_up(value: float, multiple: int) -> int:
    return int(math.ceil(value / multiple) * multiple)
