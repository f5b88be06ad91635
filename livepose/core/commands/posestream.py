"""``livepose posestream simulate|stats``: write a dataset's pose stream, or summarise a stream file.

    livepose posestream simulate [hydra overrides] posestream.out=FILE [--plot FILE.png]
    livepose posestream stats FILE [--plot FILE.png]

``stats`` prints a readable summary and, as its last line, one JSON object (n_frames,
n_estimates, n_update_events, frac_updated, frac_ge_0_5m, frac_ge_1m, frac_ge_2m, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

from livepose.core.errors import ConfigError

USAGE = __doc__.split("\n\n")[1]


def _pop_option(args: list[str], name: str) -> Optional[str]:
    """Remove ``--name VALUE`` / ``--name=VALUE`` from ``args`` and return VALUE."""
    for k, a in enumerate(list(args)):
        if a == name:
            if k + 1 >= len(args):
                raise ConfigError(f"{name} needs a value")
            value = args[k + 1]
            del args[k:k + 2]
            return value
        if a.startswith(name + "="):
            del args[k]
            return a.split("=", 1)[1]
    return None


def plot_histogram(distances, path: Path, title: str = "") -> Path:
    """Histogram of per-frame total update distance, clipped at 2 m (the paper's Figure 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    d = np.clip(np.asarray(distances, dtype=float), 0.0, 2.0)
    fig, ax = plt.subplots(figsize=(5.0, 3.2), dpi=120)
    weights = np.full(d.size, 100.0 / max(d.size, 1))
    ax.hist(d, bins=np.linspace(0.0, 2.0, 41), weights=weights, color="#3a76b0", edgecolor="white", linewidth=0.4)
    ax.set_xlabel("total update distance per frame (m, clipped at 2)")
    ax.set_ylabel("% of frames")
    ax.set_xlim(0, 2.0)
    for x in (0.5, 1.0, 2.0):
        ax.axvline(x, color="0.4", lw=0.6, ls="--")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def summarise(stream, source: str, plot: Optional[str] = None) -> dict:
    """Print the readable summary and the JSON line; optionally write the histogram."""
    from livepose.core.posestream.ops import stream_stats, total_update_distance

    st = stream_stats(stream)
    print(f"pose stream {source}")
    print(f"  frames              {st['n_frames']}")
    print(f"  estimates (lines)   {st['n_estimates']}   lost: {st['n_lost_estimates']}")
    print(f"  update events       {st['n_update_events']}")
    print(f"  frames updated      {100 * st['frac_updated']:.1f}%")
    print(f"  total update distance per frame: median {st['median_update_m']:.3f} m, max {st['max_update_m']:.3f} m")
    print(f"    >= 0.5 m  {100 * st['frac_ge_0_5m']:.1f}%    >= 1 m  {100 * st['frac_ge_1m']:.1f}%    >= 2 m  {100 * st['frac_ge_2m']:.1f}%")
    if plot:
        _, dist = total_update_distance(stream)
        out = plot_histogram(dist, Path(plot), title=Path(source).name)
        print(f"  histogram           {out}")
    print(json.dumps(st))
    return st


def _simulate(args: list[str]) -> int:
    from livepose.core.config import compose
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream import make_posestream
    from livepose.core.posestream.fileformat import write_posestream

    plot = _pop_option(args, "--plot")
    out = None
    rest = []
    for a in args:
        if a.startswith("posestream.out="):
            out = a.split("=", 1)[1]
        else:
            rest.append(a)
    if not out:
        raise ConfigError("livepose posestream simulate: posestream.out=FILE is required (where to write the stream)")
    if Path(out).is_dir():
        raise ConfigError(f"livepose posestream simulate: posestream.out={out} is a folder; give the name of the file to write")
    cfg = compose("posestream_cli", rest)
    dataset = open_dataset(cfg.dataset)
    stream = make_posestream(cfg.posestream, dataset)
    from omegaconf import OmegaConf

    header = (
        f"LivePose pose stream: issued_frame frame r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2\n"
        f"dataset: {dataset.describe()}\n"
        f"posestream: {json.dumps(OmegaConf.to_container(cfg.posestream, resolve=True), sort_keys=True)}"
    )
    path = write_posestream(out, stream, header=header)
    print(f"wrote {len(stream)} estimates for {len(dataset)} frames to {path}")
    summarise(stream, str(path), plot)
    return 0


def _stats(args: list[str]) -> int:
    from livepose.core.posestream.fileformat import read_posestream

    parser = argparse.ArgumentParser(prog="livepose posestream stats", description="summarise a LivePose pose-stream file")
    parser.add_argument("file", help="a LivePose pose-stream file")
    parser.add_argument("--plot", metavar="FILE.png", help="write a histogram of the total update distance (clipped at 2 m)")
    ns = parser.parse_args(args)
    summarise(read_posestream(ns.file), ns.file, ns.plot)
    return 0


def main(argv: Sequence[str]) -> int:
    args = list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    sub, rest = args[0], args[1:]
    if sub == "simulate" and any(a in ("-h", "--help") for a in rest):
        print(USAGE)
        return 0
    if sub == "simulate":
        return _simulate(rest)
    if sub == "stats":
        return _stats(rest)
    print(f"livepose posestream: unknown subcommand {sub!r}\n\n{USAGE}", file=sys.stderr)
    return 2
