"""The neuralrecon method's options: the one source of its defaults (``method=neuralrecon method.<field>=...``).

livepose stores :class:`NeuralReconMethodConfig` in Hydra's ConfigStore as
``method/neuralrecon`` (there is no yaml): a misspelt field (``method.model.n_voxx``,
``method.train.chain_call``) or a wrong type fails while the config is composed, a value
out of range before the method is built or trained, each naming the key. The network's
own config stays :class:`~livepose.plugins.neuralrecon.model.NeuralReconConfig` (stored
with the weights); the two network nodes here (``method.model`` at inference,
``method.train.model`` for training) carry its fields, ``null`` meaning "not set".

Light on purpose (no torch): the plugin's ``__init__`` imports it when livepose starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Dict, List, Optional

from livepose.core.errors import ConfigError
from livepose.core.validation import setting

__all__ = ["NeuralReconMethodConfig", "NeuralReconTrainConfig", "NetworkOverrides", "TrainNetwork",
           "EMPTY_FRAGMENT", "Z_PLACEMENTS", "TRAIN_TARGETS"]

#: what a G+ pass does when no voxel survives an occupancy test (docs/neuralrecon.md)
EMPTY_FRAGMENT = ("keep", "clear")
#: where the fragment volume sits vertically (``geometry.place_fragment_volume``)
Z_PLACEMENTS = ("floor", "centre")
#: the ground truth a training step is supervised with (``method.train.target``, docs/neuralrecon.md):
#: integrated = the GT depths of the keyframes of the bundles integrated now, at the poses they are
#: integrated with; live = the paper's Eq. 1, every frame up to t at the pose the stream holds for it at t
TRAIN_TARGETS = ("integrated", "live")


def _node(cls: type, doc: str) -> Any:
    """A nested settings node (a dataclass field with its doc), fresh for every instance."""
    return field(default_factory=cls, metadata={"doc": doc})


@dataclass(repr=False)
class NetworkOverrides:
    """NeuralReconConfig fields set from the config; ``null`` = as stored with the weights (or the network's default)."""

    #: the node's path, for messages
    path: ClassVar[str] = "method.model"

    image_width: Optional[int] = setting(None, "network input width in pixels (a multiple of 32)", ge=32)
    image_height: Optional[int] = setting(None, "network input height in pixels (a multiple of 32)", ge=32)
    n_vox: Optional[int] = setting(None, "fragment volume side in finest voxels (a multiple of 8)", ge=8)
    voxel_size: Optional[float] = setting(None, "metres: finest voxel; the levels use 4x, 2x, 1x", gt=0)
    alpha: Optional[float] = setting(None, "MNASNet depth multiplier", gt=0)
    width: Optional[float] = setting(None, "multiplier of the 3D channel widths (1.0 = the original's 96/48/24)", gt=0)
    max_depth: Optional[float] = setting(None, "metres: frustum depth for the fragment volume's placement", gt=0)
    z_placement: Optional[str] = setting(None, "floor (z up, floor at z = floor_z: ScanNet, synthetic) | centre "
                                               "(unknown gravity, e.g. hololens)")
    floor_z: Optional[float] = setting(None, "metres: the floor's height for z_placement=floor")
    thresholds: Optional[List[float]] = setting(None, "occupancy logit threshold per level (3 values)")
    train_num_sample: Optional[List[int]] = setting(None, "survivors kept per level in training (3 values)")
    pos_weight: Optional[float] = setting(None, "factor of the occupancy BCE's positive weight", gt=0)
    loss_weights: Optional[List[float]] = setting(None, "per-level loss weights (3 values)")

    def __post_init__(self) -> None:
        from livepose.core.validation import check_value

        def bad(name: str, expected: str) -> ConfigError:
            return ConfigError(f"{self.path}.{name}: expected {expected}, got {getattr(self, name)!r}")

        for name in ("image_width", "image_height"):
            if getattr(self, name) is not None and getattr(self, name) % 32:
                raise bad(name, "an integer multiple of 32, >= 32")
        if self.n_vox is not None and self.n_vox % 8:
            raise bad("n_vox", "an integer multiple of 8, >= 8")
        if self.z_placement is not None and self.z_placement not in Z_PLACEMENTS:
            raise bad("z_placement", " | ".join(Z_PLACEMENTS))
        for name, kind in (("thresholds", float), ("train_num_sample", int), ("loss_weights", float)):
            values = getattr(self, name)
            if values is None:
                continue
            if len(values) != 3:
                raise bad(name, "3 values, one per level")
            # a list built in Python (not composed by Hydra) is checked here too
            setattr(self, name, [check_value(v, kind, f"{self.path}.{name}[{i}]") for i, v in enumerate(values)])

    def given(self) -> dict[str, Any]:
        """The fields that are set (not null), for ``NeuralReconConfig.from_mapping``."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def __repr__(self) -> str:  # the set fields only: ``livepose run --help`` prints the defaults
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.given().items())})"


@dataclass(repr=False)
class TrainNetwork(NetworkOverrides):
    """The network trained on the CPU (NeuralReconConfig; null = its default); the original is 640x480, 96^3 at 4 cm, width 1."""

    path: ClassVar[str] = "method.train.model"

    image_height: Optional[int] = setting(96, "network input height in pixels (a multiple of 32)", ge=32)
    image_width: Optional[int] = setting(128, "network input width in pixels (a multiple of 32)", ge=32)
    n_vox: Optional[int] = setting(32, "fragment volume side in finest voxels (a multiple of 8)", ge=8)
    voxel_size: Optional[float] = setting(0.08, "metres: finest voxel; the levels use 4x, 2x, 1x", gt=0)
    alpha: Optional[float] = setting(0.5, "MNASNet depth multiplier", gt=0)
    width: Optional[float] = setting(0.5, "multiplier of the 3D channel widths (1.0 = the original's 96/48/24)", gt=0)
    max_depth: Optional[float] = setting(3.0, "metres: frustum depth for the fragment volume's placement", gt=0)
    z_placement: Optional[str] = setting("floor", "floor (z up, floor at z = floor_z: ScanNet, synthetic) | centre "
                                                  "(unknown gravity, e.g. hololens)")
    floor_z: Optional[float] = setting(-0.2, "metres: the floor's height for z_placement=floor")
    train_num_sample: Optional[List[int]] = setting([256, 1024, 4096], "survivors kept per level in training (3 values)")


@dataclass
class NeuralReconTrainConfig:
    """``livepose train method=neuralrecon``: the method's own training keys (``method.train.<key>``)."""

    posestream: Dict[str, Any] = setting({"name": "simulated", "preset": "scannet_like", "seed": 0},
                                         "the pose stream (a posestream config node) the scheduler trace is recorded with")
    filter: Optional[Dict[str, Any]] = setting(None, "scheduler filter settings for the trace (null = filter/default: "
                                                     "9 keyframes, 0.45 m)")
    update_fraction: float = setting(0.7, "share of episodes that de-integrate and re-integrate a bundle", ge=0, le=1)
    chain_calls: int = setting(0, "0: an update episode is context bundle + target + G- + G+; N > 0: replay the N "
                                  "trace calls before the update (no loss, earlier updates included), supervise G- "
                                  "and G+ only", ge=0)
    target: str = setting("integrated", "the ground truth of each supervised step at trace time t: integrated = "
                                        "the GT depths of the keyframes of the bundles integrated now, at their "
                                        "integrated poses | live = the paper's Eq. 1: every frame up to t at the "
                                        "pose the stream holds for it at t")
    live_stride: int = setting(1, "target=live: fuse frames 0, s, 2s, ... and t (the evaluation's eval.stride "
                                  "rule); 1 = every frame (the paper); s > 1 is a departure (docs/neuralrecon.md)",
                               ge=1)
    init: Optional[str] = setting(None, "start from these weights (a final.pt of livepose train)")
    model: TrainNetwork = _node(TrainNetwork, "the network trained (NeuralReconConfig fields)")

    def __post_init__(self) -> None:
        if self.target not in TRAIN_TARGETS:
            raise ConfigError(f"method.train.target: expected {' | '.join(TRAIN_TARGETS)}, got {self.target!r}")


@dataclass
class NeuralReconMethodConfig:
    """NeuralRecon (Sun et al. 2021) with the learned de-integration GRU G- (livepose paper, Sec. 4.4)."""

    weights: Optional[str] = setting("default", "a livepose weights file (final.pt of livepose train); default "
                                                "(or null) = the shipped small CPU model (fine-tuned with "
                                                "train.target=live); integrated = the previous default (trained with "
                                                "train.target=integrated); static = the shipped model trained on "
                                                "static poses only (Table 2 row c)")
    untrained: bool = setting(False, "true: random weights (tests only)")
    threads: Optional[int] = setting(None, "torch threads at inference; null = leave as is", ge=1)
    device: str = setting("cpu", "torch device of the networks: cpu | cuda | cuda:N (default: the run's device)")
    exact_site_removal: bool = setting(False, "true: record the sites each bundle's pass produced; a de-integration "
                                              "then deletes the sites no remaining bundle produced (exact) and G- "
                                              "rewrites the shared ones; false: G- alone (the paper). Training "
                                              "episodes follow the same setting (docs/neuralrecon.md)")
    empty_fragment: str = setting("keep", "a G+ pass where no voxel survives an occupancy test: keep the TSDF map "
                                          "as it was (the original) | clear: wipe it inside the fragment volume")
    model: NetworkOverrides = _node(NetworkOverrides, "inference overrides of the network config stored with the "
                                                      "weights (null = as trained)")
    train: NeuralReconTrainConfig = _node(NeuralReconTrainConfig, "training settings (livepose train)")

    def __post_init__(self) -> None:
        if self.empty_fragment not in EMPTY_FRAGMENT:
            raise ConfigError(f"method.empty_fragment: expected {' | '.join(EMPTY_FRAGMENT)}, got {self.empty_fragment!r}")
