"""Load the original NeuralRecon checkpoint (``model_000047.ckpt`` layout) into our modules.

The original saves ``{'epoch', 'model': state_dict, 'optimizer'}`` from a DataParallel
wrapper, so keys start with ``module.``. Our module tree keeps the original's names;
two things differ and are converted here:

- torchsparse ``spnn.Conv3d`` stores ``kernel`` (k^3, Cin, Cout) (or (Cin, Cout) for k=1);
  ours is ``weight`` in the dense Conv3d layout (``livepose.core.nn.sparse``);
- G- (``gru_fusion.defusion_nets``) does not exist in the original: it stays as built
  (reported under ``not_in_checkpoint``) and must be trained.

Caveat: the original's sparse convs run in an "aligned camera" frame, ours on the
world-aligned grid (see ``sparse_net``), so the 3D kernels' axes are not the same
physical directions; the mapping is exact for the tensors, not for the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

import torch
from torch import nn

from livepose.core.errors import DataFormatError
from livepose.core.nn.sparse import SparseConv3d, torchsparse_kernel_to_dense

__all__ = ["LoadReport", "map_official_state_dict", "load_official_checkpoint"]


@dataclass
class LoadReport:
    """What happened to every key: loaded, unmapped (in the file, no place in ours),
    shape mismatches (our key, file shape, our shape), and our keys the file lacks."""

    loaded: list = field(default_factory=list)
    unmapped: list = field(default_factory=list)
    shape_mismatch: list = field(default_factory=list)
    not_in_checkpoint: list = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"loaded {len(self.loaded)} tensors"]
        if self.unmapped:
            lines.append(f"{len(self.unmapped)} checkpoint keys could not be mapped: " + ", ".join(self.unmapped))
        if self.shape_mismatch:
            lines.append("shape mismatches: " + ", ".join(f"{k} {a} vs ours {b}" for k, a, b in self.shape_mismatch))
        if self.not_in_checkpoint:
            lines.append(f"{len(self.not_in_checkpoint)} of our tensors are not in the checkpoint (kept as built): "
                         + ", ".join(self.not_in_checkpoint))
        return "\n".join(lines)


def map_official_state_dict(model: nn.Module, official: Mapping[str, torch.Tensor]) -> tuple[dict, LoadReport]:
    """Translate an original-layout state dict into ours. Returns (our_state_dict_subset, report)."""
    ours = model.state_dict()
    report = LoadReport()
    mapped: dict[str, torch.Tensor] = {}
    for key, value in official.items():
        k = key[len("module."):] if key.startswith("module.") else key
        if not isinstance(value, torch.Tensor):
            report.unmapped.append(key)
            continue
        if k.endswith(".kernel"):
            prefix = k[: -len(".kernel")]
            target = prefix + ".weight"
            try:
                module = model.get_submodule(prefix)
            except AttributeError:
                module = None
            if not isinstance(module, SparseConv3d):
                report.unmapped.append(key)
                continue
            try:
                value = torchsparse_kernel_to_dense(value, transposed=module.transposed)
            except ValueError:
                report.shape_mismatch.append((target, tuple(value.shape), tuple(ours[target].shape)))
                continue
        else:
            target = k
        if target not in ours:
            report.unmapped.append(key)
            continue
        if tuple(value.shape) != tuple(ours[target].shape):
            report.shape_mismatch.append((target, tuple(value.shape), tuple(ours[target].shape)))
            continue
        mapped[target] = value.to(ours[target].dtype)
        report.loaded.append(target)
    report.not_in_checkpoint = sorted(set(ours) - set(mapped))
    return mapped, report


def load_official_checkpoint(model: nn.Module, source: Union[str, Path, Mapping[str, Any]]) -> LoadReport:
    """Load an original checkpoint (a path, or the loaded dict) into ``model``; returns the report.

    Raises :class:`DataFormatError` naming the file when it is not a state dict.
    """
    what = str(source) if isinstance(source, (str, Path)) else "the given checkpoint"
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise DataFormatError(f"{path}: NeuralRecon checkpoint not found")
        try:
            source = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a format error
            raise DataFormatError(f"{path}: cannot be read as a torch checkpoint: {exc}") from exc
    state = source.get("model", source) if isinstance(source, Mapping) else None
    if not isinstance(state, Mapping) or not state:
        raise DataFormatError(f"{what}: expected a state dict or {{'model': state_dict}}, got {type(source).__name__}")
    mapped, report = map_official_state_dict(model, state)
    model.load_state_dict(mapped, strict=False)
    return report
