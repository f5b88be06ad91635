"""Where a result came from: the config fingerprint, the livepose version, the git commit.

The *fingerprint* of a run is a SHA-256 over the composed config values that shape its
results (:func:`result_inputs`), with the inputs that a config value only points at
made explicit: the dataset folder resolved to an absolute path, the pose-stream file
and the method's weights file named by path *and* content hash. It leaves out what
cannot change a result: hydra's own keys, output folders, ``resume``,
``checkpoint_every``, ``save_meshes``, ``warmup``, ``overwrite``, ``threads``, the ``viewer``, thread and worker
counts, caches and the methods' training settings (:data:`NON_RESULT_KEYS`,
:data:`NON_RESULT_NODE_KEYS`).

``metrics.json`` and the session checkpoint store the fingerprint with its flattened
inputs, so that a resumed run or a re-submitted sweep can say which keys differ.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import subprocess
from pathlib import Path
from typing import Any, Mapping, Optional

__all__ = [
    "NON_RESULT_KEYS",
    "NON_RESULT_NODE_KEYS",
    "result_inputs",
    "run_inputs",
    "fingerprint",
    "differing_keys",
    "describe_differences",
    "file_digest",
    "code_version",
]

#: top-level run keys that do not change what a run computes (``device``, like ``threads``, says where it is
#: computed: a GPU's float rounding differs from a CPU's as one thread count's from another's)
NON_RESULT_KEYS = frozenset({"hydra", "resume", "checkpoint_every", "save_meshes", "warmup", "overwrite", "threads",
                             "viewer", "device"})
#: keys of a group node that do not change what a run computes (threads, devices, workers, caches, training settings)
NON_RESULT_NODE_KEYS: Mapping[str, frozenset] = {
    "eval": frozenset({"workers", "depth_cache_mb"}),
    "method": frozenset({"threads", "device", "train"}),
}


def _flatten(node: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(node, Mapping) and node:
        for k, v in node.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    else:
        out[prefix] = node


def result_inputs(plain_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The composed config's result-shaping values, flattened to dotted keys (``filter.bundle_size``).

    ``plain_cfg``: the run config as plain resolved dicts (no DictConfig). Keys listed in
    :data:`NON_RESULT_KEYS` / :data:`NON_RESULT_NODE_KEYS` are left out.
    """
    out: dict[str, Any] = {}
    for key, value in plain_cfg.items():
        if key in NON_RESULT_KEYS:
            continue
        if isinstance(value, Mapping):
            skip = NON_RESULT_NODE_KEYS.get(key, frozenset())
            _flatten({k: v for k, v in value.items() if k not in skip}, key, out)
        else:
            out[key] = value
    return out


def without_non_result_keys(inputs: Mapping[str, Any]) -> dict[str, Any]:
    """Recorded (flattened) inputs less the keys that no longer shape results (a folder written before
    ``device`` left the fingerprint holds ``device`` and ``method.device``)."""

    def non_result(key: str) -> bool:
        head, _, rest = str(key).partition(".")
        return head in NON_RESULT_KEYS or (bool(rest) and rest.split(".", 1)[0] in NON_RESULT_NODE_KEYS.get(head, ()))

    return {k: v for k, v in inputs.items() if not non_result(k)}


def file_digest(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes, or of a folder's files (relative names and contents, sorted)."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(str(f.relative_to(p)).encode("utf-8") + b"\0")
            h.update(bytes.fromhex(file_digest(f)[len("sha256:"):]))
        return "sha256:" + h.hexdigest()
    with p.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


def _existing_path(value: Any) -> Optional[Path]:
    if not isinstance(value, (str, os.PathLike)) or not str(value):
        return None
    p = Path(os.path.expanduser(str(value)))
    try:
        return p.resolve() if p.exists() else None
    except OSError:
        return None


def run_inputs(plain_cfg: Mapping[str, Any], *, dataset: Any = None, stream_file: Any = None,
               weights: Any = None, n_frames: Optional[int] = None) -> dict[str, Any]:
    """:func:`result_inputs` plus what the config only points at.

    Args:
        plain_cfg: the composed run config as plain resolved dicts.
        dataset: the opened dataset: its ``root`` (resolved) and ``scene`` replace the node's.
        stream_file: the pose-stream file the stream was read from (``stream.meta["file"]``):
            its resolved path and content hash.
        weights: the weights file or folder the method loaded (``MethodParts.info["weights"]``):
            its content hash.
        n_frames: the number of frames the run replays.
    """
    out = result_inputs(plain_cfg)
    if dataset is not None:
        root = getattr(dataset, "root", None)
        if root is not None:
            out["dataset.root"] = str(Path(root).resolve())
        out["dataset.scene"] = str(getattr(dataset, "scene", "") or "")
    stream = _existing_path(stream_file)
    if stream is not None and stream.is_file():
        out["posestream.file"] = str(stream)
        out["posestream.file_sha256"] = file_digest(stream)
    weights_path = _existing_path(weights)
    if weights_path is not None:
        out["method.weights_sha256"] = file_digest(weights_path)
    if n_frames is not None:
        out["n_frames"] = int(n_frames)
    return {k: out[k] for k in sorted(out)}


def _canonical(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def fingerprint(inputs: Mapping[str, Any]) -> str:
    """``sha256:<hex>`` of the inputs (canonical JSON, keys sorted)."""
    text = json.dumps(_canonical(dict(inputs)), sort_keys=True, separators=(",", ":"), allow_nan=False, default=str)
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


_ABSENT = "<absent>"


def _compared(value: Any) -> Any:
    """:func:`_canonical` with booleans tagged: ``3 == 3.0`` stays equal, ``True == 1`` (``False == 0``) does not."""
    value = _canonical(value)
    if isinstance(value, bool):
        return ("<bool>", value)
    if isinstance(value, Mapping):
        return {k: _compared(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_compared(v) for v in value]
    return value


def differing_keys(saved: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """Sorted keys whose values differ between two input sets (a key only in one counts)."""
    keys = set(saved) | set(now)
    return sorted(k for k in keys if _compared(saved.get(k, _ABSENT)) != _compared(now.get(k, _ABSENT)))


def describe_differences(saved: Mapping[str, Any], now: Mapping[str, Any], limit: int = 8) -> str:
    """``key: saved X, now Y; ...`` for the differing keys (at most ``limit``, then a count)."""
    keys = differing_keys(saved, now)
    parts = [f"{k}: saved {saved.get(k, _ABSENT)!r}, now {now.get(k, _ABSENT)!r}" for k in keys[:limit]]
    if len(keys) > limit:
        parts.append(f"... and {len(keys) - limit} more")
    return "; ".join(parts)


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    """``{livepose_version, git_commit, git_dirty}``; the git entries are None outside a git checkout."""
    from livepose import __version__

    out: dict[str, Any] = {"livepose_version": __version__, "git_commit": None, "git_dirty": None}
    package_dir = Path(__file__).resolve().parents[2]
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=package_dir, capture_output=True, text=True, timeout=5)
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != package_dir:
            return out  # not livepose's own checkout (e.g. installed into another repository's folder)
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package_dir, capture_output=True, text=True, timeout=5)
        if head.returncode == 0:
            out["git_commit"] = head.stdout.strip()
            status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=package_dir,
                                    capture_output=True, text=True, timeout=10)
            out["git_dirty"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out
