"""``save_meshes=checkpoints``: a numbered PLY of the prediction and of the live GT per checkpoint.

For people who watch the surfaces with other tools (MeshLab, Blender, Open3D): the run
folder gets ``checkpoint_meshes/mesh_NNNN.ply`` (the method's mesh) and ``gt_NNNN.ply``
(the live ground truth it was scored against), NNNN the checkpoint index (the row of
checkpoints.csv), and ``index.csv`` mapping each index to its time step and kinds.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from livepose.core.atomic import ensure_dir, replacing
from livepose.core.callbacks import RunCallback, RunContext

__all__ = ["CheckpointMeshes", "MESH_SEQUENCE_DIR"]

MESH_SEQUENCE_DIR = "checkpoint_meshes"


def mesh_names(k: int) -> tuple[str, str]:
    """The prediction's and the ground truth's file names of checkpoint ``k``."""
    return f"mesh_{k:04d}.ply", f"gt_{k:04d}.ply"


class CheckpointMeshes(RunCallback):
    """Writes the mesh pair of every checkpoint into ``folder`` (atomically, file by file)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def on_run_start(self, ctx: RunContext) -> None:
        ensure_dir(self.folder)

    def on_checkpoint(self, ctx: RunContext, t: int, row: dict[str, Any]) -> None:
        k = len(ctx.rows) - 1  # the runner appended this checkpoint's row (a resumed run goes on counting)
        pred_name, gt_name = mesh_names(k)
        _export(ctx.session.mesh(), self.folder / pred_name)
        if ctx.evaluator is not None:
            _export(ctx.evaluator.gt_mesh(), self.folder / gt_name)
        self._write_index(ctx)

    def _write_index(self, ctx: RunContext) -> None:
        with replacing(self.folder / "index.csv") as tmp, tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["checkpoint", "t", "kinds", "fscore", "mesh", "gt"])
            for k, r in enumerate(ctx.rows):
                pred_name, gt_name = mesh_names(k)
                if not (self.folder / pred_name).is_file():
                    continue  # a resumed run's earlier checkpoints, written without save_meshes=checkpoints
                fscore = r.get("fscore")
                w.writerow([k, r["t"], r["kinds"], "" if fscore is None else f"{fscore:.6g}", pred_name,
                            gt_name if (self.folder / gt_name).is_file() else ""])


def _export(mesh: Any, path: Path) -> None:
    with replacing(path) as tmp:
        mesh.export(tmp, file_type="ply")
