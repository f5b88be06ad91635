"""NeuralRecon as a livepose method: scene state, G+ integrator, learned G- de-integrator.

F+ (integrate) runs the fragment pass with the fusion GRU G+; F- (deintegrate) runs it on
the stale bundle, back-projected with the poses it was integrated with, through the
de-integration GRU G-. Both rewrite the same :class:`~.model.SceneState`. Poses are 4x4
camera-to-world matrices in metres with OpenCV camera axes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch

from livepose.core.device import resolve_device
from livepose.core.errors import DataFormatError
from livepose.core.interfaces import Bundle, Deintegrator, Integrator, MethodParts, Reconstruction
from livepose.core.validation import node_from_config
from livepose.plugins.neuralrecon.config import NeuralReconMethodConfig
from livepose.plugins.neuralrecon.model import NeuralRecon, NeuralReconConfig, SceneState, extract_mesh

__all__ = ["NeuralReconScene", "NeuralReconIntegrator", "NeuralReconDeintegrator", "build", "load_model",
           "DEFAULT_WEIGHTS", "INTEGRATED_WEIGHTS", "STATIC_WEIGHTS", "weights_path"]

#: the shipped model (``weights=default``): fine-tuned with the paper's live target (``method.train.target=live``)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "neuralrecon_livepose_live.pt"
#: the previous default (``weights=integrated``): trained with ``method.train.target=integrated`` (docs/neuralrecon.md)
INTEGRATED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "neuralrecon_livepose_integrated.pt"
#: the shipped model trained on static poses only (``weights=static``; Table 2 row c, docs/neuralrecon.md)
STATIC_WEIGHTS = Path(__file__).resolve().parent / "weights" / "neuralrecon_livepose_static.pt"


class NeuralReconScene(Reconstruction):
    """R_t: the per-level sparse GRU hidden states and the global TSDF map."""

    def __init__(self, model: NeuralRecon) -> None:
        self.model = model
        self.state: SceneState = model.new_state()

    def extract_mesh(self):
        return extract_mesh(self.state, self.model.cfg.voxel_size)

    def state_dict(self) -> dict[str, Any]:
        """Copies on the CPU, whatever ``method.device``: a session saved on a GPU loads on a CPU."""
        s = self.state
        cpu = _cpu_copy
        return {"hidden_coords": [cpu(c) for c in s.hidden_coords], "hidden_feats": [cpu(f) for f in s.hidden_feats],
                "tsdf_coords": cpu(s.tsdf_coords), "tsdf_values": cpu(s.tsdf_values),
                "site_counts": [cpu(c) for c in s.site_counts], "tracked": s.tracked,
                "bundle_sites": {k: [[cpu(t) for t in rec] for rec in v] for k, v in s.bundle_sites.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        n = len(self.model.channels)
        for key in ("hidden_coords", "hidden_feats", "tsdf_coords", "tsdf_values"):
            if key not in state:
                raise DataFormatError(f"neuralrecon scene state: missing {key!r}")
        if len(state["hidden_coords"]) != n or len(state["hidden_feats"]) != n:
            raise DataFormatError(f"neuralrecon scene state: expected {n} levels of hidden state")
        counts = state.get("site_counts")  # absent in states saved before site bookkeeping
        if counts is not None and (len(counts) != n or any(len(c) != len(h) for c, h in zip(counts, state["hidden_coords"]))):
            raise DataFormatError("neuralrecon scene state: site_counts must hold one count per hidden site and level")
        dev = self.model.device  # a state saved on another device is moved to the network's
        self.state = SceneState([torch.as_tensor(c, device=dev).long() for c in state["hidden_coords"]],
                                [torch.as_tensor(f, device=dev).float() for f in state["hidden_feats"]],
                                torch.as_tensor(state["tsdf_coords"], device=dev).long(),
                                torch.as_tensor(state["tsdf_values"], device=dev).float(),
                                site_counts=[torch.as_tensor(c, device=dev).int() for c in counts] if counts is not None else [],
                                bundle_sites={k: [[torch.as_tensor(t, device=dev).long() for t in rec] for rec in v]
                                              for k, v in dict(state.get("bundle_sites") or {}).items()},
                                tracked=bool(state.get("tracked", False)))

    def memory_bytes(self) -> int:
        return self.state.memory_bytes()


def _cpu_copy(t: torch.Tensor) -> torch.Tensor:
    """A detached copy of ``t`` on the CPU (a copy on the CPU too: the saved state never aliases the live one)."""
    return t.detach().to("cpu", copy=True)


def _check_scene(reconstruction: Reconstruction) -> NeuralReconScene:
    if not isinstance(reconstruction, NeuralReconScene):
        raise TypeError(f"neuralrecon needs its own NeuralReconScene, got {type(reconstruction).__name__}")
    return reconstruction


class _FragmentRunner:
    mode = "integrate"

    def __init__(self, model: NeuralRecon, exact_site_removal: bool = False, empty_fragment: str = "keep") -> None:
        self.model = model
        self.exact_site_removal = exact_site_removal
        self.empty_fragment = empty_fragment
        self.deleted_sites: list[int] = []  # per level, summed over the run's de-integrations
        self.empty_fragments = 0  # passes in which no voxel survived an occupancy test

    def _run(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        scene = _check_scene(reconstruction)
        if len(bundle) == 0:
            return
        images, ks = self.model.prepare_views([f.image for f in bundle.frames], [f.intrinsics for f in bundle.frames])
        self.model.eval()
        with torch.no_grad():
            result = self.model.process_fragment(scene.state, images, ks, bundle.poses, mode=self.mode,
                                                 key=bundle.bundle_id if self.exact_site_removal else None,
                                                 empty_fragment=self.empty_fragment)
        self.empty_fragments += int(result.empty)
        for i, n in enumerate(result.deleted_sites):
            if i == len(self.deleted_sites):
                self.deleted_sites.append(0)
            self.deleted_sites[i] += n


class NeuralReconIntegrator(_FragmentRunner, Integrator):
    """F+ = G+(R, BackProj(E(B))) with the bundle's current poses."""

    mode = "integrate"

    def integrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        self._run(reconstruction, bundle)


