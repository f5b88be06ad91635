"""The method contract of livepose, in the paper's notation.

A method keeps a scene state R (a :class:`Reconstruction`). New frame bundles are
integrated, R_t = F+(R_{t-1}, B); when SLAM corrects the poses of a bundle that was
already integrated, the scheduler applies R_t = F+(F-(R_{t-1}, B_old), B_new), where
F- (a :class:`Deintegrator`) removes what F+ (an :class:`Integrator`) added.

Everything here is method-agnostic: the scheduler, the evaluation and the CLI reach a
method only through these classes and the :class:`MethodSpec` a plugin registers.

Pose convention everywhere in livepose: a pose is a 4x4 camera-to-world matrix in
metres with OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "Frame",
    "Bundle",
    "Reconstruction",
    "Integrator",
    "Deintegrator",
    "MethodParts",
    "MethodSpec",
    "check_pose",
    "check_poses",
    "pose_is_valid",
]


# ----------------------------------------------------------------------------- poses


def pose_is_valid(pose: np.ndarray) -> bool:
    """True when ``pose`` (4x4 camera-to-world, metres) is finite everywhere.

    SLAM streams mark lost tracking with non-finite coefficients (ScanNet uses -inf).
    """
    return bool(np.all(np.isfinite(pose)))


def check_pose(pose: Any, what: str = "pose") -> np.ndarray:
    """Return ``pose`` as a float64 (4, 4) camera-to-world matrix (metres, OpenCV axes).

    Raises ``ValueError`` naming ``what`` and the offending shape or values when the
    input is not a finite 4x4 matrix.
    """
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 camera-to-world matrix, got shape {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: expected a finite 4x4 camera-to-world matrix, got non-finite values:\n{arr}")
    return arr


def check_poses(poses: Any, n: Optional[int] = None, what: str = "poses") -> np.ndarray:
    """Return ``poses`` as a float64 (N, 4, 4) stack of finite camera-to-world matrices."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected an (N, 4, 4) stack of camera-to-world matrices, got shape {tuple(arr.shape)}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{what}: expected {n} poses (one per frame), got {arr.shape[0]}")
    bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
    if bad.any():
        raise ValueError(f"{what}: poses at positions {np.flatnonzero(bad).tolist()} are not finite")
    return arr


# ----------------------------------------------------------------------------- data


@dataclass
class Frame:
    """One captured view.

    Attributes:
        index: position of the frame in capture order (0-based); pose streams refer to it.
        image: RGB, uint8, (H, W, 3).
        intrinsics: (3, 3) pinhole matrix for this image size.
        depth: metres, float32, (H, W), 0 = invalid; ``None`` when the source has no depth.
        gt_pose: (4, 4) ground-truth camera-to-world (metres, OpenCV axes), non-finite when
            unknown; ``None`` when the dataset has no ground truth.
        name: the frame's name in its dataset (file stem, timestamp), for messages.
    """

    index: int
    image: np.ndarray
    intrinsics: np.ndarray
    depth: Optional[np.ndarray] = None
    gt_pose: Optional[np.ndarray] = None
    name: str = ""

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass
class Bundle:
    """Frames plus the poses a method integrates (or de-integrates) them with.

    Attributes:
        bundle_id: the scheduler's id for this bundle; stable across updates.
        frames: the views, in capture order.
        poses: (N, 4, 4) camera-to-world matrices (metres, OpenCV axes), one per frame;
            for a de-integration bundle these are the stale poses it was integrated with.
        meta: extra facts from the scheduler. A new bundle whose views followed lost
            tracking has ``lost_frames_before``: {view index: the longest run of
            consecutive frames with a lost pose between the previous keyframe and that
            view}, so a method that reacts to lost tracking (DeepVideoMVS resets its
            keyframe buffer and LSTM state) sees what a frame-by-frame replay would.
    """

    bundle_id: int
    frames: list[Frame]
    poses: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.poses = check_poses(self.poses, n=len(self.frames), what=f"bundle {self.bundle_id} poses")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def frame_indices(self) -> list[int]:
        return [f.index for f in self.frames]


# ----------------------------------------------------------------------------- method contract


