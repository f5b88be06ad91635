"""Loading FusionNet weights: the five official files, or livepose's own checkpoint.

Official DeepVideoMVS weights are five plain ``state_dict`` files (``0_feature_extractor``
... ``4_decoder``, legacy or zip torch serialisation), one per module; they only fit
the default widths. livepose's checkpoint (``final.pt`` of ``livepose train``) is one
file ``{"state_dict": FusionNet state, "meta": {"widths": ..., "image_size": [h, w]}}``,
so it also carries reduced architectures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.fpn import upgrade_fpn_keys
from livepose.core.nn.layers import state_dict_mismatches

from .model import MODULE_FILES, FusionNet, FusionNetWidths

__all__ = ["DEFAULT_WEIGHTS", "load_official_weights", "load_checkpoint", "save_checkpoint", "official_state_dicts"]

#: the checkpoint shipped with the plugin (trained with ``livepose train method=deepvideomvs``)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "fusionnet_synthetic.pt"


def _torch_load(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise DataFormatError(f"{path}: cannot be read as a torch state dict with weights_only=True ({exc})") from exc


def official_state_dicts(net: FusionNet) -> dict[str, dict[str, torch.Tensor]]:
    """``{file name: module state dict}`` in the official layout (what a folder would hold)."""
    return {name: getattr(net, attr).state_dict() for name, attr in MODULE_FILES.items()}


def load_official_weights(net: FusionNet, weights_dir: Path | str) -> None:
    """Load the five official files of ``weights_dir`` strictly into ``net``.

    Raises:
        DataFormatError: naming every missing file, and every missing / unexpected key and
            shape mismatch per file (nothing is loaded then).
    """
    folder = Path(weights_dir)
    if not folder.is_dir():
        raise DataFormatError(f"method.weights_dir={folder}: not a folder (expected the five files {', '.join(MODULE_FILES)})")
    missing = [name for name in MODULE_FILES if not (folder / name).is_file()]
    if missing:
        raise DataFormatError(f"method.weights_dir={folder}: missing official weight file(s) {', '.join(missing)}")
    loaded: dict[str, dict] = {}
    problems: list[str] = []
    for name, attr in MODULE_FILES.items():
        state = _torch_load(folder / name)
        if not isinstance(state, dict):
            problems.append(f"{folder / name}: expected a state dict, got {type(state).__name__}")
            continue
        if attr == "feature_shrinker":
            state = upgrade_fpn_keys(state)
        for line in state_dict_mismatches(getattr(net, attr), state):
            problems.append(f"{folder / name} ({attr}): {line}")
        loaded[attr] = state
    if problems:
        shown = "\n  ".join(problems[:60])
        more = f"\n  ... and {len(problems) - 60} more" if len(problems) > 60 else ""
        raise DataFormatError(
            f"method.weights_dir={folder} does not fit FusionNet with widths {net.widths.as_dict()} "
            f"({len(problems)} problems):\n  {shown}{more}"
        )
    for attr, state in loaded.items():
        getattr(net, attr).load_state_dict(state, strict=True)


def save_checkpoint(net: FusionNet, path: Path | str, image_size: tuple[int, int], meta: Optional[dict] = None,
                    half: bool = False) -> None:
    """Write livepose's single-file checkpoint (plain values only, so ``weights_only`` loads it).

    ``half`` stores floating tensors as float16 (half the size; loaded back as float32).
    """
    state = net.state_dict()
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    blob = {"state_dict": state, "meta": {**(meta or {}), "widths": net.widths.as_dict(), "image_size": list(image_size)}}
    torch.save(blob, Path(path))


def load_checkpoint(path: Path | str) -> tuple[FusionNet, dict]:
    """Build the FusionNet a livepose checkpoint describes and load it strictly; return (net, meta)."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"method.weights={path}: file not found")
    blob = _torch_load(path)
    if not isinstance(blob, dict) or "state_dict" not in blob or "widths" not in blob.get("meta", {}):
        raise DataFormatError(f"{path}: expected a livepose FusionNet checkpoint {{'state_dict', 'meta': {{'widths', ...}}}}")
    meta = dict(blob["meta"])
    try:
        widths = FusionNetWidths(**meta["widths"])
    except TypeError as exc:
        raise DataFormatError(f"{path}: meta.widths is not a FusionNet width set: {exc}") from exc
    net = FusionNet(widths)
    problems = state_dict_mismatches(net, blob["state_dict"])
    if problems:
        raise DataFormatError(f"{path} does not match its own widths {meta['widths']}:\n  " + "\n  ".join(problems[:40]))
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}, strict=True)
    return net, meta