class NeuralReconDeintegrator(_FragmentRunner, Deintegrator):
    """F- = G-(R, BackProj(E(B_stale))): learned removal of a bundle, with its stale poses."""

    mode = "deintegrate"

    def deintegrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        self._run(reconstruction, bundle)


def load_model(weights: Optional[str | Path], overrides: Optional[Mapping[str, Any]] = None,
               device: torch.device | str = "cpu") -> NeuralRecon:
    """A NeuralRecon in eval mode on ``device`` from a livepose weights file (``final.pt`` of the training).

    The file's ``meta.model`` config gives the architecture; ``overrides`` (the method's
    ``model`` node) may change inference settings such as ``n_vox`` or ``thresholds``.
    ``weights=None`` builds untrained weights (tests only). The file is read on the CPU.
    """
    overrides = {k: v for k, v in dict(overrides or {}).items() if v is not None}
    if weights is None:
        return NeuralRecon(NeuralReconConfig.from_mapping(overrides)).to(device).eval()
    from livepose.core.training import load_final_weights

    path = Path(weights)
    blob = load_final_weights(path)  # names the file when missing, unreadable or malformed
    model_cfg = dict(blob["meta"].get("model", {}))
    model_cfg.update(overrides)
    model = NeuralRecon(NeuralReconConfig.from_mapping(model_cfg))
    try:
        model.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        raise DataFormatError(f"{path}: weights do not fit the configured network: {exc}") from exc
    return model.to(device).eval()


def weights_path(cfg: NeuralReconMethodConfig) -> Optional[Path]:
    """The weights file ``cfg`` names: the shipped one for ``default`` (or null) / ``integrated`` / ``static``; None = untrained."""
    if cfg.untrained:
        return None
    if cfg.weights in ("default", "", None):
        return DEFAULT_WEIGHTS
    if cfg.weights == "static":
        return STATIC_WEIGHTS
    if cfg.weights == "integrated":
        return INTEGRATED_WEIGHTS
    return Path(cfg.weights)


def build(cfg: NeuralReconMethodConfig | Mapping[str, Any]) -> MethodParts:
    """MethodParts from a :class:`~.config.NeuralReconMethodConfig` (a mapping of its fields is checked into one)."""
    if not isinstance(cfg, NeuralReconMethodConfig):
        cfg = node_from_config(NeuralReconMethodConfig, cfg, "method", label="method=neuralrecon")
    device = resolve_device(cfg.device, "method.device")  # before the weights: a bad device fails first
    weights = weights_path(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    exact, empty = cfg.exact_site_removal, cfg.empty_fragment
    model = load_model(weights, cfg.model.given(), device)
    deintegrator = NeuralReconDeintegrator(model, exact)
    integrator = NeuralReconIntegrator(model, exact, empty)
    return MethodParts(
        new_reconstruction=lambda: NeuralReconScene(model),
        integrator=integrator,
        deintegrator=deintegrator,
        stats=lambda: {"sites_deleted_per_level": list(deintegrator.deleted_sites),
                       "empty_fragments_integrate": integrator.empty_fragments,
                       "empty_fragments_deintegrate": deintegrator.empty_fragments},
        info={"integration": "non-linear (features)", "weights": str(weights) if weights else "untrained",
              "model": model.cfg.to_dict(), "exact_site_removal": exact, "empty_fragment": empty,
              "device": str(device)},
    )
