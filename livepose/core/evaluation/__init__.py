"""The standard online evaluation (docs/evaluation.md): live ground truth (paper Eq. 1),
trimming, NeuralRecon mesh metrics per checkpoint, and the paper's Table 1.

API used by the runner::

    from livepose.core.evaluation import OnlineEvaluator, mesh_metrics, format_table
    ev = OnlineEvaluator(cfg.eval, dataset)
    row = ev.checkpoint(t, pred_mesh, poses)   # poses: (t+1, 4, 4) current estimates at t
    ev.rows, ev.summary(), ev.gt_mesh(), ev.elapsed_s, ev.state_dict(), ev.load_state_dict(d)

Names are imported lazily so that ``from livepose.core.evaluation.metrics import ...``
(a leaf) does not pull in Open3D or the TSDF engine.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "OnlineEvaluator": "livepose.core.evaluation.evaluator",
    "eval_config": "livepose.core.evaluation.evaluator",
    "LiveGroundTruth": "livepose.core.evaluation.live_gt",
    "MeshTrimmer": "livepose.core.evaluation.trim",
    "render_depths": "livepose.core.evaluation.trim",
    "mesh_metrics": "livepose.core.evaluation.metrics",
    "voxel_downsample": "livepose.core.evaluation.metrics",
    "METRIC_KEYS": "livepose.core.evaluation.metrics",
    "EMPTY_DISTANCE_M": "livepose.core.evaluation.metrics",
    "format_table": "livepose.core.evaluation.table",
    "aggregate_rows": "livepose.core.evaluation.table",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
