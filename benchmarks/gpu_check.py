"""The GPU check: each learned method's inference and 20 training steps, on the CPU and on the GPU.

Run by ``benchmarks/gpu_check.sh`` on a machine with a GPU (it also runs without one: then
only the CPU figures are printed, which checks the script itself). For each of
deepvideomvs, atlas and neuralrecon:

- inference: ``livepose run`` on the built-in synthetic scene (``dataset.n_frames`` frames,
  evaluation on at ``eval.stride=4``), once with ``device=cpu`` and once with ``device=cuda``;
  the wall time, the method's mean latency per new bundle, and the F-score of both (they
  must agree to float noise: the same weights, the same fusion on the CPU);
- training: 20 steps of ``livepose train`` with the method's default CPU training network
  on one synthetic room, on each device (``optim.amp`` as given), timed from the history
  (the loop only, not the data loading or the final validation).

Prints one JSON line per measurement and writes them all to ``--out`` (default
``$OUT/gpu_check.jsonl`` when ``OUT`` is set). Figures go into docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

METHODS = ("deepvideomvs", "atlas", "neuralrecon")


def _devices() -> list[str]:
    import torch

    return ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]


def _sync() -> None:
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()


def inference(method: str, device: str, n_frames: int, work: Path) -> dict:
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    try:
        import open3d  # noqa: F401 - the evaluation's trimming casts rays with it
        evaluate = ["eval.stride=4"]
    except ImportError:  # the GPU image has no open3d: the meshes of both devices are compared instead
        evaluate = ["eval.enabled=false"]
    cfg = compose("run", [f"method={method}", "dataset=synthetic", f"dataset.n_frames={n_frames}", f"device={device}",
                          *evaluate, "save_meshes=true", "overwrite=true"])
    folder = work / f"run_{method}_{device}"
    _sync()
    t0 = time.perf_counter()
    metrics = run_online(cfg, folder)
    _sync()
    wall = time.perf_counter() - t0
    return {"check": "inference", "method": method, "device": device, "n_frames": n_frames, "wall_s": round(wall, 2),
            "latency_new_ms": metrics.get("latency_new_ms"), "latency_update_ms": metrics.get("latency_update_ms"),
            "fscore": metrics.get("fscore"), "n_bundles_new": metrics.get("n_bundles_new"),
            "mesh": str(folder / "mesh_final.ply")}


def agreement(cpu_mesh: str, gpu_mesh: str) -> dict:
    """F-score (5 cm) and Chamfer of the GPU run's final mesh against the CPU run's: the same method, two devices."""
    import trimesh

    from livepose.core.evaluation.metrics import mesh_metrics

    m = mesh_metrics(trimesh.load(gpu_mesh, process=False), trimesh.load(cpu_mesh, process=False), with_counts=True)
    return {"check": "cpu_vs_cuda_mesh", **{k: m[k] for k in ("fscore", "chamfer", "n_pred_points", "n_gt_points")}}


def training(method: str, device: str, steps: int, amp: str, work: Path) -> dict:
    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.plugins import get_method

    out = work / f"train_{method}_{device}"
    cfg = compose("train", [f"method={method}", f"device={device}", f"optim.steps={steps}", f"optim.amp={amp}",
                            "optim.progress=false", "optim.log_every=1", "optim.checkpoint_every=0",
                            "data.train_scenes=[{name:synthetic,seed:11,n_frames:120}]",
                            "data.val_scenes=[{name:synthetic,seed:101,n_frames:30}]", "data.val_max_frames=30",
                            f"out_dir={out}"])
    _sync()
    t0 = time.perf_counter()
    result = train_method(get_method(method), cfg)
    _sync()
    total = time.perf_counter() - t0
    history = [json.loads(s) for s in (out / "history.jsonl").read_text().splitlines()]
    losses = [r for r in history if "loss" in r]
    loop_s = losses[-1]["seconds"] if losses else None
    first_s = losses[0]["seconds"] if losses else None
    per_step = None if loop_s is None or len(losses) < 2 else (loop_s - first_s) / (losses[-1]["step"] - losses[0]["step"])
    return {"check": "train", "method": method, "device": device, "amp": amp, "steps": result.get("steps"),
            "loop_s": loop_s, "s_per_step_after_first": None if per_step is None else round(per_step, 4),
            "total_s": round(total, 1), "final_loss": result.get("final_loss")}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--frames", type=int, default=120, help="synthetic frames of the inference runs")
    parser.add_argument("--steps", type=int, default=20, help="training steps per method and device")
    parser.add_argument("--amp", default="off", help="optim.amp of the GPU training runs (off | bf16 | fp16)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    out_path = Path(args.out) if args.out else (Path(os.environ["OUT"]) / "gpu_check.jsonl" if os.environ.get("OUT") else None)
    import torch

    header = {"check": "machine", "python": platform.python_version(), "torch": torch.__version__,
              "cuda": torch.cuda.is_available(), "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
              "cpu_threads": torch.get_num_threads()}
    lines = [header]
    print(json.dumps(header), flush=True)
    failures = 0
    with tempfile.TemporaryDirectory(prefix="livepose-gpu-check-") as tmp:
        work = Path(tmp)
        for method in args.methods.split(","):
            meshes = {}
            for device in _devices():
                for job in (lambda: inference(method, device, args.frames, work),
                            lambda: training(method, device, args.steps, args.amp if device == "cuda" else "off", work)):
                    try:
                        line = job()
                    except Exception as exc:  # noqa: BLE001 - report and go on with the other checks
                        failures += 1
                        line = {"check": "error", "method": method, "device": device, "error": f"{type(exc).__name__}: {exc}"}
                    if "mesh" in line:
                        meshes[device] = line.pop("mesh")
                    lines.append(line)
                    print(json.dumps(line), flush=True)
            if len(meshes) == 2:
                line = {"method": method, **agreement(meshes["cpu"], meshes["cuda"])}
                lines.append(line)
                print(json.dumps(line), flush=True)
            if out_path is not None:
                out_path.parent.mkdir(parents=True, exist_ok=True)
                out_path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
