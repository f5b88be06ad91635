"""Loading DeepVideoMVS weights (FusionNet or PairNet): the official files, or a livepose weights file.

Official DeepVideoMVS weights are plain ``state_dict`` files, one per module (FusionNet:
``0_feature_extractor`` ... ``4_decoder``; PairNet: ``0_feature_extractor`` ... ``3_decoder``;
legacy or zip torch serialisation); they only fit the default widths. A livepose weights
file (``final.pt`` of ``livepose train`` or its float16 export, the core's format) is
``{"state_dict": network state, "meta": {"network": "fusion" | "pair", "widths": ..., "image_size":
[h, w], ...}}``, so it also carries reduced architectures. Files written before ``meta.network``
existed (the first shipped FusionNet) are told apart by their keys: only FusionNet has ``lstm_fusion.*``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.fpn import upgrade_fpn_keys
from livepose.core.nn.layers import state_dict_mismatches

from .model import NETWORKS, SHARED_MODULES, FusionNet, FusionNetWidths, PairNet, build_network

__all__ = ["DEFAULT_WEIGHTS", "PAIR_WEIGHTS", "default_weights", "load_official_weights", "load_checkpoint",
           "load_shared_modules", "save_checkpoint", "checkpoint_meta", "checkpoint_network", "official_state_dicts"]

_WEIGHTS = Path(__file__).resolve().parent / "weights"
#: the FusionNet shipped with the plugin (trained with ``livepose train method=deepvideomvs``)
DEFAULT_WEIGHTS = _WEIGHTS / "fusionnet_synthetic.pt"
#: the PairNet shipped with the plugin (``livepose train method=deepvideomvs method.network=pair``)
PAIR_WEIGHTS = _WEIGHTS / "pairnet_synthetic.pt"

def default_weights(network: str) -> Path:
    """The shipped weights file of ``network`` (``fusion`` | ``pair``)."""
    return {"fusion": DEFAULT_WEIGHTS, "pair": PAIR_WEIGHTS}[network]


def _torch_load(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise DataFormatError(f"{path}: cannot be read as a torch state dict with weights_only=True ({exc})") from exc


def official_state_dicts(net: FusionNet | PairNet) -> dict[str, dict[str, torch.Tensor]]:
    """``{file name: module state dict}`` in the official layout (what a folder would hold)."""
    return {name: getattr(net, attr).state_dict() for name, attr in net.module_files.items()}


def load_official_weights(net: FusionNet | PairNet, weights_dir: Path | str) -> None:
    """Load the official files of ``weights_dir`` (five for FusionNet, four for PairNet) strictly into ``net``.

    Raises:
        DataFormatError: naming every missing file, and every missing / unexpected key and
            shape mismatch per file (nothing is loaded then).
    """
    folder = Path(weights_dir)
    files = net.module_files
    kind = f"the {net.network} network (method.network={net.network})"
    if not folder.is_dir():
        raise DataFormatError(f"method.weights_dir={folder}: not a folder (expected the {len(files)} files of {kind}: "
                              f"{', '.join(files)})")
    missing = [name for name in files if not (folder / name).is_file()]
    if missing:
        other = [k for k, cls in NETWORKS.items() if k != net.network and all((folder / n).is_file() for n in cls.module_files)]
        hint = f"; the folder holds the official files of the {other[0]} network instead" if other else ""
        raise DataFormatError(f"method.weights_dir={folder}: missing official weight file(s) {', '.join(missing)} "
                              f"of {kind}{hint}")
    loaded: dict[str, dict] = {}
    problems: list[str] = []
    for name, attr in files.items():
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
            f"method.weights_dir={folder} does not fit {type(net).__name__} with widths {net.widths.as_dict()} "
            f"({len(problems)} problems):\n  {shown}{more}"
        )
    for attr, state in loaded.items():
        getattr(net, attr).load_state_dict(state, strict=True)


def save_checkpoint(net: FusionNet | PairNet, path: Path | str, image_size: tuple[int, int], meta: Optional[dict] = None) -> None:
    """Write ``net`` as a livepose weights file (the layout of ``final.pt``), e.g. a network built by hand in a test."""
    blob = {"state_dict": net.state_dict(), "meta": {**(meta or {}), **checkpoint_meta(net, image_size)}}
    torch.save(blob, Path(path))


def checkpoint_meta(net: FusionNet | PairNet, image_size: tuple[int, int]) -> dict[str, Any]:
    """What :func:`load_checkpoint` needs beside the weights to rebuild ``net``: its kind, widths and input size."""
    return {"network": net.network, "widths": net.widths.as_dict(), "image_size": [int(image_size[0]), int(image_size[1])]}


def checkpoint_network(blob: dict[str, Any], path: Path, key: str) -> str:
    """The network kind a loaded weights file holds: ``meta.network``, else (older files) inferred from its keys."""
    kind = blob["meta"].get("network")
    if kind is None:
        return "fusion" if any(k.startswith("lstm_fusion.") for k in blob["state_dict"]) else "pair"
    if kind not in NETWORKS:
        raise DataFormatError(f"{key}: {path}: meta.network={kind!r} is not a DeepVideoMVS network "
                              f"(expected {' | '.join(NETWORKS)})")
    return str(kind)


def _read(path: Path, key: str) -> dict[str, Any]:
    from livepose.core.training.recipe import load_final_weights

    try:
        blob = load_final_weights(path)
    except DataFormatError as exc:
        raise DataFormatError(f"{key}: {exc}") from None
    if not isinstance(blob["meta"].get("widths"), dict):
        raise DataFormatError(f"{key}: {path}: expected a livepose DeepVideoMVS checkpoint "
                              f"{{'state_dict', 'meta': {{'network', 'widths', ...}}}}")
    return blob


def _widths(meta: dict[str, Any], path: Path) -> FusionNetWidths:
    try:
        return FusionNetWidths(**meta["widths"])
    except TypeError as exc:
        raise DataFormatError(f"{path}: meta.widths is not a DeepVideoMVS width set: {exc}") from exc


def load_checkpoint(path: Path | str, key: str = "method.weights",
                    network: Optional[str] = None) -> tuple[FusionNet | PairNet, dict]:
    """Build the network a livepose weights file describes (``meta.network``, ``meta.widths``) and load it strictly.

    The file is read by the core's :func:`~livepose.core.training.load_final_weights`
    (``weights_only``, float16 exports cast back to float32); errors name ``key`` (the
    config key that gave the path) and the file.

    Args:
        network: the kind the caller needs (``method.network``); a file of the other kind
            is a DataFormatError naming ``key``, ``method.network`` and what the file holds.

    Returns:
        (net, meta), ``meta["network"]`` filled in for older files.
    """
    path = Path(path)
    blob = _read(path, key)
    meta = blob["meta"]
    kind = checkpoint_network(blob, path, key)
    if network is not None and kind != network:
        raise DataFormatError(
            f"{key}={path} holds a {kind} network ({NETWORKS[kind].__name__} weights, "
            f"meta.network={kind}), but method.network={network} needs {NETWORKS[network].__name__} weights: give a {network} "
            f"weights file (the shipped one is {default_weights(network).name}) or set method.network={kind}"
        )
    net = build_network(kind, _widths(meta, path))
    problems = state_dict_mismatches(net, blob["state_dict"])
    if problems:
        raise DataFormatError(f"{path} does not match its own {kind} network at widths {meta['widths']}:\n  "
                              + "\n  ".join(problems[:40]))
    net.load_state_dict(blob["state_dict"], strict=True)
    return net, {**meta, "network": kind}


def load_shared_modules(path: Path | str, network: str, key: str = "method.train.init") -> tuple[FusionNet | PairNet, list[str]]:
    """A ``network`` built at the widths of the weights file ``path``, its modules loaded from the file.

    A file of the same kind loads whole. A file of the other kind gives only the modules
    both networks have (:data:`SHARED_MODULES`: features, shrinker, encoder, decoder); the
    LSTM of a FusionNet stays freshly initialised, or is dropped for a PairNet. Returns the
    network and the names of the modules taken from the file.
    """
    path = Path(path)
    blob = _read(path, key)
    kind = checkpoint_network(blob, path, key)
    if kind == network:
        net, _ = load_checkpoint(path, key, network)
        return net, [name for name, _ in net.named_children()]
    source, _ = load_checkpoint(path, key, kind)
    net = build_network(network, source.widths)
    for name in SHARED_MODULES:
        getattr(net, name).load_state_dict(getattr(source, name).state_dict(), strict=True)
    return net, list(SHARED_MODULES)
