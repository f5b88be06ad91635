"""The factories behind the core pose-stream specs (``posestream=static | livepose | simulated``).

Each node is checked against its dataclass (:func:`~livepose.core.validation.node_from_config`):
an unknown key is an error listing the valid ones, and every value is typed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from livepose.core.errors import ConfigError
from livepose.core.posestream.stream import PoseStream
from livepose.core.validation import node_from_config, setting


@dataclass(frozen=True)
class StaticStreamConfig:
    """The ``posestream=static`` node: no settings (the ground truth, issued once per frame)."""


@dataclass(frozen=True)
class LiveposeStreamConfig:
    """The ``posestream=livepose`` node (configs/posestream/livepose.yaml)."""

    file: Optional[str] = setting(None, "the LivePose pose-stream file (relative paths: from the current directory)")


@dataclass(frozen=True)
class SimulatedStreamConfig:
    """The ``posestream=simulated`` node (configs/posestream/simulated.yaml)."""

    preset: str = setting("scannet_like", "scannet_like | mild | severe")
    seed: int = setting(0, "the stream is a pure function of ground truth, preset and seed", ge=0)
    fps: Optional[float] = setting(None, "frame rate for the preset's seconds; null = the dataset's (30 Hz if unknown)", gt=0)
    params: dict = setting({}, "per-field overrides of the preset (e.g. lost_per_min)")


def make_static(cfg: Any, dataset: Any) -> PoseStream:
    """``posestream=static``: the ground truth, each pose issued at its own frame."""
    from livepose.core.posestream.static import static_stream

    node_from_config(StaticStreamConfig, cfg, "posestream", label="posestream=static")
    return static_stream(dataset.gt_poses)


def make_livepose(cfg: Any, dataset: Any) -> PoseStream:
    """``posestream=livepose posestream.file=PATH``: a LivePose stream file (relative to the cwd)."""
    from livepose.core.posestream.fileformat import read_posestream
    from livepose.core.posestream.ops import complete_for_dataset

    c = node_from_config(LiveposeStreamConfig, cfg, "posestream", label="posestream=livepose")
    value = c.file
    if value in (None, "") and getattr(dataset, "livepose_stream_path", None) is not None:
        value = str(dataset.livepose_stream_path)  # the dataset ships the scene's stream (ScanNet)
    if value in (None, ""):
        raise ConfigError("posestream=livepose: posestream.file is required (a LivePose pose-stream file), e.g. posestream.file=poses.txt")
    path = Path(os.path.expanduser(str(value)))
    if not path.is_absolute():
        path = Path.cwd() / path
    stream = read_posestream(path)
    return complete_for_dataset(stream, len(dataset), source=str(path))


def make_simulated(cfg: Any, dataset: Any) -> PoseStream:
    """``posestream=simulated``: the SLAM simulator on the dataset's ground truth."""
    from livepose.core.posestream.simulator import params_from_config, simulate_stream

    c = node_from_config(SimulatedStreamConfig, cfg, "posestream", label="posestream=simulated")
    params = params_from_config({"preset": c.preset, "params": c.params})
    fps = c.fps if c.fps is not None else getattr(dataset, "fps", None)
    if fps is None:
        fps = 30.0
    if not fps > 0:
        raise ConfigError(f"posestream=simulated: the dataset's frame rate must be > 0, got {fps!r}; set posestream.fps")
    stream = simulate_stream(dataset.gt_poses, params, seed=c.seed, fps=float(fps))
    stream.meta["preset"] = c.preset
    return stream
