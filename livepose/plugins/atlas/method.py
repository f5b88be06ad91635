"""``method=atlas``: build the network from a weights file and hand the scheduler its parts."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

import torch

from livepose.core.device import resolve_device
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import MethodParts
from livepose.core.validation import node_from_config
from livepose.plugins.atlas.config import AtlasMethodConfig
from livepose.plugins.atlas.model import AtlasConfig, AtlasNet
from livepose.plugins.atlas.reconstruction import AtlasDeintegrator, AtlasIntegrator, AtlasReconstruction

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "atlas_reduced_synthetic.pt"


def resolve_weights(value: Any) -> Path:
    """``default`` -> the shipped file; anything else is a path (must exist)."""
    path = DEFAULT_WEIGHTS if value in (None, "", "default") else Path(str(value)).expanduser()
    if not path.is_file():
        raise ConfigError(f"method.weights: {path} does not exist (use 'default' for the shipped reduced model)")
    return path


def load_network(weights: Any, model_cfg: Optional[Mapping[str, Any]] = None) -> tuple[AtlasNet, dict[str, Any]]:
    """The network in eval mode and a short description of where its weights came from.

    A livepose ``final.pt`` (read by the core's :func:`~livepose.core.training.load_final_weights`)
    carries its architecture in ``meta.model``; an official Lightning checkpoint
    (``state_dict`` with detectron2 names) needs ``model_cfg`` and goes through the key
    mapping, whose report lists every unmapped key.
    """
    from livepose.core.training.recipe import load_final_weights
    from livepose.plugins.atlas.checkpoint import load_official_state_dict

    path = resolve_weights(weights)
    blob = load_final_weights(path)  # also reads a Lightning .ckpt: {"state_dict": tensors, ...}
    state, meta = blob["state_dict"], blob["meta"]
    official = any(k.startswith("backbone2d.0.bottom_up.stem") or k.startswith("model.backbone2d") for k in state)
    if model_cfg:  # {} / None: the architecture the file records
        cfg = AtlasConfig.from_mapping(model_cfg)
    elif "model" in meta:
        cfg = AtlasConfig.from_mapping(meta["model"])
    elif official:
        cfg = AtlasConfig()  # the official architecture
    else:
        raise DataFormatError(f"{path}: weights carry no 'meta.model' architecture; give method.model")
    net = AtlasNet(cfg)
    info: dict[str, Any] = {"weights": str(path)}
    if official:
        report = load_official_state_dict(net, state)
        info["official_unmapped"] = sorted(report.unmapped)
        info["official_missing"] = report.missing
    else:
        try:
            net.load_state_dict(state)
        except RuntimeError as exc:
            raise DataFormatError(f"{path}: weights do not fit the architecture {cfg.to_dict()}: {exc}") from exc
        info.update({k: meta[k] for k in ("steps", "final_loss", "metrics") if k in meta})
    return net.eval(), info


def build(cfg: AtlasMethodConfig | Mapping[str, Any]) -> MethodParts:
    """MethodParts from an :class:`~livepose.plugins.atlas.config.AtlasMethodConfig` (a mapping of its fields is checked into one)."""
    if not isinstance(cfg, AtlasMethodConfig):
        cfg = node_from_config(AtlasMethodConfig, cfg, "method", label="method=atlas")
    device = resolve_device(cfg.device, "method.device")  # before any weights load: a missing GPU fails first
    torch.set_num_threads(cfg.threads)
    net, info = load_network(cfg.weights, cfg.model)
    for p in net.parameters():
        p.requires_grad_(False)
    net.to(device)  # the 2D and 3D networks; the feature sums, the TSDF blocks and the state stay on the CPU
    settings = {"store": cfg.store, "margin_blocks": cfg.margin_blocks, "context_blocks": cfg.context_blocks,
                "block_size": cfg.block_size, "frac_bits": cfg.frac_bits, "reprediction": cfg.reprediction,
                "max_depth": cfg.max_depth, "volume_bounds": cfg.volume_bounds}
    AtlasReconstruction(net, **settings)  # the checks that need the network (block_size vs its divisor) fail now

    def new_reconstruction() -> AtlasReconstruction:
        return AtlasReconstruction(net, **settings)

    return MethodParts(
        new_reconstruction=new_reconstruction,
        integrator=AtlasIntegrator(),
        deintegrator=AtlasDeintegrator(),
        info={"integration": "linear (features)", "store": cfg.store, "voxel_size": net.cfg.voxel_size, "device": str(device),
              "reprediction": cfg.reprediction,
              "max_depth": cfg.max_depth if cfg.max_depth is not None else net.cfg.max_depth,
              "volume_bounds": cfg.volume_bounds,
              "receptive_radius_voxels": net.receptive_radius_voxels(), **info},
    )
