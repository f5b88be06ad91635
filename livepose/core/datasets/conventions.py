"""Pose conventions: what a file's matrices mean, converting them, and checking them.

livepose's poses are 4x4 camera-to-world matrices in metres with OpenCV camera axes
(x right, y down, z forward). Capture formats store other things: COLMAP stores
world-to-camera, ARKit (Record3D) camera-to-world with OpenGL camera axes (x right,
y up, z backward). Getting one wrong is the classic silent failure: everything runs
and the mesh is garbage. So this module has

* the conversions (:func:`to_livepose`, :func:`from_livepose`) between a file's
  matrices and livepose's, for a :class:`PoseConvention` (``c2w | w2c`` and
  ``opencv | opengl`` axes);
* the ``dataset.poses`` override (``convention``, ``axes``, ``scale``) that re-reads a
  dataset's poses in another convention (:func:`apply_pose_override`), for formats that
  are ambiguous (a hand-assembled ``poses.txt``, a trajectory file);
* the checks (:func:`check_poses`) that warn, with the numbers, when poses look
  world-to-camera, use OpenGL camera axes, have "up" pointing down, or are in
  millimetres. With depth the test is physical: depth back-projected with a pair of
  poses must agree across frames, and each reading of the poses is scored by how well
  it does. Without depth, the camera-centre path is compared under both readings
  (a world-to-camera matrix read as camera-to-world puts the camera centre at
  ``-R^T c``, which swings with every rotation).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from livepose.core.datasets.base import Dataset
from livepose.core.errors import ConfigError, LiveposeError
from livepose.core.interfaces import Frame

__all__ = [
    "PoseConvention", "LIVEPOSE_CONVENTION", "to_livepose", "from_livepose", "parse_pose_override",
    "apply_pose_override", "PoseOverride", "ConventionReport", "check_poses", "check_dataset", "OPENGL_FLIP",
]

log = logging.getLogger("livepose.conventions")

#: right-multiplying a camera-to-world by this swaps OpenCV and OpenGL camera axes (y and z flip)
OPENGL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])

FRAMES = ("c2w", "w2c")
AXES = ("opencv", "opengl")


@dataclass(frozen=True)
class PoseConvention:
    """What the 4x4 matrices of a file mean.

    Attributes:
        frame: ``c2w`` (camera-to-world: the last column is the camera centre) or
            ``w2c`` (world-to-camera: maps world points into the camera frame).
        axes: the camera axes: ``opencv`` (x right, y down, z forward) or ``opengl``
            (x right, y up, z backward; ARKit, Blender, NeRF).
    """

    frame: str = "c2w"
    axes: str = "opencv"

    def __post_init__(self) -> None:
        if self.frame not in FRAMES or self.axes not in AXES:
            raise ValueError(f"PoseConvention: frame must be one of {FRAMES} and axes one of {AXES}, got {self.frame!r}, {self.axes!r}")

    def __str__(self) -> str:
        return f"{self.frame}/{self.axes}"


LIVEPOSE_CONVENTION = PoseConvention("c2w", "opencv")


def _invert(M: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms (NaN stays NaN), without a general solve."""
    M = np.asarray(M, dtype=np.float64)
    out = np.zeros_like(M)
    R = M[..., :3, :3]
    t = M[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def to_livepose(M: np.ndarray, convention: PoseConvention) -> np.ndarray:
    """(..., 4, 4) matrices stored in ``convention`` -> livepose camera-to-world, OpenCV axes."""
    C = np.asarray(M, dtype=np.float64)
    if convention.frame == "w2c":
        C = _invert(C)
    if convention.axes == "opengl":
        C = C @ OPENGL_FLIP
    return C


def from_livepose(P: np.ndarray, convention: PoseConvention) -> np.ndarray:
    """The inverse of :func:`to_livepose`: livepose poses as a file in ``convention`` stores them."""
    C = np.asarray(P, dtype=np.float64)
    if convention.axes == "opengl":
        C = C @ OPENGL_FLIP
    if convention.frame == "w2c":
        C = _invert(C)
    return C


# ----------------------------------------------------------------------------- the override


@dataclass(frozen=True)
class PoseOverride:
    """``dataset.poses``: how to re-read the file's matrices (None = the format's own)."""

    frame: Optional[str] = None
    axes: Optional[str] = None
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.frame is None and self.axes is None and self.scale == 1.0


def parse_pose_override(node: Any, where: str = "dataset.poses") -> PoseOverride:
    """Validate a ``poses`` config node (``convention``, ``axes``, ``scale``; null = the format's)."""
    from livepose.core.datasets.io import plain_config

    if node is None:
        return PoseOverride()
    if not isinstance(node, dict):
        node = plain_config(node) if hasattr(node, "keys") else node
    if not isinstance(node, dict):
        raise ConfigError(f"{where}: expected a mapping with convention / axes / scale, got {node!r}")
    allowed = ("convention", "axes", "scale")
    unknown = sorted(set(node) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {list(allowed)}")
    frame, axes = node.get("convention"), node.get("axes")
    if frame is not None and frame not in FRAMES:
        raise ConfigError(f"{where}.convention: expected one of {list(FRAMES)} (or null for the format's own), got {frame!r}")
    if axes is not None and axes not in AXES:
        raise ConfigError(f"{where}.axes: expected one of {list(AXES)} (or null for the format's own), got {axes!r}")
    scale = node.get("scale")
    if scale is None:
        scale = 1.0
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise ConfigError(f"{where}.scale: expected a finite number > 0 (translations are multiplied by it), got {scale!r}")
    return PoseOverride(frame, axes, float(scale))


def native_convention(dataset: Any) -> PoseConvention:
    """The convention a reader's files store (``native_pose_convention``; default livepose's)."""
    conv = getattr(dataset, "native_pose_convention", None)
    return conv if isinstance(conv, PoseConvention) else LIVEPOSE_CONVENTION


def reinterpret(poses: np.ndarray, native: PoseConvention, override: PoseOverride) -> np.ndarray:
    """Poses a reader converted from ``native`` re-read as the override says (file semantics)."""
    stored = from_livepose(poses, native)
    wanted = PoseConvention(override.frame or native.frame, override.axes or native.axes)
    out = to_livepose(stored, wanted)
    if override.scale != 1.0:
        out = out.copy()
        out[..., :3, 3] *= override.scale
    return out


class PoseOverridden(Dataset):
    """``base`` with its poses re-read in another convention (``dataset.poses``).

    Images, depth and intrinsics are the base's; every other attribute (timestamps,
    fps, a scene's LivePose stream) is forwarded.
    """

    def __init__(self, base: Dataset, override: PoseOverride) -> None:
        self.base = base
        self.override = override
        self.name = base.name
        self.scene = base.scene
        self.native_pose_convention = native_convention(base)
        self._poses = reinterpret(base.gt_poses, self.native_pose_convention, override)

    def __getattr__(self, item: str) -> Any:
        if item == "base":  # not set yet (unpickling): no recursion
            raise AttributeError(item)
        return getattr(self.base, item)

    def __len__(self) -> int:
        return len(self.base)

    def frame(self, index: int) -> Frame:
        f = self.base.frame(index)
        return Frame(index=f.index, image=f.image, intrinsics=f.intrinsics, depth=f.depth,
                     gt_pose=self._poses[index].copy(), name=f.name)

    def depth(self, index: int):
        return self.base.depth(index)

    @property
    def gt_poses(self) -> np.ndarray:
        return self._poses.copy()

    @property
    def has_depth(self) -> bool:
        return self.base.has_depth

    @property
    def image_size(self) -> tuple[int, int]:
        return self.base.image_size

    def gt_mesh(self):
        return self.base.gt_mesh()

    def describe(self) -> str:
        o = self.override
        bits = [b for b in (o.frame, o.axes, None if o.scale == 1.0 else f"scale {o.scale:g}") if b]
        return self.base.describe() + f" (poses read as {', '.join(bits)})"


def apply_pose_override(dataset: Dataset, node: Any, where: str = "dataset.poses") -> Dataset:
    """``dataset`` itself, or wrapped so its poses follow the ``dataset.poses`` override."""
    override = parse_pose_override(node, where)
    if override.is_identity:
        return dataset
    native = native_convention(dataset)
    if override.frame in (None, native.frame) and override.axes in (None, native.axes) and override.scale == 1.0:
        return dataset
    return PoseOverridden(dataset, override)


# ----------------------------------------------------------------------------- the checks

#: a reading of the poses must beat the given one by this much depth agreement to warn
AGREEMENT_MARGIN = 0.15
#: ... and by this factor
AGREEMENT_FACTOR = 1.5
#: without depth: the inverted poses' camera-centre path must be shorter than this fraction of the
#: given one (and smoother), but not shorter than the lower bound: a camera orbiting the world
#: origin while looking at it has an almost constant world-to-camera translation, so its inverted
#: path is short for the right reason
PATH_LENGTH_RATIO = 0.5
PATH_LENGTH_MIN_RATIO = 0.1
#: millimetres: a median step (pose units per frame) and an extent above these
MM_STEP = 2.0
MM_EXTENT = 100.0


@dataclass
class ConventionReport:
    """What :func:`check_poses` measured, and the warnings it drew from it."""

    source: str
    n_poses: int
    median_step: float = float("nan")
    extent: float = float("nan")
    #: normalised roughness (median |second difference| / median step) of the centres, as given and inverted
    roughness: dict = field(default_factory=dict)
    #: path length of the camera centres, as given and inverted
    path_length: dict = field(default_factory=dict)
    #: depth agreement across frame pairs per reading of the poses (fraction of back-projected points)
    agreement: dict = field(default_factory=dict)
    pairs: list = field(default_factory=list)
    up: Optional[np.ndarray] = None
    warnings: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "source": self.source, "n_poses": self.n_poses, "median_step": self.median_step, "extent": self.extent,
            "roughness": self.roughness, "path_length": self.path_length, "agreement": self.agreement,
            "pairs": self.pairs, "up": None if self.up is None else [round(float(u), 4) for u in self.up],
            "warnings": list(self.warnings),
        }


#: the readings of the poses scored against the given one (name -> transform of (N, 4, 4) c2w)
def _readings() -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    def mm(P: np.ndarray) -> np.ndarray:
        Q = P.copy()
        Q[:, :3, 3] /= 1000.0
        return Q

    return {
        "as given": lambda P: P,
        "world-to-camera": _invert,
        "OpenGL axes": lambda P: P @ OPENGL_FLIP,
        "world-to-camera, OpenGL axes": lambda P: _invert(P) @ OPENGL_FLIP,
        "millimetres": mm,
    }


_ADVICE = {
    "world-to-camera": "if the file stores world-to-camera matrices, set dataset.poses.convention=w2c (posestream.convention=w2c for a trajectory)",
    "OpenGL axes": "if the file uses OpenGL camera axes (x right, y up, z backward), set dataset.poses.axes=opengl",
    "world-to-camera, OpenGL axes": "set dataset.poses.convention=w2c and dataset.poses.axes=opengl",
    "millimetres": "if the translations are millimetres, set dataset.poses.scale=0.001",
}


def _centres_stats(P: np.ndarray) -> tuple[float, float, float]:
    """(median step, normalised roughness, path length) of the camera centres of (N, 4, 4) poses."""
    c = P[:, :3, 3]
    d1 = np.linalg.norm(np.diff(c, axis=0), axis=1)
    d2 = np.linalg.norm(c[2:] - 2 * c[1:-1] + c[:-2], axis=1)
    step = float(np.median(d1)) if d1.size else 0.0
    rough = float(np.median(d2)) / step if d2.size and step > 0 else float("nan")
    return step, rough, float(d1.sum())


#: a pair's second frame is the first one turned this far from the first (or the gap cap is reached)
PAIR_ROTATION_DEG = 8.0


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def _pairs(P: np.ndarray, valid: np.ndarray, n_pairs: int) -> list[tuple[int, int]]:
    """Up to ``n_pairs`` frame pairs (i, j) spread over the sequence, both poses valid.

    j is the first frame after i turned at least :data:`PAIR_ROTATION_DEG` from it, at
    most ``max(2, n // 8)`` frames later: enough baseline for a wrong reading of the poses
    to show, little enough that the views overlap. The relative rotation angle is the same
    under every reading scored (inverting a pose or flipping its camera axes conjugates
    the relative rotation), so the choice favours none of them.
    """
    n = int(valid.size)
    cap = max(2, n // 8)
    out = []
    if n < 2:
        return out
    for s in np.linspace(0, max(n - 2, 0), n_pairs).round().astype(int):
        i = int(s)
        if not valid[i]:
            continue
        j_best = None
        for j in range(i + 1, min(n, i + cap + 1)):
            if not valid[j]:
                continue
            j_best = j
            if _rotation_deg(P[i, :3, :3], P[j, :3, :3]) >= PAIR_ROTATION_DEG:
                break
        if j_best is not None:
            out.append((i, j_best))
    return sorted(set(out))


def _agreement(P: np.ndarray, depth_of: Callable[[int], tuple[Optional[np.ndarray], np.ndarray]],
               pairs: list[tuple[int, int]], grid: int = 32) -> dict[str, float]:
    """Mean fraction of frame i's depth points that land on frame j's depth, per reading."""
    readings = _readings()
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    scores = {name: [] for name in readings}
    transformed = {name: fn(P) for name, fn in readings.items()}
    for i, j in pairs:
        for k in (i, j):
            if k not in cache:
                d, K = depth_of(k)
                if d is None:
                    return {}
                cache[k] = (np.asarray(d, dtype=np.float64), np.asarray(K, dtype=np.float64))
        Di, Ki = cache[i]
        Dj, Kj = cache[j]
        h, w = Di.shape
        ys = np.linspace(0, h - 1, grid).round().astype(int)
        xs = np.linspace(0, w - 1, grid).round().astype(int)
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        z = Di[yy, xx].ravel()
        ok = np.isfinite(z) & (z > 0)
        if ok.sum() < 16:
            continue
        u, v, z = xx.ravel()[ok].astype(np.float64), yy.ravel()[ok].astype(np.float64), z[ok]
        X = np.stack([(u - Ki[0, 2]) / Ki[0, 0] * z, (v - Ki[1, 2]) / Ki[1, 1] * z, z, np.ones_like(z)])
        hj, wj = Dj.shape
        for name, Q in transformed.items():
            T = _invert(Q[j]) @ Q[i]
            Y = T @ X
            zj = Y[2]
            front = zj > 1e-3
            uj = np.where(front, Kj[0, 0] * Y[0] / np.where(front, zj, 1.0) + Kj[0, 2], -1.0)
            vj = np.where(front, Kj[1, 1] * Y[1] / np.where(front, zj, 1.0) + Kj[1, 2], -1.0)
            ui, vi = np.round(uj).astype(np.int64), np.round(vj).astype(np.int64)
            inside = front & (ui >= 0) & (ui < wj) & (vi >= 0) & (vi < hj)
            dj = np.zeros_like(zj)
            dj[inside] = Dj[vi[inside], ui[inside]]
            agree = inside & (dj > 0) & (np.abs(zj - dj) < 0.05 + 0.05 * zj)
            scores[name].append(float(agree.sum()) / float(z.size))
    return {name: float(np.mean(s)) for name, s in scores.items() if s}


def check_poses(poses: np.ndarray, source: str, *,
                depth_of: Optional[Callable[[int], tuple[Optional[np.ndarray], np.ndarray]]] = None,
                world_up: Optional[np.ndarray] = None, n_pairs: int = 6, emit: bool = True) -> ConventionReport:
    """Check (N, 4, 4) poses that claim to be livepose camera-to-world (OpenCV axes, metres).

    Args:
        poses: the poses as a reader or a stream delivers them (NaN rows = unknown).
        source: what they are, for the messages (``strayscanner:scene``, a file).
        depth_of: ``depth_of(i) -> (depth (H, W) metres or None, K (3, 3))`` for the
            physical test (a dataset's :meth:`~Dataset.depth`); None to skip it.
        world_up: (3,) the world's up when the format defines it (ARKit: +y); a camera
            whose "up" estimate points the other way has its y axis flipped.
        emit: log each warning on ``livepose.conventions``.

    Returns the :class:`ConventionReport`; never raises on odd data (a check that cannot
    be made is skipped).
    """
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    valid = np.isfinite(P).all(axis=(1, 2))
    rep = ConventionReport(source=source, n_poses=int(valid.sum()))
    if valid.sum() < 3:
        return rep
    Pv = P[valid]
    step, rough, length = _centres_stats(Pv)
    istep, irough, ilength = _centres_stats(_invert(Pv))
    c = Pv[:, :3, 3]
    rep.median_step = step
    rep.extent = float(np.linalg.norm(c.max(axis=0) - c.min(axis=0)))
    rep.roughness = {"as given": rough, "world-to-camera": irough}
    rep.path_length = {"as given": length, "world-to-camera": ilength}

    if depth_of is not None:
        rep.pairs = _pairs(P, valid, n_pairs)
        try:
            rep.agreement = _agreement(P, depth_of, rep.pairs) if rep.pairs else {}
        except (LiveposeError, OSError, ValueError) as exc:  # the check must not break a run that could go on
            log.debug("%s: depth agreement check skipped: %s", source, exc)
            rep.agreement = {}

    if rep.agreement:
        given = rep.agreement.get("as given", 0.0)
        best = max((k for k in rep.agreement if k != "as given"), key=lambda k: rep.agreement[k])
        b = rep.agreement[best]
        if b >= given + AGREEMENT_MARGIN and b >= AGREEMENT_FACTOR * given:
            scores = ", ".join(f"{k} {v:.2f}" for k, v in rep.agreement.items())
            what = {"millimetres": "translations look like millimetres"}.get(best, f"poses look like {best}")
            rep.warnings.append(
                f"{source}: {what}: depth back-projected across frame pairs {rep.pairs[:3]}{'...' if len(rep.pairs) > 3 else ''} "
                f"agrees for {b:.2f} of the points read as {best}, {given:.2f} as given ({scores}); {_ADVICE[best]}"
            )
    elif (np.isfinite(rough) and np.isfinite(irough) and irough < rough
          and PATH_LENGTH_MIN_RATIO * length < ilength < PATH_LENGTH_RATIO * length):
        rep.warnings.append(
            f"{source}: poses look world-to-camera: the inverted poses give a smoother, shorter camera-centre path "
            f"(roughness {irough:.3f} vs {rough:.3f} as given, length {ilength:.2f} vs {length:.2f}); {_ADVICE['world-to-camera']}"
        )

    mm_by_depth = any("millimetres" in w for w in rep.warnings)
    if not mm_by_depth and step > MM_STEP and rep.extent > MM_EXTENT:
        rep.warnings.append(
            f"{source}: translations look like millimetres: the camera moves a median {step:.1f} units per frame over "
            f"an extent of {rep.extent:.0f} (a handheld capture moves centimetres per frame, metres overall); "
            f"{_ADVICE['millimetres']}"
        )

    try:
        from livepose.core.datasets.aligned import estimate_up

        rep.up = estimate_up(Pv, source)
    except LiveposeError:
        rep.up = None
    if rep.up is not None and world_up is not None:
        wu = np.asarray(world_up, dtype=np.float64)
        wu = wu / np.linalg.norm(wu)
        angle = math.degrees(math.acos(float(np.clip(rep.up @ wu, -1.0, 1.0))))
        if angle > 120.0:
            rep.warnings.append(
                f"{source}: the cameras' up {np.round(rep.up, 3).tolist()} points {angle:.0f} deg away from the world's "
                f"up {np.round(wu, 3).tolist()}: the camera y axes look flipped; {_ADVICE['OpenGL axes']} "
                f"(or back to opencv if it is set)"
            )
    if emit:
        for w in rep.warnings:
            log.warning(w)
    return rep


def check_dataset(dataset: Any, emit: bool = True) -> Optional[ConventionReport]:
    """:func:`check_poses` on a dataset's ground truth, with its depth when it has some.

    Skipped (None) for datasets whose poses are exact by construction
    (``check_pose_conventions = False``, the synthetic rooms).
    """
    if not getattr(dataset, "check_pose_conventions", True):
        return None
    depth_of = dataset.depth if getattr(dataset, "has_depth", False) else None
    try:
        source = dataset.describe()
    except (LiveposeError, OSError):
        source = f"{getattr(dataset, 'name', '?')}:{getattr(dataset, 'scene', '')}"
    return check_poses(dataset.gt_poses, source, depth_of=depth_of, world_up=getattr(dataset, "world_up", None), emit=emit)
