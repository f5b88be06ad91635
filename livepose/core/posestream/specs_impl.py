"""The factories behind the core pose-stream specs (``posestream=static | livepose | simulated``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from livepose.core.errors import ConfigError
from livepose.core.posestream.stream import PoseStream


def _plain(cfg: Any) -> dict:
    from livepose.core.datasets.io import plain_config

    return plain_config(cfg)


def make_livepose(cfg: Any, dataset: Any) -> PoseStream:
    """``posestream=livepose posestream.file=PATH``: a LivePose stream file (relative to the cwd)."""
    from livepose.core.posestream.fileformat import read_posestream
    from livepose.core.posestream.ops import complete_for_dataset

    c = _plain(cfg)
    value = c.get("file")
    if value in (None, "", "???") and getattr(dataset, "livepose_stream_path", None) is not None:
        value = str(dataset.livepose_stream_path)  # the dataset ships the scene's stream (ScanNet)
    if value in (None, "", "???"):
        raise ConfigError("posestream=livepose: posestream.file is required (a LivePose pose-stream file), e.g. posestream.file=poses.txt")
    path = Path(os.path.expanduser(str(value)))
    if not path.is_absolute():
        path = Path.cwd() / path
    stream = read_posestream(path)
    return complete_for_dataset(stream, len(dataset), source=str(path))


def make_simulated(cfg: Any, dataset: Any) -> PoseStream:
    """``posestream=simulated``: the SLAM simulator on the dataset's ground truth."""
    from livepose.core.posestream.simulator import params_from_config, simulate_stream

    c = _plain(cfg)
    params = params_from_config(c)
    try:
        seed = int(c.get("seed") or 0)
        fps = float(c.get("fps") or getattr(dataset, "fps", None) or 30.0)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"posestream=simulated: seed must be an integer and fps a number: {exc}") from None
    stream = simulate_stream(dataset.gt_poses, params, seed=seed, fps=fps)
    stream.meta["preset"] = str(c.get("preset") or "scannet_like")
    return stream
