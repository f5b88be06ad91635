"""A conformance check for reconstruction methods: ``check_method(name)``.

WHY: a method that breaks the contract (parts that only look like the interfaces, a
``state_dict`` that loses the scene, a de-integrator declared exact that removes nothing)
used to be found at the end of a long run or never. ``check_method`` drives the method
through the contract on a tiny synthetic room in seconds and fails with a message
naming what broke. livepose runs it over every bundled method (tests/test_conformance.py);
a third-party plugin runs it in its own tests::

    from livepose.testing import check_method

    def test_my_method_conforms():
        check_method("mymethod", overrides=["method.voxel_size=0.08"])

or through the pytest plugin (``pytest_plugins = ["livepose.testing.pytest_plugin"]``),
whose ``check_livepose_method`` fixture is the same function.

What is checked (each a :class:`MethodCheckError` when it fails):

1. the method is registered as a :class:`~livepose.MethodSpec`, its node passes the
   key check (``method/<name>.yaml``), ``build()`` returns :class:`~livepose.MethodParts`
   whose integrator / de-integrator / reconstruction subclass the interfaces;
2. integrating a bundle gives a mesh (``trimesh.Trimesh``; a ``trimesh.PointCloud`` is
   noted: the evaluation scores it without trimming) with vertices, and
   ``memory_bytes()`` an integer >= 0;
3. ``state_dict()`` -> ``load_state_dict()`` into a new reconstruction gives the same mesh;
4. ``deintegration="exact"``: integrating bundles A and B then de-integrating B gives A's
   mesh (vertices within ``tol`` metres), and B did change the mesh (else the check would
   prove nothing);
5. every registered strategy the method supports runs an online session with a pose
   correction (update events happen, the final mesh has vertices); for an exact method
   ``deintegrate`` ends with the mesh of ``perfect_deintegrate`` (the same pose state
   rebuilt from scratch).

6. a learned method (``MethodSpec.recipe``), when ``train_overrides`` is given or by
   :func:`check_recipe` alone: its recipe trains for two steps on a tiny synthetic room
   through the core runner (finite loss, ``final.pt`` readable by
   :func:`livepose.load_final_weights`, a resumed run continues at step 2, not at 0), and
   the method builds from the weights it wrote (``method.weights=final.pt``) and
   reconstructs a bundle with them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np

__all__ = ["check_method", "check_recipe", "MethodCheckError", "MethodCheck", "meshes_equal", "TINY_TRAIN_DATA"]


class MethodCheckError(AssertionError):
    """A method broke the contract; the message says which check and why."""


@dataclass
class MethodCheck:
    """What :func:`check_method` verified: ``passed`` lines in words, ``strategies`` it ran."""

    method: str
    passed: list[str] = field(default_factory=list)
    strategies: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        return f"method {self.method}: " + "; ".join(self.passed)


def _vertices(mesh: Any) -> np.ndarray:
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    return v[np.lexsort(v.T[::-1])] if len(v) else v


def meshes_equal(a: Any, b: Any, tol: float = 1e-5) -> tuple[bool, str]:
    """``(equal, why not)``: same vertex count and every sorted vertex within ``tol`` metres."""
    va, vb = _vertices(a), _vertices(b)
    if len(va) != len(vb):
        return False, f"{len(va)} vs {len(vb)} vertices"
    if len(va) == 0:
        return True, ""
    diff = float(np.abs(va - vb).max())
    return (diff <= tol, f"vertices differ by up to {diff:.3g} m (tolerance {tol:g})")


def _fail(method: str, what: str) -> None:
    raise MethodCheckError(f"livepose.testing.check_method({method!r}): {what}")


def _poses_with_drift(gt: np.ndarray, drift_m: float) -> np.ndarray:
    """The GT path with a drift that grows along it (the online estimates before a correction)."""
    out = gt.copy()
    ramp = np.linspace(0.0, 1.0, len(gt))
    out[:, 0, 3] += drift_m * ramp
    out[:, 2, 3] += 0.5 * drift_m * ramp
    return out


def check_method(name: str, overrides: Sequence[str] = (), *, n_frames: int = 60, height: int = 60, width: int = 80,
                 strategies: Optional[Sequence[str]] = None, tol: float = 1e-5,
                 train_overrides: Optional[Sequence[str]] = None) -> MethodCheck:
    """Drive method ``name`` through the contract on a tiny synthetic room (see the module docstring).

    Args:
        name: the registered method name.
        overrides: extra Hydra overrides of the run config (``method.<field>=...``).
        n_frames, height, width: the first frames of the synthetic room and their size (kept tiny).
        strategies: the strategies to run (default: every registered one the method supports).
        tol: metres, the vertex tolerance of the mesh comparisons.
        train_overrides: for a method with a training recipe, also run :func:`check_recipe`
            with these ``livepose train`` overrides (e.g. a tiny network); None = skip it.
    Returns:
        a :class:`MethodCheck` listing what passed.
    Raises:
        MethodCheckError: the first check that failed, naming it.
    """
    from livepose.core.config import compose
    from livepose.core.datasets import open_dataset
    from livepose.core.errors import LiveposeError
    from livepose.core.interfaces import Bundle, MethodSpec, check_reconstruction
    from livepose.core.method_config import build_method
    from livepose.core.plugins import get_method, iter_names
    from livepose.core.scheduler import OnlineSession
    from livepose.core.scheduler.strategies import make_strategy

    report = MethodCheck(name)
    spec = get_method(name)
    if not isinstance(spec, MethodSpec):
        _fail(name, f"the registry holds {type(spec).__name__}, expected livepose.MethodSpec")
    # n_frames of the room, the camera as fast as in its default 400-frame path (1.25 laps): a few cm per frame
    loops = max(0.1, 1.25 * n_frames / 400)
    cfg = compose("run", [f"method={name}", "dataset=synthetic", f"dataset.n_frames={n_frames}", f"dataset.loops={loops:.4f}",
                          f"dataset.height={height}", f"dataset.width={width}", *overrides])
    try:
        parts = build_method(spec, cfg.method)  # typed config or yaml keys checked, parts against the interfaces
        new = lambda: check_reconstruction(parts.new_reconstruction(), name)  # noqa: E731
        new()
    except LiveposeError as exc:
        _fail(name, f"building it failed: {exc}")
    report.passed.append("built; parts subclass the interfaces")

    dataset = open_dataset(cfg.dataset)
    frames = [dataset.frame(i) for i in range(len(dataset))]
    gt = np.asarray(dataset.gt_poses, dtype=np.float64)
    half = len(frames) // 2  # bundles of the paper's nine views (NeuralRecon's fragments need them)
    step = max(1, half // 9)
    a_ids = list(range(0, half, step))[:9]
    b_ids = list(range(half, len(frames), step))[:9]
    bundle_a = Bundle(0, [frames[i] for i in a_ids], gt[a_ids])
    bundle_b = Bundle(1, [frames[i] for i in b_ids], gt[b_ids])

    scene = new()
    parts.integrator.integrate(scene, bundle_a)
    mesh_a = scene.extract_mesh()
    if len(_vertices(mesh_a)) == 0:
        _fail(name, f"integrating {len(a_ids)} frames of the synthetic room gave an empty mesh")
    if not hasattr(mesh_a, "faces"):  # a trimesh.PointCloud: scored, untrimmed (docs/evaluation.md)
        report.passed.append(f"output is a point cloud ({type(mesh_a).__name__}): scored without trimming")
    memory = scene.memory_bytes()
    if not isinstance(memory, (int, np.integer)) or isinstance(memory, bool) or memory < 0:
        _fail(name, f"memory_bytes() returned {memory!r}, expected an integer >= 0")
    report.passed.append(f"integrate gives a mesh ({len(mesh_a.vertices)} vertices)")

    copy = new()
    copy.load_state_dict(scene.state_dict())
    ok, why = meshes_equal(copy.extract_mesh(), mesh_a, tol)
    if not ok:
        _fail(name, f"state_dict() -> load_state_dict() into a new reconstruction changed the mesh: {why}")
    report.passed.append("state_dict round trip keeps the mesh")

    if spec.deintegration == "exact":
        if parts.deintegrator is None:
            _fail(name, "declares deintegration='exact' but MethodParts.deintegrator is None")
        both = new()
        parts.integrator.integrate(both, bundle_a)
        parts.integrator.integrate(both, bundle_b)
        changed, _ = meshes_equal(both.extract_mesh(), mesh_a, tol)
        if changed:
            _fail(name, "integrating a second bundle of other views did not change the mesh: exactness cannot be checked")
        parts.deintegrator.deintegrate(both, bundle_b)
        ok, why = meshes_equal(both.extract_mesh(), mesh_a, tol)
        if not ok:
            _fail(name, f"declares deintegration='exact', but integrating A and B then de-integrating B is not A: {why}")
        report.passed.append("exact: integrate A, B then de-integrate B gives A")
    elif parts.deintegrator is not None:
        both = new()
        parts.integrator.integrate(both, bundle_a)
        parts.integrator.integrate(both, bundle_b)
        parts.deintegrator.deintegrate(both, bundle_b)
        both.extract_mesh()
        report.passed.append(f"{spec.deintegration}: de-integration runs")

    drifted = _poses_with_drift(gt, drift_m=0.3)
    names = list(strategies) if strategies is not None else sorted(iter_names("strategy"))
    finals: dict[str, Any] = {}
    filter_cfg = {"bundle_size": 9, "update_threshold_m": 0.05, "keyframe_translation_m": 0.05}
    for strategy_name in names:
        strategy = make_strategy(strategy_name)
        try:
            strategy.check(parts)
        except LiveposeError:
            continue  # not supported by this method (e.g. deintegrate without a de-integrator)
        session = OnlineSession(parts, strategy, filter_cfg)
        kinds: list[str] = []
        for t, frame in enumerate(frames):
            session.add_frame(frame, drifted[t])
            if t == len(frames) - 8:  # the back-end corrects every earlier pose
                session.update_poses({i: gt[i] for i in range(t + 1)})
            kinds += [e.kind for e in session.step()]
        if "new" not in kinds:
            _fail(name, f"strategy={strategy_name}: no bundle was integrated over {len(frames)} frames")
        expected = "skipped" if strategy_name == "no_updates" else "update"
        if expected not in kinds:
            _fail(name, f"strategy={strategy_name}: the pose correction gave no '{expected}' event (events: {sorted(set(kinds))})")
        final = session.mesh()
        if len(_vertices(final)) == 0:
            _fail(name, f"strategy={strategy_name}: the final mesh is empty")
        finals[strategy_name] = final
        report.strategies.append(strategy_name)
    if not report.strategies:
        _fail(name, f"no strategy of {names} supports the method")
    report.passed.append("strategies run: " + ", ".join(report.strategies))
    if spec.deintegration == "exact" and {"deintegrate", "perfect_deintegrate"} <= set(finals):
        ok, why = meshes_equal(finals["deintegrate"], finals["perfect_deintegrate"], tol)
        if not ok:
            _fail(name, f"strategy=deintegrate does not end where perfect_deintegrate (the same poses rebuilt) does: {why}")
        report.passed.append("deintegrate ends with perfect_deintegrate's mesh")
    if train_overrides is not None and spec.recipe is not None:
        report.passed += check_recipe(name, train_overrides, run_overrides=overrides).passed
    return report


#: the tiny training data :func:`check_recipe` uses unless its overrides name other scenes
TINY_TRAIN_DATA = (
    "data.train_scenes=[{name:synthetic,seed:11,n_frames:60,height:48,width:64}]",
    "data.val_scenes=[{name:synthetic,seed:101,n_frames:30,height:48,width:64}]",
    "data.val_max_frames=30",
)


def check_recipe(name: str, overrides: Sequence[str] = (), *, run_overrides: Sequence[str] = (),
                 out_dir: Optional[str] = None, steps: int = 2) -> MethodCheck:
    """Train method ``name``'s recipe for ``steps`` steps and reconstruct with the weights it wrote.

    Args:
        name: a registered method with ``MethodSpec.recipe``.
        overrides: ``livepose train`` overrides (a tiny network: ``method.train.model=...``);
            :data:`TINY_TRAIN_DATA` comes first, so overrides may replace the scenes.
        run_overrides: ``livepose run`` overrides for the reconstruction with the new weights.
        out_dir: the training folder (default: a new temporary one, removed afterwards).
        steps: optimiser steps of the first run (the resumed run adds one).
    Raises:
        MethodCheckError: naming the check that failed.
    """
    import math
    import shutil
    import tempfile
    from pathlib import Path

    from livepose.core.commands.train import train_method
    from livepose.core.config import compose
    from livepose.core.errors import LiveposeError
    from livepose.core.plugins import get_method
    from livepose.core.training.recipe import load_final_weights

    report = MethodCheck(name)
    spec = get_method(name)
    if spec.recipe is None:
        _fail(name, "has no training recipe (MethodSpec.recipe)")
    folder = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix=f"livepose-check-{name}-"))
    try:
        base = ["optim.progress=false", "optim.checkpoint_every=0", "optim.log_every=1", f"out_dir={folder / 'run'}",
                *TINY_TRAIN_DATA, *overrides]
        try:
            first = train_method(spec, compose("train", [f"method={name}", *base, f"optim.steps={steps}"]))
        except LiveposeError as exc:
            _fail(name, f"training {steps} steps failed: {exc}")
        if not isinstance(first, dict) or first.get("steps") != steps:
            _fail(name, f"training {steps} steps reported steps={first.get('steps') if isinstance(first, dict) else first!r}")
        if not math.isfinite(float(first.get("final_loss", math.nan))):
            _fail(name, f"training gave a non-finite loss {first.get('final_loss')!r}")
        weights = folder / "run" / "final.pt"
        try:
            blob = load_final_weights(weights)
        except LiveposeError as exc:
            _fail(name, f"the weights training wrote cannot be read back: {exc}")
        if blob["meta"].get("steps") != steps:
            _fail(name, f"final.pt records steps={blob['meta'].get('steps')!r}, expected {steps}")
        report.passed.append(f"recipe trains {steps} steps (loss {first['final_loss']:.4g}) and writes final.pt")
        try:
            second = train_method(spec, compose("train", [f"method={name}", *base, f"optim.steps={steps + 1}"]))
        except LiveposeError as exc:
            _fail(name, f"a second run into the same folder (resuming at step {steps}) failed: {exc}")
        if second.get("resumed_from") != steps or second.get("steps") != steps + 1:
            _fail(name, f"a second run into the same folder should resume at step {steps} and end at {steps + 1}, "
                        f"got resumed_from={second.get('resumed_from')!r}, steps={second.get('steps')!r}")
        report.passed.append(f"a second run resumes at step {steps}")

        from livepose.core.datasets import open_dataset
        from livepose.core.interfaces import Bundle
        from livepose.core.method_config import build_method

        cfg = compose("run", [f"method={name}", "dataset=synthetic", "dataset.n_frames=30", "dataset.height=48",
                              "dataset.width=64", *run_overrides, f"method.weights={weights}"])
        try:
            parts = build_method(spec, cfg.method)
        except LiveposeError as exc:
            _fail(name, f"building it with the weights it trained (method.weights={weights}) failed: {exc}")
        dataset = open_dataset(cfg.dataset)
        ids = list(range(0, len(dataset), 3))[:9]
        scene = parts.new_reconstruction()
        parts.integrator.integrate(scene, Bundle(0, [dataset.frame(i) for i in ids],
                                                 np.asarray(dataset.gt_poses, dtype=np.float64)[ids]))
        scene.extract_mesh()
        report.passed.append("builds from its own final.pt and reconstructs a bundle")
    finally:
        if out_dir is None:
            shutil.rmtree(folder, ignore_errors=True)
    return report
