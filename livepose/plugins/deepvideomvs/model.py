"""DeepVideoMVS's two networks (Duzceker et al. CVPR 2021) with the original's module trees.

:class:`FusionNet` has five modules, each matching one official weight file when the
widths are the defaults (:class:`FusionNetWidths`):

=====  ==========================  ========================================
file   attribute                   what it does
=====  ==========================  ========================================
0      ``feature_extractor``       MNASNet stages at 1/2 .. 1/32
1      ``feature_shrinker``        FPN to 32 channels at 1/2 .. 1/16
2      ``cost_volume_encoder``     cost volume + features -> skips, bottleneck
3      ``lstm_fusion``             ConvLSTM (layer norm, CELU) at 1/32
4      ``cost_volume_decoder``     multi-scale sigmoid inverse-depth heads
=====  ==========================  ========================================

:class:`PairNet` (the original's "pairnet") is the same network without the ConvLSTM: the
decoder reads the encoder's bottleneck directly, so a keyframe's depth depends on its
reference and measurement frames alone. Its four modules are the very classes above
(files ``0_feature_extractor``, ``1_feature_pyramid``, ``2_encoder``, ``3_decoder``), so the
shared modules of one network load into the other (``method.train.init``).

Smaller widths (``mnasnet_alpha``, ``fpn_channels``, ``hyper_channels``, ``n_planes``)
give the same graph with fewer channels, so a reduced model trains on a laptop CPU; both
networks take the same widths.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from livepose.core.nn.fpn import FeatureShrinker
from livepose.core.nn.layers import conv_bn_relu, conv_only, sigmoid_head
from livepose.core.nn.mnasnet import MNASNet

from .geometry import depth_planes, fused_cost_volume, splat_previous_depth, warp_by_depth

__all__ = [
    "FusionNetWidths",
    "FeatureExtractor",
    "CostVolumeEncoder",
    "LayerNormConvLSTMCell",
    "LSTMFusion",
    "CostVolumeDecoder",
    "FusionNet",
    "PairNet",
    "NETWORKS",
    "build_network",
    "MODULE_FILES",
    "PAIR_MODULE_FILES",
    "SHARED_MODULES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]

#: official weight file name -> FusionNet attribute, in loading order.
MODULE_FILES: dict[str, str] = {
    "0_feature_extractor": "feature_extractor",
    "1_feature_pyramid": "feature_shrinker",
    "2_encoder": "cost_volume_encoder",
    "3_lstm_fusion": "lstm_fusion",
    "4_decoder": "cost_volume_decoder",
}

#: the pair network's official weight files -> PairNet attribute (no LSTM; the decoder is file 3).
PAIR_MODULE_FILES: dict[str, str] = {
    "0_feature_extractor": "feature_extractor",
    "1_feature_pyramid": "feature_shrinker",
    "2_encoder": "cost_volume_encoder",
    "3_decoder": "cost_volume_decoder",
}

#: the modules both networks have (same classes, same shapes at the same widths)
SHARED_MODULES = ("feature_extractor", "feature_shrinker", "cost_volume_encoder", "cost_volume_decoder")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class FusionNetWidths:
    """Sizes of FusionNet. The defaults are the published architecture.

    Attributes:
        mnasnet_alpha: MNASNet depth multiplier (1.0 official).
        fpn_channels: feature-shrinker output channels (32).
        hyper_channels: base width of encoder/decoder; the bottleneck and LSTM have 16x (32).
        n_planes: depth hypotheses of the cost volume (64).
        min_depth, max_depth: plane range and sigmoid-to-inverse-depth range, metres.
    """

    mnasnet_alpha: float = 1.0
    fpn_channels: int = 32
    hyper_channels: int = 32
    n_planes: int = 64
    min_depth: float = 0.25
    max_depth: float = 20.0

    @classmethod
    def from_mapping(cls, values: Optional[Mapping[str, Any]], key: str = "method.model") -> "FusionNetWidths":
        """Build from a config mapping; unknown keys and bad values are errors naming ``key`` (the config node)."""
        from livepose.core.errors import ConfigError

        values = dict(values or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"{key}: unknown key(s) {unknown}; expected some of {sorted(names)}")
        try:
            widths = cls(**{k: type(getattr(cls, k))(v) for k, v in values.items()})
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{key}: bad value: {exc}") from exc
        for name in ("fpn_channels", "hyper_channels", "n_planes"):
            if getattr(widths, name) < 1 or (name == "n_planes" and widths.n_planes < 2):
                raise ConfigError(f"{key}.{name} must be positive (n_planes >= 2), got {getattr(widths, name)}")
        if not 0 < widths.min_depth < widths.max_depth:
            raise ConfigError(f"{key}: need 0 < min_depth < max_depth, got {widths.min_depth}, {widths.max_depth}")
        if widths.mnasnet_alpha <= 0:
            raise ConfigError(f"{key}.mnasnet_alpha must be > 0, got {widths.mnasnet_alpha}")
        return widths

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class FeatureExtractor(nn.Module):
    """MNASNet split into DVMVS's ``layer1..layer5`` (strides 2, 4, 8, 16, 32)."""

    def __init__(self, alpha: float = 1.0) -> None:
        super().__init__()
        net = MNASNet(alpha=alpha)
        self.layer1 = nn.Sequential(*net.stage_modules("stage1"))
        self.layer2 = nn.Sequential(*net.stage_modules("stage2"))
        self.layer3 = nn.Sequential(*net.stage_modules("stage3"))
        self.layer4 = nn.Sequential(*(net.stage_modules("stage4") + net.stage_modules("stage5")))
        self.layer5 = nn.Sequential(*net.stage_modules("stage6"))
        ch = net.stage_channels
        self.out_channels = (ch["stage1"], ch["stage2"], ch["stage3"], ch["stage5"], ch["stage6"])

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(B, 3, H, W) normalised RGB -> 5 maps (B, C_i, H / 2^(i+1), W / 2^(i+1))."""
        x1 = self.layer1(image)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x5 = self.layer5(x4)
        return x1, x2, x3, x4, x5


class _StandardLayer(nn.Module):
    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(channels, channels, kernel_size)
        self.conv2 = conv_bn_relu(channels, channels, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x))


class _EncoderBlock(nn.Module):
    """Strided conv (halves H, W) then two convs."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int) -> None:
        super().__init__()
        self.down_convolution = conv_bn_relu(in_ch, out_ch, kernel_size, stride=2)
        self.standard_convolution = _StandardLayer(out_ch, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.standard_convolution(self.down_convolution(x))


class _Upconvolution(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = conv_bn_relu(in_ch, out_ch, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True))


class _DecoderBlock(nn.Module):
    """Upsample x2 + conv, concat the skip (and the upsampled coarser sigmoid depth), two convs."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, plus_one: bool) -> None:
        super().__init__()
        self.up_convolution = _Upconvolution(in_ch, out_ch, kernel_size)
        # the skip has in_ch - out_ch channels, so the concat has in_ch (+1 with depth)
        self.convolution1 = conv_bn_relu(in_ch + (1 if plus_one else 0), out_ch, kernel_size)
        self.convolution2 = conv_bn_relu(out_ch, out_ch, kernel_size)

    def forward(self, x: torch.Tensor, skip: torch.Tensor, sigmoid_depth: Optional[torch.Tensor]) -> torch.Tensor:
        x = self.up_convolution(x)
        parts = [x, skip]
        if sigmoid_depth is not None:
            parts.append(F.interpolate(sigmoid_depth, scale_factor=2, mode="bilinear", align_corners=True))
        return self.convolution2(self.convolution1(torch.cat(parts, dim=1)))


class CostVolumeEncoder(nn.Module):
    """Cost volume + reference features -> skips at 1/2..1/16 and the 1/32 bottleneck.

    Channel widths h = hyper_channels: skips (h, 2h, 4h, 8h), bottleneck 16h.
    """

    def __init__(self, fpn_channels: int = 32, hyper_channels: int = 32, n_planes: int = 64) -> None:
        super().__init__()
        h, f = hyper_channels, fpn_channels
        self.aggregator0 = conv_bn_relu(n_planes + f, h, 5)
        self.encoder_block0 = _EncoderBlock(h, 2 * h, 5)
        self.aggregator1 = conv_bn_relu(2 * h + f, 2 * h, 3)
        self.encoder_block1 = _EncoderBlock(2 * h, 4 * h, 3)
        self.aggregator2 = conv_bn_relu(4 * h + f, 4 * h, 3)
        self.encoder_block2 = _EncoderBlock(4 * h, 8 * h, 3)
        self.aggregator3 = conv_bn_relu(8 * h + f, 8 * h, 3)
        self.encoder_block3 = _EncoderBlock(8 * h, 16 * h, 3)

    def forward(
        self, feat_half: torch.Tensor, feat_quarter: torch.Tensor, feat_eighth: torch.Tensor, feat_sixteenth: torch.Tensor, cost_volume: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """FPN maps (B, f, H/2^k, W/2^k), k=1..4, and (B, D, H/2, W/2) costs -> (skip0..skip3, bottom)."""
        skip0 = self.aggregator0(torch.cat([feat_half, cost_volume], dim=1))
        skip1 = self.aggregator1(torch.cat([feat_quarter, self.encoder_block0(skip0)], dim=1))
        skip2 = self.aggregator2(torch.cat([feat_eighth, self.encoder_block1(skip1)], dim=1))
        skip3 = self.aggregator3(torch.cat([feat_sixteenth, self.encoder_block2(skip2)], dim=1))
        bottom = self.encoder_block3(skip3)
        return skip0, skip1, skip2, skip3, bottom


class LayerNormConvLSTMCell(nn.Module):
    """ConvLSTM cell with layer norm over (H, W) on the candidate and the cell, CELU activation.

    One bias-free conv makes the four gates (i, f, o, g) from [input, hidden].
    """

    def __init__(self, input_dim: int, hidden_dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.conv = nn.Conv2d(input_dim + hidden_dim, 4 * hidden_dim, kernel_size, padding=kernel_size // 2, bias=False)

    def forward(self, x: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        gates = self.conv(torch.cat([x, hidden], dim=1))
        i, f, o, g = torch.split(gates, self.hidden_dim, dim=1)
        size = list(hidden.shape[-2:])
        g = torch.celu(F.layer_norm(g, size))
        cell = F.layer_norm(torch.sigmoid(f) * cell + torch.sigmoid(i) * g, size)
        hidden = torch.sigmoid(o) * torch.celu(cell)
        return hidden, cell


class LSTMFusion(nn.Module):
    """The recurrent bottleneck: warps the previous hidden state into the current view first.

    The cell state is deliberately not warped (as in the original).
    """

    def __init__(self, channels: int = 512) -> None:
        super().__init__()
        self.lstm_cell = LayerNormConvLSTMCell(channels, channels, 3)

    def forward(
        self,
        encoding: torch.Tensor,
        state: Optional[tuple[torch.Tensor, torch.Tensor]],
        previous_pose: Optional[torch.Tensor],
        current_pose: torch.Tensor,
        current_depth_estimate: Optional[torch.Tensor],
        intrinsics_bottom: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step.

        Args:
            encoding: (B, C, h, w) bottleneck of the current keyframe.
            state: (hidden, cell) each (B, C, h, w), or None for zeros.
            previous_pose, current_pose: (B, 4, 4) camera-to-world of the previous / current keyframe.
            current_depth_estimate: (B, 1, h, w) depth of the current view at this resolution.
            intrinsics_bottom: (B, 3, 3) intrinsics at (h, w).
        """
        if state is None:
            zeros = torch.zeros_like(encoding)
            hidden, cell = zeros, zeros.clone()
        else:
            hidden, cell = state
        if previous_pose is not None and current_depth_estimate is not None:
            transform = torch.linalg.inv(previous_pose) @ current_pose
            hidden = warp_by_depth(hidden, current_depth_estimate, transform, intrinsics_bottom)
            hidden = hidden * (current_depth_estimate > 0.01).to(hidden.dtype)
        return self.lstm_cell(encoding, hidden, cell)


class CostVolumeDecoder(nn.Module):
    """Bottleneck + skips -> depth at 1/16, 1/8, 1/4, 1/2 and full resolution.

    Each head is a sigmoid s; inverse depth = s (1/min - 1/max) + 1/max.
    """

    def __init__(self, hyper_channels: int = 32, min_depth: float = 0.25, max_depth: float = 20.0) -> None:
        super().__init__()
        h = hyper_channels
        self.inverse_depth_base = 1.0 / max_depth
        self.inverse_depth_multiplier = 1.0 / min_depth - 1.0 / max_depth
        self.decoder_block1 = _DecoderBlock(16 * h, 8 * h, 3, plus_one=False)
        self.decoder_block2 = _DecoderBlock(8 * h, 4 * h, 3, plus_one=True)
        self.decoder_block3 = _DecoderBlock(4 * h, 2 * h, 3, plus_one=True)
        self.decoder_block4 = _DecoderBlock(2 * h, h, 5, plus_one=True)
        self.refine = nn.Sequential(conv_bn_relu(h + 4, h, 5), conv_bn_relu(h, h, 5))
        self.depth_layer_one_sixteen = sigmoid_head(8 * h)
        self.depth_layer_one_eight = sigmoid_head(4 * h)
        self.depth_layer_quarter = sigmoid_head(2 * h)
        self.depth_layer_half = sigmoid_head(h)
        self.depth_layer_full = sigmoid_head(h)

    def to_depth(self, sigmoid: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) sigmoid -> (B, H, W) depth in metres."""
        return 1.0 / (self.inverse_depth_multiplier * sigmoid + self.inverse_depth_base).squeeze(1)

    def forward(self, image: torch.Tensor, skip0, skip1, skip2, skip3, bottom) -> tuple[torch.Tensor, ...]:
        """(B, 3, H, W) normalised image, skips, bottom -> depths (B, H/s, W/s) for s = 1, 2, 4, 8, 16."""
        d1 = self.decoder_block1(bottom, skip3, None)
        s16 = self.depth_layer_one_sixteen(d1)
        d2 = self.decoder_block2(d1, skip2, s16)
        s8 = self.depth_layer_one_eight(d2)
        d3 = self.decoder_block3(d2, skip1, s8)
        s4 = self.depth_layer_quarter(d3)
        d4 = self.decoder_block4(d3, skip0, s4)
        s2 = self.depth_layer_half(d4)
        up_depth = F.interpolate(s2, scale_factor=2, mode="bilinear", align_corners=True)
        up_features = F.interpolate(d4, scale_factor=2, mode="bilinear", align_corners=True)
        s1 = self.depth_layer_full(self.refine(torch.cat([up_features, up_depth, image], dim=1)))
        return tuple(self.to_depth(s) for s in (s1, s2, s4, s8, s16))


class _CostVolumeNet(nn.Module):
    """What FusionNet and PairNet share: image normalisation, features, cost volume and encoder.

    Subclasses build their modules in ``__init__`` (the order fixes the seeded initialisation)
    and say ``network`` (their kind, stored in the weights' meta), ``recurrent`` (whether
    :meth:`step` takes and returns a state) and ``module_files`` (the official layout).
    """

    network: str = ""
    recurrent: bool = False
    module_files: dict[str, str] = {}

    def _build_modules(self, widths: FusionNetWidths, with_lstm: bool) -> None:
        """The modules, in the original's order (the seed's draws and the state dict follow it); the
        ConvLSTM between encoder and decoder only for the fusion network."""
        self.widths = widths
        self.feature_extractor = FeatureExtractor(widths.mnasnet_alpha)
        self.feature_shrinker = FeatureShrinker(self.feature_extractor.out_channels, widths.fpn_channels)
        self.cost_volume_encoder = CostVolumeEncoder(widths.fpn_channels, widths.hyper_channels, widths.n_planes)
        if with_lstm:
            self.lstm_fusion = LSTMFusion(16 * widths.hyper_channels)
        self.cost_volume_decoder = CostVolumeDecoder(widths.hyper_channels, widths.min_depth, widths.max_depth)
        self._build_planes(widths)

    def _build_planes(self, widths: FusionNetWidths) -> None:
        self.register_buffer(
            "planes", torch.as_tensor(depth_planes(widths.n_planes, widths.min_depth, widths.max_depth), dtype=torch.float32), persistent=False
        )

    @staticmethod
    def normalise_image(rgb_uint8: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) or (B, 3, H, W) uint8/float 0..255 RGB -> (B, 3, H, W) ImageNet-normalised."""
        x = rgb_uint8.float()
        if x.shape[-1] == 3 and x.shape[1] != 3:
            x = x.permute(0, 3, 1, 2)
        mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
        return (x / 255.0 - mean) / std

    def features(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(B, 3, H, W) normalised -> FPN maps at 1/2, 1/4, 1/8, 1/16."""
        return self.feature_shrinker(*self.feature_extractor(image))

    def encode(
        self,
        image: torch.Tensor,
        pose: torch.Tensor,
        intrinsics: torch.Tensor,
        meas_half_features: Sequence[torch.Tensor],
        meas_poses: Sequence[torch.Tensor],
        ref_features: Optional[tuple[torch.Tensor, ...]] = None,
        extras: Optional[dict[str, torch.Tensor]] = None,
    ) -> tuple[torch.Tensor, ...]:
        """Cost volume of the reference against its measurement frames, then the encoder.

        Args: as :meth:`FusionNet.step`. Returns (skip0, skip1, skip2, skip3, bottom) of
        :class:`CostVolumeEncoder`.
        """
        feats = ref_features if ref_features is not None else self.features(image)
        half_k = intrinsics.clone()
        half_k[:, :2] = half_k[:, :2] / 2.0
        cost = fused_cost_volume(feats[0], meas_half_features, pose, meas_poses, half_k, self.planes.tolist())
        if extras is not None:
            extras["cost_volume"] = cost
        return self.cost_volume_encoder(*feats, cost)


class FusionNet(_CostVolumeNet):
    """The whole network plus the per-keyframe step of the online pipeline."""

    network = "fusion"
    recurrent = True
    module_files = MODULE_FILES

    def __init__(self, widths: FusionNetWidths = FusionNetWidths()) -> None:
        super().__init__()
        self._build_modules(widths, with_lstm=True)

    def step(
        self,
        image: torch.Tensor,
        pose: torch.Tensor,
        intrinsics: torch.Tensor,
        meas_half_features: Sequence[torch.Tensor],
        meas_poses: Sequence[torch.Tensor],
        state: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
        previous_pose: Optional[torch.Tensor] = None,
        previous_depth: Optional[torch.Tensor] = None,
        depth_estimate_bottom: Optional[torch.Tensor] = None,
        ref_features: Optional[tuple[torch.Tensor, ...]] = None,
        extras: Optional[dict[str, torch.Tensor]] = None,
    ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, torch.Tensor]]:
        """Predict the depth of one keyframe (batched).

        Args:
            image: (B, 3, H, W) normalised reference image, H and W multiples of 32.
            pose: (B, 4, 4) camera-to-world of the reference.
            intrinsics: (B, 3, 3) at (H, W).
            meas_half_features: half-resolution FPN maps (B, f, H/2, W/2) of the measurement frames.
            meas_poses: their (B, 4, 4) camera-to-world poses.
            state: LSTM (hidden, cell) from the previous keyframe, or None.
            previous_pose: (B, 4, 4) of the previous keyframe (None: no warping).
            previous_depth: (B, 1, H, W) previous prediction; splatted into this view to
                warp the hidden state (test time).
            depth_estimate_bottom: (B, 1, H/32, W/32) depth of this view used instead
                (training feeds the ground truth here).
            ref_features: precomputed :meth:`features` of ``image``.
            extras: when given, receives ``"cost_volume"`` (B, n_planes, H/2, W/2), for
                training losses that supervise the matching directly.

        Returns:
            (depths at 1, 1/2, 1/4, 1/8, 1/16 as (B, h, w) tensors), new LSTM state.
        """
        skip0, skip1, skip2, skip3, bottom = self.encode(image, pose, intrinsics, meas_half_features, meas_poses,
                                                         ref_features, extras)
        bottom_k = intrinsics.clone()
        bottom_k[:, :2] = bottom_k[:, :2] / 32.0
        if depth_estimate_bottom is None and previous_depth is not None and previous_pose is not None:
            half_k = intrinsics.clone()
            half_k[:, :2] = half_k[:, :2] / 2.0
            splat = splat_previous_depth(previous_depth, torch.linalg.inv(pose) @ previous_pose, intrinsics, half_k)
            depth_estimate_bottom = F.interpolate(splat, size=bottom.shape[-2:], mode="nearest")
        if depth_estimate_bottom is None:
            previous_pose = None  # nothing to warp with: the original feeds zeros and warps to 0
            if state is not None:
                state = (torch.zeros_like(state[0]), state[1])
        hidden, cell = self.lstm_fusion(bottom, state, previous_pose, pose, depth_estimate_bottom, bottom_k)
        depths = self.cost_volume_decoder(image, skip0, skip1, skip2, skip3, hidden)
        return depths, (hidden, cell)


class PairNet(_CostVolumeNet):
    """DeepVideoMVS's pair network: FusionNet without the ConvLSTM; no state between keyframes.

    The decoder reads the encoder's bottleneck (16 h channels) where FusionNet's reads the
    LSTM's hidden state of the same shape, so every module is FusionNet's class.
    """

    network = "pair"
    recurrent = False
    module_files = PAIR_MODULE_FILES

    def __init__(self, widths: FusionNetWidths = FusionNetWidths()) -> None:
        super().__init__()
        self._build_modules(widths, with_lstm=False)

    def step(
        self,
        image: torch.Tensor,
        pose: torch.Tensor,
        intrinsics: torch.Tensor,
        meas_half_features: Sequence[torch.Tensor],
        meas_poses: Sequence[torch.Tensor],
        ref_features: Optional[tuple[torch.Tensor, ...]] = None,
        extras: Optional[dict[str, torch.Tensor]] = None,
    ) -> tuple[tuple[torch.Tensor, ...], None]:
        """Predict the depth of one keyframe (batched) from its measurement frames alone.

        Args: as :meth:`FusionNet.step` without the recurrent ones.
        Returns: (depths at 1, 1/2, 1/4, 1/8, 1/16 as (B, h, w) tensors), None (no state).
        """
        skips = self.encode(image, pose, intrinsics, meas_half_features, meas_poses, ref_features, extras)
        return self.cost_volume_decoder(image, *skips), None


#: network kind (``method.network``) -> class
NETWORKS: dict[str, type[_CostVolumeNet]] = {"fusion": FusionNet, "pair": PairNet}


def build_network(kind: str, widths: FusionNetWidths = FusionNetWidths()) -> "FusionNet | PairNet":
    """A fresh network of ``kind`` (``fusion`` | ``pair``) at ``widths``."""
    if kind not in NETWORKS:
        raise ValueError(f"unknown DeepVideoMVS network {kind!r}; expected {' | '.join(NETWORKS)}")
    return NETWORKS[kind](widths)  # type: ignore[return-value]
