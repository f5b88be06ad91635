"""``livepose posestream write|stats``: write a dataset's pose stream, or summarise a stream file.

    livepose posestream write [hydra overrides] posestream.out=FILE [--plot FILE.png]
    livepose posestream stats FILE [dataset=... dataset.*=...] [filter.*=...] [--plot FILE.png]

``stats`` prints a readable summary and, as its last line, one JSON object (n_frames,
n_estimates, n_update_events, frac_updated, frac_ge_0_5m, frac_ge_1m, frac_ge_2m, the
tracking error, keyframes, bundle updates and their growth, ...; docs/data.md). Given a
dataset, its ground truth is the reference of the tracking error and gets its own
keyframe count; without one, the stream's final estimates are the reference.
``write`` (alias: ``simulate``) makes the stream of any ``posestream=`` (simulated, static,
livepose, trajectory, slam) and adds to that JSON line the trajectory errors against the
dataset's ground truth (ate_initial_m, ate_final_m) and, for a computed stream such as
``slam``, its figures (ms_per_frame, n_loops, n_lost).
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


def plot_histogram(distances, path: Path, title: str = "", update_counts=None) -> Path:
    """Histogram of per-frame total update distance, clipped at 2 m (the paper's Figure 4),
    and, when ``update_counts`` is given, beside it the histogram of updates per frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    d = np.clip(np.asarray(distances, dtype=float), 0.0, 2.0)
    two = update_counts is not None
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(9.6 if two else 5.0, 3.2), dpi=120, squeeze=False)
    ax = axes[0, 0]
    weights = np.full(d.size, 100.0 / max(d.size, 1))
    ax.hist(d, bins=np.linspace(0.0, 2.0, 41), weights=weights, color="#3a76b0", edgecolor="white", linewidth=0.4)
    ax.set_xlabel("total update distance per frame (m, clipped at 2)")
    ax.set_ylabel("% of frames")
    ax.set_xlim(0, 2.0)
    for x in (0.5, 1.0, 2.0):
        ax.axvline(x, color="0.4", lw=0.6, ls="--")
    if two:
        c = np.asarray(update_counts, dtype=int)
        top = int(max(np.percentile(c, 99), 1)) if c.size else 1
        cc = np.clip(c, 0, top + 1)
        ax2 = axes[0, 1]
        ax2.hist(cc, bins=np.arange(0, top + 3) - 0.5, weights=np.full(c.size, 100.0 / max(c.size, 1)), color="#b0603a", edgecolor="white", linewidth=0.4)
        ax2.set_xlabel(f"updates per frame (> {top} in the last bar)")
        ax2.set_ylabel("% of frames")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _fmt(value, spec: str, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def stats_figures(stream, gt_poses=None, filter_cfg=None) -> dict:
    """Every figure ``posestream stats`` prints, as one JSON-ready dict (docs/data.md).

    ``gt_poses`` (N, 4, 4): the dataset's ground truth, the reference of the tracking
    error, replayed through the filter as ``posestream=static`` for its keyframe count;
    None: the stream's final estimates are the reference and there is no GT count.
    """
    import numpy as np

    from livepose.core.posestream import analysis
    from livepose.core.posestream.ops import stream_stats
    from livepose.core.posestream.static import static_stream

    st = stream_stats(stream)
    n = stream.n_frames if gt_poses is None else len(gt_poses)
    if gt_poses is not None:
        reference, st["rpe_reference"] = np.asarray(gt_poses, dtype=np.float64), "ground_truth"
    else:
        reference, st["rpe_reference"] = analysis.final_estimates(stream, n), "final_estimates"
    st.update(analysis.relative_pose_error(analysis.initial_estimates(stream, n), reference).summary())
    counts = analysis.updates_per_frame(stream, n)
    st["updates_per_frame"] = analysis.count_distribution(counts)
    replay = analysis.replay_filter(stream, n, filter_cfg)
    st["filter"] = replay.meta["filter"]
    st["n_keyframes"] = len(replay.keyframes)
    st["n_keyframes_gt"] = len(analysis.replay_filter(static_stream(gt_poses), n, filter_cfg).keyframes) if gt_poses is not None else None
    st["n_bundles"] = replay.n_bundles
    st["n_bundle_updates"] = replay.n_updates
    st["bundle_updates_per_bundle"] = replay.n_updates / replay.n_bundles if replay.n_bundles else 0.0
    st["growth"] = replay.growth()
    return st


def summarise(stream, source: str, plot: Optional[str] = None, gt_poses=None, filter_cfg=None,
              extra: Optional[dict] = None) -> dict:
    """Print the readable summary and the JSON line (with ``extra``'s keys); optionally write the histograms."""
    from livepose.core.posestream.analysis import updates_per_frame
    from livepose.core.posestream.ops import total_update_distance

    st = stats_figures(stream, gt_poses, filter_cfg)
    upf = st["updates_per_frame"]
    print(f"pose stream {source}")
    print(f"  frames              {st['n_frames']}")
    print(f"  estimates (lines)   {st['n_estimates']}   lost: {st['n_lost_estimates']}")
    print(f"  update events       {st['n_update_events']}")
    print(f"  frames updated      {100 * st['frac_updated']:.1f}%")
    print(f"  total update distance per frame: median {st['median_update_m']:.3f} m, max {st['max_update_m']:.3f} m")
    print(f"    >= 0.5 m  {100 * st['frac_ge_0_5m']:.1f}%    >= 1 m  {100 * st['frac_ge_1m']:.1f}%    >= 2 m  {100 * st['frac_ge_2m']:.1f}%")
    print(f"  updates per frame: median {_fmt(upf['median'], '.0f')}, 95th percentile {_fmt(upf['p95'], '.0f')}, max {_fmt(upf['max'], 'd')}")
    print("    % of frames by count: " + "  ".join(f"{k}: {v:.1f}" for k, v in upf["percent_by_count"].items()))
    ref = "the ground truth" if st["rpe_reference"] == "ground_truth" else "the stream's final estimates"
    print(f"  tracking error of the first estimates, one frame apart (RPE against {ref}, {st['rpe_pairs']} pairs):")
    print(f"    translation median {_fmt(st['rpe_trans_median_mm'], '.1f', ' mm')}, 95th percentile {_fmt(st['rpe_trans_p95_mm'], '.1f', ' mm')}"
          f"    rotation median {_fmt(st['rpe_rot_median_deg'], '.3f', ' deg')}, 95th percentile {_fmt(st['rpe_rot_p95_deg'], '.3f', ' deg')}"
          f"    (the reference camera moves {_fmt(st['motion_median_mm'], '.1f', ' mm')} per frame, median)")
    flt = st["filter"]
    gt_kf = f"   on the ground truth (posestream=static): {st['n_keyframes_gt']}" if st["n_keyframes_gt"] is not None else ""
    print(f"  keyframes ({100 * flt['keyframe_translation_m']:g} cm / {flt['keyframe_rotation_deg']:g} deg): {st['n_keyframes']}{gt_kf}")
    print(f"  bundles of {flt['bundle_size']}: {st['n_bundles']}   bundle updates (threshold {flt['update_threshold_m']:g} m): "
          f"{st['n_bundle_updates']} ({st['bundle_updates_per_bundle']:.2f} per bundle)")
    print("    as the sequence grows:  up to frame | bundles | updates so far | updates in the quarter per bundle")
    for row in st["growth"]:
        print(f"      {row['upto_frame']:>10d} | {row['bundles']:>7d} | {row['updates']:>14d} | {row['updates_per_bundle_in_slice']:.2f}")
    if plot:
        frames, dist = total_update_distance(stream)
        counts = updates_per_frame(stream)[frames]  # the same frames as the distances
        out = plot_histogram(dist, Path(plot), title=Path(source).name, update_counts=counts)
        print(f"  histogram           {out}")
    if extra:
        st.update(extra)
    print(json.dumps(st))
    return st


def _write(args: list[str]) -> int:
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
        raise ConfigError("livepose posestream write: posestream.out=FILE is required (where to write the stream)")
    if Path(out).is_dir():
        raise ConfigError(f"livepose posestream write: posestream.out={out} is a folder; give the name of the file to write")
    cfg = compose("posestream_cli", rest)
    dataset = open_dataset(cfg.dataset)
    stream = make_posestream(cfg.posestream, dataset)
    from omegaconf import OmegaConf

    from livepose.core.posestream.accuracy import trajectory_summary
    from livepose.core.posestream.online import OnlinePoseStream

    if isinstance(stream, OnlinePoseStream):
        stream = _run_with_progress(stream, dataset.describe())

    header = (
        f"LivePose pose stream: issued_frame frame r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2\n"
        f"dataset: {dataset.describe()}\n"
        f"posestream: {json.dumps(OmegaConf.to_container(cfg.posestream, resolve=True), sort_keys=True)}"
    )
    path = write_posestream(out, stream, header=header)
    print(f"wrote {len(stream)} estimates for {len(dataset)} frames to {path}")
    extra = trajectory_summary(stream, dataset.gt_poses)
    extra.update({k: stream.meta[k] for k in _COMPUTED_KEYS if k in stream.meta})
    summarise(stream, str(path), plot, gt_poses=dataset.gt_poses, extra=extra)
    return 0


#: figures of a computed stream (posestream=slam) added to ``write``'s JSON line
_COMPUTED_KEYS = ("ms_per_frame", "ms_per_frame_read", "cpu_ms_per_frame", "n_loops", "n_lost", "n_keyframes", "cache",
                  "load_avg_1m")


def _run_with_progress(stream, label: str):
    """Compute an online stream step by step with a progress bar (frames/s, its own status figures)."""
    from tqdm import tqdm

    n = stream.n_frames
    bar = tqdm(total=n, desc=f"{stream.meta.get('posestream', 'stream')} {label}", unit="frame", mininterval=0.5,
               dynamic_ncols=True)
    status = getattr(stream, "status", None)

    def tick(t: int) -> None:
        bar.update(1)
        if status is not None and (t % 10 == 0 or t == n - 1):
            bar.set_postfix(status(), refresh=False)

    done = stream.run(on_step=tick)
    bar.close()
    return done


def _stats(args: list[str]) -> int:
    from livepose.core.posestream.fileformat import read_posestream

    parser = argparse.ArgumentParser(prog="livepose posestream stats", description="summarise a LivePose pose-stream file")
    parser.add_argument("file", help="a LivePose pose-stream file")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="dataset=... / dataset.*=... (the ground truth to measure against), filter.*=... (keyframes, bundles)")
    parser.add_argument("--plot", metavar="FILE.png", help="write histograms of the total update distance (clipped at 2 m) and of the updates per frame")
    ns = parser.parse_args(args)
    bad = [o for o in ns.overrides if "=" not in o or not o.lstrip("+~").split("=", 1)[0].split(".", 1)[0] in ("dataset", "filter")]
    if bad:
        raise ConfigError(f"livepose posestream stats: expected dataset=... / dataset.KEY=... / filter.KEY=... overrides after the file, got {bad}")
    stream = read_posestream(ns.file)  # a bad file fails before any dataset is opened
    cfg = _compose_stats(ns.overrides)
    gt = None
    if any(o.lstrip("+~").startswith("dataset") for o in ns.overrides):
        from livepose.core.datasets import open_dataset
        from livepose.core.posestream.ops import complete_for_dataset

        dataset = open_dataset(cfg.dataset)
        stream = complete_for_dataset(stream, len(dataset), source=ns.file)
        gt = dataset.gt_poses
    summarise(stream, ns.file, ns.plot, gt_poses=gt, filter_cfg=cfg.filter)
    return 0


def _compose_stats(overrides: list[str]):
    from livepose.core.config import compose

    try:
        return compose("posestream_stats", overrides)
    except ConfigError:
        raise
    except Exception as exc:  # hydra's override and config errors: one line naming the override
        raise ConfigError(f"livepose posestream stats: {exc}") from None


def main(argv: Sequence[str]) -> int:
    args = list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    sub, rest = args[0], args[1:]
    if sub in ("write", "simulate") and any(a in ("-h", "--help") for a in rest):
        print(USAGE)
        return 0
    if sub in ("write", "simulate"):  # simulate: the older name, kept as an alias
        return _write(rest)
    if sub == "stats":
        return _stats(rest)
    print(f"livepose posestream: unknown subcommand {sub!r}\n\n{USAGE}", file=sys.stderr)
    return 2
