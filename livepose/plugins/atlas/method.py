"""``method=atlas``: build the network from a weights file and hand the scheduler its parts."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from livepose.core.config import get, to_plain
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import MethodParts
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


def load_network(weights: Any, model_cfg: Any = None) -> tuple[AtlasNet, dict[str, Any]]:
    """The network in eval mode and a short description of where its weights came from.

    A livepose ``final.pt`` carries its architecture in ``meta.model``; an official
    Lightning checkpoint (``state_dict`` with detectron2 names) needs ``model_cfg`` and
    goes through the key mapping, whose report lists every unmapped key.
    """
    from livepose.plugins.atlas.checkpoint import load_official_state_dict

    path = resolve_weights(weights)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise DataFormatError(f"{path}: not a readable weights file ({exc})") from exc
    if not isinstance(blob, Mapping) or "state_dict" not in blob:
        raise DataFormatError(f"{path}: expected a dict with 'state_dict' (livepose final.pt or Lightning .ckpt)")
    state = blob["state_dict"]
    meta = blob.get("meta") or {}
    official = any(k.startswith("backbone2d.0.bottom_up.stem") or k.startswith("model.backbone2d") for k in state)
    if model_cfg is not None:
        cfg = AtlasConfig.from_mapping(to_plain(model_cfg))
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


def build(cfg: Mapping[str, Any]) -> MethodParts:
    """MethodParts for the composed ``method`` node (see ``configs/method/atlas.yaml``)."""
    torch.set_num_threads(int(get(cfg, "threads", 1) or 1))
    net, info = load_network(get(cfg, "weights", "default"), to_plain(get(cfg, "model")))
    for p in net.parameters():
        p.requires_grad_(False)
    store = str(get(cfg, "store", "features"))
    margin = int(get(cfg, "margin_blocks", 1))
    context = int(get(cfg, "context_blocks", 1))
    block_size = int(get(cfg, "block_size", 8))
    frac_bits = int(get(cfg, "frac_bits", 16))
    reprediction = str(get(cfg, "reprediction", "local"))
    max_depth = get(cfg, "max_depth", None)
    bounds = to_plain(get(cfg, "volume_bounds", None))
    extra = {"reprediction": reprediction, "max_depth": max_depth, "volume_bounds": bounds}
    AtlasReconstruction(net, store, margin, context, block_size, frac_bits, **extra)  # validate the settings now

    def new_reconstruction() -> AtlasReconstruction:
        return AtlasReconstruction(net, store, margin, context, block_size, frac_bits, **extra)

    return MethodParts(
        new_reconstruction=new_reconstruction,
        integrator=AtlasIntegrator(),
        deintegrator=AtlasDeintegrator(),
        info={"integration": "linear (features)", "store": store, "voxel_size": net.cfg.voxel_size,
              "reprediction": reprediction, "max_depth": max_depth if max_depth is not None else net.cfg.max_depth,
              "volume_bounds": bounds,
              "receptive_radius_voxels": net.receptive_radius_voxels(), **info},
    )
