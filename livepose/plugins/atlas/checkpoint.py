"""Load the official Atlas Lightning checkpoint (``final.ckpt``) into :class:`AtlasNet`.

Official keys (METHODS.md section 6) differ from ours only in the 2D ResNet, which the
original takes from detectron2:

====================================================  ==========================================
official                                              livepose
====================================================  ==========================================
``backbone2d.0.bottom_up.stem.conv1.weight``          ``backbone2d.0.bottom_up.conv1.weight``
``backbone2d.0.bottom_up.stem.conv1.norm.*``          ``backbone2d.0.bottom_up.bn1.*``
``backbone2d.0.bottom_up.res{N}.{M}.conv{k}.weight``  ``backbone2d.0.bottom_up.layer{N-1}.{M}.conv{k}.weight``
``backbone2d.0.bottom_up.res{N}.{M}.conv{k}.norm.*``  ``backbone2d.0.bottom_up.layer{N-1}.{M}.bn{k}.*``
``...res{N}.{M}.shortcut.weight`` / ``.shortcut.norm.*``  ``...layer{N-1}.{M}.downsample.0.weight`` / ``.downsample.1.*``
====================================================  ==========================================

Everything else (``fpn_lateral*``, ``fpn_output*``, ``backbone2d.1.p*``, ``backbone3d.*``,
``heads3d.heads.0.decoders.*``) keeps its name. The TSDF head weights are negated
because the original's TSDF sign is the opposite of livepose's. Keys that cannot be
mapped (the semantic-segmentation head, a shape that differs from a reduced model, an
unknown name) are reported, never silently dropped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

import torch

from livepose.core.errors import DataFormatError
from livepose.plugins.atlas.model import AtlasNet

_STEM = re.compile(r"^backbone2d\.0\.bottom_up\.stem\.conv1\.(weight|norm\.(\w+))$")
_RES = re.compile(r"^backbone2d\.0\.bottom_up\.res([2-5])\.(\d+)\.(conv[123]|shortcut)\.(weight|norm\.(\w+))$")
_HEAD = re.compile(r"^heads3d\.heads\.0\.decoders\.\d+\.weight$")


@dataclass
class MappingReport:
    """What :func:`load_official_state_dict` did.

    Attributes:
        loaded: our keys that received a value.
        unmapped: official keys that were not used, each with the reason.
        missing: our keys that nothing filled (they keep their current values).
    """

    loaded: list[str] = field(default_factory=list)
    unmapped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"loaded {len(self.loaded)} tensors; {len(self.unmapped)} official keys unmapped; {len(self.missing)} of ours missing"]
        lines += [f"  unmapped {k}: {why}" for k, why in sorted(self.unmapped.items())]
        lines += [f"  missing  {k}" for k in self.missing]
        return "\n".join(lines)


def official_to_livepose_key(key: str) -> str:
    """Our name for an official key (unchanged when it already matches)."""
    for prefix in ("model.", "module."):
        if key.startswith(prefix):
            key = key[len(prefix) :]
    m = _STEM.match(key)
    if m:
        return "backbone2d.0.bottom_up." + ("conv1.weight" if m.group(1) == "weight" else f"bn1.{m.group(2)}")
    m = _RES.match(key)
    if m:
        stage, block, conv, _, norm_field = m.groups()
        base = f"backbone2d.0.bottom_up.layer{int(stage) - 1}.{block}."
        if conv == "shortcut":
            return base + ("downsample.0.weight" if norm_field is None else f"downsample.1.{norm_field}")
        k = conv[-1]
        return base + (f"conv{k}.weight" if norm_field is None else f"bn{k}.{norm_field}")
    return key


def read_checkpoint(path: Union[str, Path]) -> dict[str, torch.Tensor]:
    """The state dict of a Lightning checkpoint (``{'state_dict': ...}``) or a plain one."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: Atlas checkpoint not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a bad file
        raise DataFormatError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if isinstance(obj, Mapping) and "state_dict" in obj:
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise DataFormatError(f"{path}: expected a state dict of tensors (or a Lightning checkpoint holding one)")
    return dict(obj)


def load_official_state_dict(net: AtlasNet, official: Mapping[str, Any]) -> MappingReport:
    """Copy every official tensor whose mapped name and shape match ``net`` into it.

    ``official`` is a state dict or a whole Lightning checkpoint dict.
    """
    if "state_dict" in official and isinstance(official["state_dict"], Mapping):
        official = official["state_dict"]
    ours = net.state_dict()
    report = MappingReport()
    new_state = {}
    for key, value in official.items():
        if not isinstance(value, torch.Tensor):
            report.unmapped[key] = f"not a tensor ({type(value).__name__})"
            continue
        target = official_to_livepose_key(key)
        if target not in ours:
            report.unmapped[key] = f"no livepose parameter {target!r}" if target != key else "no livepose parameter of that name"
            continue
        if tuple(value.shape) != tuple(ours[target].shape):
            report.unmapped[key] = f"shape {tuple(value.shape)} != livepose {tuple(ours[target].shape)} at {target!r}"
            continue
        if target in new_state:
            report.unmapped[key] = f"duplicate: {target!r} already filled"
            continue
        value = value.to(ours[target].dtype)
        if _HEAD.match(target):
            value = -value  # Atlas: positive behind the surface; livepose: positive in front
        new_state[target] = value
    report.loaded = sorted(new_state)
    # BatchNorm's num_batches_tracked is bookkeeping the original's FrozenBN does not store.
    report.missing = sorted(k for k in ours if k not in new_state and not k.endswith("num_batches_tracked"))
    net.load_state_dict({**ours, **new_state})
    return report