class Reconstruction(abc.ABC):
    """A method's scene state R_t."""

    @abc.abstractmethod
    def extract_mesh(self):  # -> trimesh.Trimesh
        """Return the current surface as a ``trimesh.Trimesh`` in world coordinates (metres).

        An empty scene returns an empty mesh, never ``None``.
        """

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: numpy arrays, tensors and plain Python values."""

    @abc.abstractmethod
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""

    def memory_bytes(self) -> int:
        """Bytes held by the scene state (volumes, stored per-view data). Default 0."""
        return 0


class Integrator(abc.ABC):
    """F+: adds a bundle's contribution to a reconstruction."""

    @abc.abstractmethod
    def integrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        """Integrate ``bundle`` (frames + camera-to-world poses) into ``reconstruction`` in place."""


class Deintegrator(abc.ABC):
    """F-: removes a bundle's earlier contribution from a reconstruction."""

    @abc.abstractmethod
    def deintegrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        """Remove ``bundle`` from ``reconstruction`` in place.

        ``bundle.poses`` are the camera-to-world poses the bundle was integrated with.
        """


@dataclass
class MethodParts:
    """What :attr:`MethodSpec.build` returns: the pieces the scheduler drives.

    ``new_reconstruction()`` makes an empty scene state (the ``from_scratch`` strategy
    calls it on every update); ``integrator`` and ``deintegrator`` are shared by all of
    them. ``deintegrator`` is ``None`` for a method that cannot de-integrate.
    ``stats``, when given, returns figures the method gathered while running (JSON
    numbers, e.g. how many depth maps it predicted); ``livepose run`` writes them to
    metrics.json as ``method_stats``.
    """

    new_reconstruction: Callable[[], Reconstruction]
    integrator: Integrator
    deintegrator: Optional[Deintegrator] = None
    info: dict[str, Any] = field(default_factory=dict)
    stats: Optional[Callable[[], dict[str, Any]]] = None


@dataclass(frozen=True)
class MethodSpec:
    """A reconstruction method as a plugin registers it (see ``register_methods``).

    Attributes:
        name: the ``method=`` value, lower case (``rgbd``, ``deepvideomvs``).
        description: one line telling users when to pick it.
        build: takes the composed ``method`` config node and returns :class:`MethodParts`.
            Load weights here, once per run.
        deintegration: ``"exact"`` (linear, F- is the exact inverse), ``"learned"``
            (a network approximates F-) or ``"none"``.
        needs_depth: True when the method consumes sensor depth (``rgbd``).
        z_up: True when the method's networks assume a z-up world (3D priors learned on
            gravity-aligned rooms: Atlas); ``livepose run``'s default
            ``align_gravity=auto`` then rotates a scene whose up is off +z.
        recipe: for learned methods, a zero-argument factory (typically the class) of a
            :class:`livepose.core.training.TrainRecipe`; ``livepose train method=<name>``
            runs it through :func:`livepose.core.training.run_recipe`, which owns the run
            folder, seeding, resume, threads, device, BatchNorm recalibration and export.
        devices: the torch device types the method computes on: ``("cpu",)`` (the default:
            ``livepose run device=cuda`` is refused, naming the method, since the setting would be
            ignored) or ``("cpu", "cuda")``; the latter needs a ``device: str`` field in
            ``config`` (default ``"cpu"``): livepose's config node makes it follow the run's
            ``device`` (``method.device`` overrides it), and ``build`` moves its networks there.
        train: a training function of its own, ``train(cfg)`` on the whole composed train
            config, returning a dict of figures (for a method whose training does not fit a
            recipe; ``recipe`` wins when both are given).
        config: the method's options as a dataclass (fields with defaults and a doc each,
            :func:`livepose.core.validation.setting` for ranges; no ``name`` field).
            livepose registers it in Hydra's ConfigStore as ``method/<name>`` (and
            ``method/<name>_schema``), so the method needs no yaml; unknown keys and wrong
            types fail when the config is composed, ranges before the method is built;
            ``build`` then receives an instance of it. None: ``build`` receives the
            composed node of the method's yaml (its keys are checked against the yaml).
    """

    name: str
    description: str
    build: Callable[[Mapping[str, Any]], MethodParts]
    deintegration: Literal["exact", "learned", "none"] = "exact"
    needs_depth: bool = False
    z_up: bool = False
    train: Optional[Callable[[Mapping[str, Any]], Any]] = None
    config: Optional[type] = None
    recipe: Optional[Callable[[], Any]] = None
    devices: tuple[str, ...] = ("cpu",)

    @property
    def trainable(self) -> bool:
        """True when ``livepose train method=<name>`` can train it (a recipe or a train function)."""
        return self.recipe is not None or self.train is not None

    def __post_init__(self) -> None:
        if self.config is not None:
            import dataclasses

            if not (isinstance(self.config, type) and dataclasses.is_dataclass(self.config)):
                raise ValueError(f"method {self.name!r}: config must be a dataclass type, got {self.config!r}")
            if "name" in {f.name for f in dataclasses.fields(self.config)}:
                raise ValueError(f"method {self.name!r}: config {self.config.__name__} must not have a 'name' field "
                                 "(livepose adds the registry name)")
        if not self.devices or any(d not in ("cpu", "cuda") for d in self.devices):
            raise ValueError(f"method {self.name!r}: devices must name 'cpu' and/or 'cuda', got {self.devices!r}")
        if "cuda" in self.devices and self.config is not None:
            import dataclasses

            if "device" not in {f.name for f in dataclasses.fields(self.config)}:
                raise ValueError(f"method {self.name!r}: devices includes 'cuda' but config {self.config.__name__} has no "
                                 "'device' field (give it device: str = \"cpu\")")
        if self.recipe is not None and not callable(self.recipe):
            raise ValueError(f"method {self.name!r}: recipe must be a TrainRecipe class or a factory returning one, "
                             f"got {self.recipe!r}")
        if not self.name or self.name != self.name.strip().lower() or " " in self.name:
            raise ValueError(f"method name must be a lower-case slug, got {self.name!r}")
        if self.deintegration not in ("exact", "learned", "none"):
            raise ValueError(
                f"method {self.name!r}: deintegration must be 'exact', 'learned' or 'none', got {self.deintegration!r}"
            )


