"""The atlas method's options: the one source of their defaults (``method=atlas method.<field>=...``).

livepose stores :class:`AtlasMethodConfig` in Hydra's ConfigStore as ``method/atlas``
(there is no yaml): a misspelt field or a wrong type fails while the config is composed,
a value out of range or a bad choice before the method is built, each naming the key.
The training keys are the nested node ``method.train`` (:class:`AtlasTrainConfig`).
The network's own architecture is :class:`livepose.plugins.atlas.model.AtlasConfig`
(``method.model``); this module stays free of torch so ``import livepose`` stays light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Mapping, Optional

from livepose.core.errors import ConfigError
from livepose.core.validation import setting

#: ``method.store``: keep each keyframe's feature map (F- without the 2D net) or only its image
STORE_MODES = ("features", "images")
#: ``method.reprediction``: local = after an event the 3D net runs around the changed blocks
#: only (livepose); full = over every allocated block, as the original runs it over its whole volume
REPREDICTION_MODES = ("local", "full")


def check_volume_bounds(value: Any) -> Optional[tuple[tuple[float, ...], tuple[float, ...]]]:
    """``method.volume_bounds`` as ((x0, y0, z0), (x1, y1, z1)) metres (x1 > x0 ...), or None; ConfigError otherwise."""
    if value is None:
        return None
    try:
        lo, hi = (tuple(float(v) for v in corner if not isinstance(v, bool)) for corner in value)
    except (TypeError, ValueError):
        lo = hi = ()
    if len(lo) != 3 or len(hi) != 3 or not all(math.isfinite(v) for v in lo + hi) or not all(b > a for a, b in zip(lo, hi)):
        raise ConfigError(f"method.volume_bounds: expected [[x0, y0, z0], [x1, y1, z1]] in metres with x1 > x0 ..., got {value!r}")
    return lo, hi


def _check_choice(key: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{key}: expected {' | '.join(choices)}, got {value!r}")


@dataclass
class AtlasTrainConfig:
    """Atlas's own training keys (``livepose train method=atlas method.train.<key>=...``).

    The keys common to every learned method (``optim``, ``data``, ``seed``, ``out_dir``,
    ``export``) are in ``configs/train.yaml``; the architecture trained is ``method.model``
    (null = the reduced model, ``model.REDUCED_MODEL``).
    """

    gt_stride: int = setting(2, "every n-th loaded frame is fused into the ground-truth TSDFs", ge=1)
    frames_per_sample: int = setting(8, "frames back-projected per sample", ge=1)
    window: int = setting(60, "a sample's frames are drawn from this many consecutive loaded frames", ge=1)
    crop: List[int] = setting([40, 40, 32], "sample crop in finest voxels (three positive multiples of 8)")
    val_samples: int = setting(4, "samples per validation scene", ge=1)
    balance: bool = setting(True, "loss: truncation band and free space weighted equally (livepose deviation, see docs)")
    mask_unseen: bool = setting(True, "loss: only voxels that got features from the sample's frames")
    color_augmentation: bool = setting(False, "per-frame gain / bias / gamma jitter of the training images (not of validation)")
    init: Optional[str] = setting(None, "start from these weights (a livepose final.pt) instead of a random network")

    def __post_init__(self) -> None:
        crop = list(self.crop)
        if len(crop) != 3 or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 or v % 8 for v in crop):
            raise ConfigError(f"method.train.crop: expected three positive multiples of 8, got {crop}")


@dataclass
class AtlasMethodConfig:
    """Atlas (Murez et al. 2020): 2D features back-projected into a voxel grid as a running average
    (SUM and COUNT), a 3D CNN predicts the TSDF. Linear in the features, so a stale bundle is
    de-integrated exactly."""

    weights: str = setting("default", "default = the shipped CPU-trained reduced model (livepose/plugins/atlas/weights/); "
                                      "or a path: a livepose final.pt, or the official Lightning final.ckpt (then set "
                                      "model: to the official sizes, docs/atlas.md)")
    store: str = setting("features", "features: keep each keyframe's feature map (fast F-) | images: recompute it")
    margin_blocks: int = setting(1, "re-predict the TSDF this many blocks (of block_size voxels) around a change", ge=0)
    context_blocks: int = setting(1, "extra input blocks around the re-predicted region", ge=0)
    block_size: int = setting(8, "voxels per block edge of the sparse feature volume (a multiple of the 3D net's "
                                 "divisor, 8 for the shipped and the official networks)", ge=1)
    reprediction: str = setting("local", "local: re-predict the TSDF around changed blocks | full: every block at each "
                                          "event (the original)")
    max_depth: Optional[float] = setting(None, "metres the rays are back-projected to; null = the network's max_depth (3 m)",
                                         gt=0)
    # List[Any], not List[List[float]]: OmegaConf 2.3 refuses an int inside a nested float list ([[0,0,0],[5,6,2]])
    volume_bounds: Optional[List[Any]] = setting(None, "[[x0, y0, z0], [x1, y1, z1]] metres: fill this fixed box with no "
                                                       "depth cap (the original)")
    frac_bits: int = setting(16, "fixed-point fractional bits of the stored feature sums (exact de-integration)", ge=0, le=40)
    threads: int = setting(1, "torch intra-op threads", ge=1)
    device: str = setting("cpu", "torch device of the networks: cpu | cuda | cuda:N (default: the run's device)")
    # Any, not Optional[Dict[str, Any]]: OmegaConf cannot merge an override mapping into a typed dict node in struct
    # mode ("Key 'backbone_width' is not in struct"); __post_init__ checks it against model.AtlasConfig instead
    model: Any = setting(None, "architecture (model.AtlasConfig fields); null = take it from the weights file (training: "
                               "the reduced model, model.REDUCED_MODEL). The official values are backbone_width 64, "
                               "backbone_layers [3,4,6,3], fpn_channels 256, channels [32,64,128,256], layers_down "
                               "[1,2,3,4], layers_up [3,2,1], voxel_size 0.04, image_size [640,480]")
    train: AtlasTrainConfig = setting(AtlasTrainConfig, "Atlas's own training keys, read only by `livepose train method=atlas`")

    def __post_init__(self) -> None:
        _check_choice("method.store", self.store, STORE_MODES)
        _check_choice("method.reprediction", self.reprediction, REPREDICTION_MODES)
        check_volume_bounds(self.volume_bounds)
        if self.model is not None:
            if not isinstance(self.model, Mapping):
                raise ConfigError(f"method.model: expected a mapping of model.AtlasConfig fields or null, got {self.model!r:.80}")
            from livepose.plugins.atlas.model import AtlasConfig  # torch: only once a method is being built or trained

            AtlasConfig.from_mapping(self.model)  # unknown fields and bad values named as method.model.<field>
