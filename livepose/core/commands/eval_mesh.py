"""``livepose eval-mesh PRED GT``: the NeuralRecon metrics of one predicted mesh against one GT mesh.

Prints one JSON object with acc, comp, chamfer, prec, recall, fscore (metres / fractions).
Both files are read as their vertices (a mesh or a point cloud: PLY, OBJ, OFF, STL, GLB ...).
A ground truth without vertices is an error (nothing to score against), never a perfect score.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from livepose.core.errors import DataFormatError


def load_points(path: str, what: str) -> np.ndarray:
    """(N, 3) vertices of the mesh or point cloud in ``path``; DataFormatError naming the file."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise DataFormatError(f"{what} file {p}: not found (expected a mesh or point cloud, e.g. a .ply)")
    try:
        obj = trimesh.load(str(p), process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise DataFormatError(f"{what} file {p}: cannot be read as a mesh or point cloud ({type(exc).__name__}: {exc})") from None
    if isinstance(obj, trimesh.Scene):
        geoms = [g for g in obj.dump() if hasattr(g, "vertices")] if len(obj.geometry) else []
        verts = np.concatenate([np.asarray(g.vertices) for g in geoms]) if geoms else np.zeros((0, 3))
    elif hasattr(obj, "vertices"):
        verts = np.asarray(obj.vertices)
    else:
        raise DataFormatError(f"{what} file {p}: holds a {type(obj).__name__}, expected a mesh or point cloud")
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3) if np.size(verts) else np.zeros((0, 3))
    if not np.isfinite(verts).all():
        raise DataFormatError(f"{what} file {p}: {int((~np.isfinite(verts).all(axis=1)).sum())} vertices are not finite")
    return verts


def main(argv: list[str]) -> int:
    from livepose.core.evaluation.metrics import METRIC_KEYS, mesh_metrics

    parser = argparse.ArgumentParser(prog="livepose eval-mesh", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pred", help="predicted mesh (or point cloud) file")
    parser.add_argument("gt", help="ground-truth mesh (or point cloud) file")
    parser.add_argument("--threshold", type=float, default=0.05, help="precision / recall distance in metres (default 0.05)")
    parser.add_argument("--downsample", type=float, default=0.02, help="voxel downsampling in metres, 0 = none (default 0.02)")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.threshold) and args.threshold > 0):
        parser.error(f"--threshold: expected a positive finite distance in metres, got {args.threshold}")
    if not (math.isfinite(args.downsample) and args.downsample >= 0):
        parser.error(f"--downsample: expected a finite voxel size >= 0 metres (0 = none), got {args.downsample}")
    pred = load_points(args.pred, "PRED")
    gt = load_points(args.gt, "GT")
    if len(gt) == 0:
        raise DataFormatError(f"GT file {args.gt}: holds no vertices, so there is nothing to score against (not scored)")
    m = mesh_metrics(pred, gt, threshold=args.threshold, downsample=args.downsample)
    print(json.dumps({k: m[k] for k in METRIC_KEYS}))
    return 0