def _class_name(obj: Any) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def check_method_parts(parts: Any, method: str = "the method") -> MethodParts:
    """``parts`` when it is a :class:`MethodParts` whose pieces subclass the interfaces.

    WHY: a part that only looks like an Integrator (duck typing) used to fail at the end of
    a run, or halfway through it; refusing it when the method is built names the class.
    Raises :class:`~livepose.core.errors.PluginError` naming the method and the class.
    """
    from livepose.core.errors import PluginError

    if not isinstance(parts, MethodParts):
        raise PluginError(f"method {method}: build() returned {_class_name(parts)}, expected livepose.MethodParts")
    if not callable(parts.new_reconstruction):
        raise PluginError(f"method {method}: MethodParts.new_reconstruction must be callable, got {_class_name(parts.new_reconstruction)}")
    if not isinstance(parts.integrator, Integrator):
        raise PluginError(f"method {method}: the integrator {_class_name(parts.integrator)} does not subclass livepose.Integrator")
    if parts.deintegrator is not None and not isinstance(parts.deintegrator, Deintegrator):
        raise PluginError(
            f"method {method}: the deintegrator {_class_name(parts.deintegrator)} does not subclass livepose.Deintegrator")
    if not isinstance(parts.info, dict):
        raise PluginError(f"method {method}: MethodParts.info must be a dict, got {_class_name(parts.info)}")
    return parts


def check_reconstruction(scene: Any, method: str = "the method") -> Reconstruction:
    """``scene`` when it subclasses :class:`Reconstruction`; else a PluginError naming its class."""
    from livepose.core.errors import PluginError

    if not isinstance(scene, Reconstruction):
        raise PluginError(
            f"method {method}: new_reconstruction() returned {_class_name(scene)}, which does not subclass livepose.Reconstruction")
    return scene


def stack_poses(poses: Sequence[np.ndarray]) -> np.ndarray:
    """Stack camera-to-world matrices into an (N, 4, 4) float64 array."""
    if len(poses) == 0:
        return np.zeros((0, 4, 4))
    return np.stack([np.asarray(p, dtype=np.float64) for p in poses])
