"""Loading FusionNet weights: the five official files, or a livepose weights file.

Official DeepVideoMVS weights are five plain ``state_dict`` files (``0_feature_extractor``
... ``4_decoder``, legacy or zip torch serialisation), one per module; they only fit
the default widths. A livepose weights file (``final.pt`` of ``livepose train`` or its
float16 export, the core's format) is ``{"state_dict": FusionNet state, "meta": {"widths":
..., "image_size": [h, w], ...}}``, so it also carries reduced architectures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.fpn import upgrade_fpn_keys
from livepose.core.nn.layers import state_dict_mismatches

from .model import MODULE_FILES, FusionNet, FusionNetWidths

__all__ = ["DEFAULT_WEIGHTS", "load_official_weights", "load_checkpoint", "save_checkpoint", "checkpoint_meta",
           "official_state_dicts"]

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


def save_checkpoint(net: FusionNet, path: Path | str, image_size: tuple[int, int], meta: Optional[dict] = None) -> None:
    """Write ``net`` as a livepose weights file (the layout of ``final.pt``), e.g. a network built by hand in a test."""
    blob = {"state_dict": net.state_dict(), "meta": {**(meta or {}), **checkpoint_meta(net, image_size)}}
    torch.save(blob, Path(path))


def checkpoint_meta(net: FusionNet, image_size: tuple[int, int]) -> dict[str, Any]:
    """What :func:`load_checkpoint` needs beside the weights to rebuild ``net``: its widths and input size."""
    return {"widths": net.widths.as_dict(), "image_size": [int(image_size[0]), int(image_size[1])]}


def load_checkpoint(path: Path | str, key: str = "method.weights") -> tuple[FusionNet, dict]:
    """Build the FusionNet a livepose weights file describes (``meta.widths``) and load it strictly; return (net, meta).

    The file is read by the core's :func:`~livepose.core.training.load_final_weights`
    (``weights_only``, float16 exports cast back to float32); errors name ``key`` (the
    config key that gave the path) and the file.
    """
    from livepose.core.training.recipe import load_final_weights

    path = Path(path)
    try:
        blob = load_final_weights(path)
    except DataFormatError as exc:
        raise DataFormatError(f"{key}: {exc}") from None
    meta = blob["meta"]
    if not isinstance(meta.get("widths"), dict):
        raise DataFormatError(f"{key}: {path}: expected a livepose FusionNet checkpoint {{'state_dict', 'meta': {{'widths', ...}}}}")
    try:
        widths = FusionNetWidths(**meta["widths"])
    except TypeError as exc:
        raise DataFormatError(f"{path}: meta.widths is not a FusionNet width set: {exc}") from exc
    net = FusionNet(widths)
    problems = state_dict_mismatches(net, blob["state_dict"])
    if problems:
        raise DataFormatError(f"{path} does not match its own widths {meta['widths']}:\n  " + "\n  ".join(problems[:40]))
    net.load_state_dict(blob["state_dict"], strict=True)
    return net, meta
