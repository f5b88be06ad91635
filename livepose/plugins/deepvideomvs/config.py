"""The deepvideomvs method's options: the one source of their defaults (``method=deepvideomvs method.<field>=...``).

livepose stores :class:`DeepVideoMVSConfig` in Hydra's ConfigStore as ``method/deepvideomvs``
(there is no yaml): a misspelt field or a wrong type fails while the config is composed, a
value out of range before the method is built or trained, each naming the key. The
training settings are the nested node ``method.train`` (:class:`DeepVideoMVSTrainConfig`),
read only by ``livepose train method=deepvideomvs``.

Kept free of torch: this module is imported whenever the plugin registers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional

from livepose.core.errors import ConfigError
from livepose.core.validation import setting

__all__ = ["NETWORK_KINDS", "MEASUREMENT_POSES", "DeepVideoMVSConfig", "DeepVideoMVSTrainConfig", "check_image_size"]

#: DeepVideoMVS's two networks: the fusion network (ConvLSTM over keyframes) and the pair
#: network (no state: a keyframe's depth from its measurement frames alone)
NETWORK_KINDS = ("fusion", "pair")

#: which pose a buffered keyframe serves with as a measurement frame: the one it entered the
#: buffer with (the original; the same for every strategy) or the latest one the method
#: was given for it (depends on the strategy: no_updates never gives a new one)
MEASUREMENT_POSES = ("arrival", "latest")

#: the architecture of the shipped network (trained from scratch on two CPU cores)
TRAIN_WIDTHS = {"mnasnet_alpha": 0.35, "fpn_channels": 16, "hyper_channels": 6, "n_planes": 64,
                "min_depth": 0.25, "max_depth": 20.0}


def check_image_size(size: Any, key: str) -> tuple[int, int]:
    """``(height, width)`` from ``size``, or a ConfigError naming ``key``: two positive multiples of 32."""
    values = list(size)
    if len(values) != 2 or any(int(s) != s or int(s) <= 0 or int(s) % 32 for s in values):
        raise ConfigError(f"{key}: expected [height, width], positive multiples of 32, got {values}")
    return int(values[0]), int(values[1])


@dataclass
class DeepVideoMVSTrainConfig:
    """``livepose train method=deepvideomvs`` (docs/deepvideomvs.md, "Training")."""

    model: Dict[str, Any] = setting(TRAIN_WIDTHS, "widths of a network trained from scratch (keys of "
                                                  "FusionNetWidths: mnasnet_alpha fpn_channels hyper_channels n_planes "
                                                  "min_depth max_depth)")
    image_size: List[int] = setting([128, 160], "[height, width] network input, multiples of 32")
    batch_size: int = setting(2, "samples per step", ge=1)
    sequence_length: int = setting(4, "keyframes per sample; fusion: the first only serves as a measurement "
                                              "frame; pair: every one is predicted from the others", ge=2)
    n_measurement_frames: int = setting(2, "measurement frames per predicted keyframe (fusion: fewer for the first "
                                                  "ones; pair: at most sequence_length - 1)", ge=1)
    keyframe_pose_distance: float = setting(0.1, "combined pose distance between the sampled keyframes", ge=0)
    scale_augmentation: Optional[List[float]] = setting(
        [0.666, 1.5], "[low, high]: depth and translation scaled together by a log-uniform factor (geometry stays "
                      "exact); null = no scaling")
    color_augmentation: bool = setting(True, "brightness / contrast / gamma jitter of the images")
    detach_measurement_features: bool = setting(True, "no gradient through the measurement warp (about 2x cheaper backward)")
    cost_volume_loss: float = setting(0.0, "weight of the cross-entropy on the raw cost volume (our addition; "
                                           "0 = the original's loss)", ge=0)
    init: Optional[str] = setting(None, "start from this livepose weights file (final.pt or an export); a file of "
                                        "the other network gives its shared modules only (all but the LSTM)")

    def __post_init__(self) -> None:
        check_image_size(self.image_size, "method.train.image_size")
        if self.scale_augmentation is not None:
            scale = list(self.scale_augmentation)
            if len(scale) != 2 or not 0 < scale[0] <= scale[1]:
                raise ConfigError(f"method.train.scale_augmentation: expected [low, high] with 0 < low <= high, "
                                  f"or null, got {scale}")


@dataclass
class DeepVideoMVSConfig:
    """DeepVideoMVS (FusionNet or PairNet): learned multi-view depth per keyframe, fused into the TSDF; exact
    de-integration (the stored depths are fused again at the stale poses with negative weight)."""

    network: str = setting("fusion", "fusion | pair: the fusion network (ConvLSTM state over keyframes) or the pair "
                                     "network (no state); also what `livepose train` trains")
    weights: Optional[str] = setting(None, "livepose weights file (final.pt of `livepose train` or its export) of "
                                           "method.network; null = the shipped one of that network")
    weights_dir: Optional[str] = setting(None, "folder with the official files 0_feature_extractor ... 4_decoder "
                                               "(pair: ... 3_decoder); wins over weights")
    model: Dict[str, Any] = setting({}, "network widths for weights_dir; {} = the official architecture")
    image_size: Optional[List[int]] = setting(None, "[height, width] network input, multiples of 32; null = the "
                                                    "checkpoint's ([256, 320] official)")
    n_measurement_frames: int = setting(2, "measurement frames per keyframe (the sample predictions used 3)", ge=1)
    buffer_size: int = setting(30, "keyframe buffer", ge=2)
    keyframe_pose_distance: float = setting(0.1, "combined pose distance that makes a keyframe for the network", ge=0)
    optimal_t: float = setting(0.15, "ideal measurement baseline, metres", ge=0)
    optimal_r: float = setting(0.0, "ideal measurement rotation", ge=0)
    lost_limit: int = setting(30, "invalid poses in a row that count as lost tracking (buffer + LSTM reset)", ge=1)
    depth_filter_rel: float = setting(0.0, "> 0: drop pixels no recent depth agrees with within this relative error "
                                           "(our addition; 0 = off)", ge=0, lt=1)
    depth_filter_views: int = setting(2, "how many previous predicted depths the filter compares with", ge=1)
    measurement_poses: str = setting("arrival", "arrival or latest: a buffered keyframe measures with the pose it "
                                                "came with (arrival: the original; every strategy alike) or with the "
                                                "latest pose the method got for it (no_updates: never a new one)")
    recompute_depth_on_update: bool = setting(False, "true: re-run the network with the new poses before re-integration")
    voxel_size: float = setting(0.04, "TSDF voxel edge, metres", gt=0)
    trunc_voxels: float = setting(3.0, "truncation distance in voxels", gt=0)
    max_depth: float = setting(3.0, "metres; depth beyond this is not fused", gt=0)
    color: bool = setting(True, "average RGB per voxel (mesh vertex colours)")
    carve_free_space: bool = setting(True, "also fuse the free space in front of the surface (+1), as the original's "
                                           "dense fusion does (docs/deepvideomvs.md: better on both scenes; false = "
                                           "the truncation band only)")
    weight: float = setting(1.0, "weight of each keyframe's depth", gt=0)
    threads: Optional[int] = setting(None, "torch threads for inference (null = leave as is)", ge=1)
    device: str = setting("cpu", "torch device of the networks: cpu | cuda | cuda:N (default: the run's device)")
    train: DeepVideoMVSTrainConfig = setting(DeepVideoMVSTrainConfig, "training settings, read only by `livepose train "
                                                                       "method=deepvideomvs`")

    def __post_init__(self) -> None:
        if self.network not in NETWORK_KINDS:
            raise ConfigError(f"method.network: expected {' | '.join(NETWORK_KINDS)}, got {self.network!r}")
        if self.measurement_poses not in MEASUREMENT_POSES:
            raise ConfigError(f"method.measurement_poses: expected {' | '.join(MEASUREMENT_POSES)}, "
                              f"got {self.measurement_poses!r}")
        if self.image_size is not None:
            check_image_size(self.image_size, "method.image_size")
