"""Config nodes checked against a dataclass: unknown keys, types and ranges, each error naming the key.

WHY: a misspelt key (``+dataset.depth_scael=5000``) would otherwise keep its default
silently, and ``seed=abc`` would surface as a traceback far from the config. A reader or
a stream declares its node as a dataclass whose fields carry a short doc and the allowed
range (:func:`setting`); :func:`node_from_config` builds it from the composed node::

    @dataclass(frozen=True)
    class DVMVSConfig:
        root: str = setting(doc="the scene folder")
        depth_scale: float = setting(1000.0, "depth PNG units per metre", gt=0)

    c = node_from_config(DVMVSConfig, cfg.dataset, "dataset", label="dataset=dvmvs")

Values are checked by the field's annotation: ``bool``, ``int`` (integral numbers;
never a bool or a string), ``float`` (finite unless ``finite=False``), ``str`` (a
number is taken as its text), ``Optional[...]``, ``Literal[...]``, unions of these, and
``dict`` / ``Any`` (passed through). A field without a default is required; ``???``
(OmegaConf's missing value) counts as missing.
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING, field, fields, is_dataclass
from typing import Any, Literal, Mapping, Optional, TypeVar, Union

from livepose.core.errors import ConfigError

__all__ = ["setting", "node_from_config", "check_keys", "describe_fields", "plain_node"]

T = TypeVar("T")
_MISSING_TEXT = "???"


def setting(default: Any = MISSING, doc: str = "", *, gt: Optional[float] = None, ge: Optional[float] = None,
            lt: Optional[float] = None, le: Optional[float] = None, finite: bool = True) -> Any:
    """A dataclass field with a doc string and an allowed range (checked by :func:`node_from_config`).

    ``gt``/``ge``/``lt``/``le`` bound numbers; ``finite=False`` lets a float be ``inf`` or ``nan``.
    """
    meta = {"doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "finite": finite}
    if default is MISSING:
        return field(metadata=meta)
    if isinstance(default, type) and is_dataclass(default):  # a nested settings node: a fresh instance each time
        return field(default_factory=default, metadata=meta)
    if is_dataclass(default) and not isinstance(default, type):
        import copy

        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)  # its lists not shared
    if isinstance(default, (dict, list)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def plain_node(cfg: Any) -> dict[str, Any]:
    """A config node (DictConfig, dict or None) as a plain, resolved dict; ``???`` kept as text."""
    if cfg is None:
        return {}
    from omegaconf import OmegaConf

    if OmegaConf.is_config(cfg):
        cfg = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"expected a mapping of settings, got {cfg!r:.80}")
    return dict(cfg)


def check_keys(raw: Mapping[str, Any], valid: typing.Iterable[str], label: str) -> None:
    """ConfigError naming the unknown keys of ``raw`` and listing the valid ones."""
    valid = sorted(valid)
    unknown = sorted(str(k) for k in raw if k not in valid)
    if unknown:
        what = "key" if len(unknown) == 1 else "keys"
        raise ConfigError(f"{label}: unknown {what} {', '.join(unknown)}; valid keys: {', '.join(valid)}")


def describe_fields(cls: type, prefix: str = "") -> str:
    """``key (default): doc`` lines of a settings dataclass, for docs and ``--help`` texts.

    A nested settings dataclass (``method.train``) gives its own lines, ``train.key (default): doc``.
    """
    lines = []
    for f in fields(cls):
        value = MISSING if f.default is MISSING and f.default_factory is MISSING else (
            f.default if f.default is not MISSING else f.default_factory())
        if value is not MISSING and is_dataclass(value) and not isinstance(value, type):
            doc = f.metadata.get("doc", "")
            if doc:
                lines.append(f"{prefix}{f.name}: {doc}")
            lines.append(describe_fields(type(value), f"{prefix}{f.name}."))
            continue
        default = "required" if value is MISSING else repr(value)
        lines.append(f"{prefix}{f.name} ({default}): {f.metadata.get('doc', '')}".rstrip(": "))
    return "\n".join(line for line in lines if line)


def node_from_config(cls: type[T], cfg: Any, prefix: str, label: Optional[str] = None,
                     ignore: tuple[str, ...] = ("name",)) -> T:
    """An instance of the dataclass ``cls`` from the config node ``cfg``.

    Args:
        cls: a dataclass whose fields are the node's keys (see :func:`setting`).
        cfg: the node (DictConfig, dict, None) or an instance of ``cls`` (returned as is).
        prefix: the node's path in the config, for messages (``dataset`` gives ``dataset.root``;
            ``""`` for top-level keys).
        label: how unknown-key errors name the node (default: ``prefix``), e.g. ``dataset=dvmvs``.
        ignore: keys of the node that are not fields (the registry ``name``).
    Raises:
        ConfigError: an unknown key (all valid ones listed), a missing required key, or a
            value of the wrong type or out of range (the key, what was expected and what was given).
    """
    if isinstance(cfg, cls):
        return cfg
    if not is_dataclass(cls):  # pragma: no cover - a programming error
        raise TypeError(f"{cls!r} is not a dataclass")
    raw = {k: v for k, v in plain_node(cfg).items() if k not in ignore}
    check_keys(raw, [f.name for f in fields(cls)], label or prefix or "run")
    hints = typing.get_type_hints(cls)
    values = {}
    for f in fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        required = f.default is MISSING and f.default_factory is MISSING
        if f.name not in raw or raw[f.name] == _MISSING_TEXT:
            if required:
                raise ConfigError(f"{key} is required: {f.metadata.get('doc') or 'give it a value'}")
            continue
        values[f.name] = check_value(raw[f.name], hints[f.name], key, f.metadata)
    return cls(**values)


def check_value(value: Any, annotation: Any, key: str, meta: Optional[Mapping[str, Any]] = None) -> Any:
    """``value`` converted to ``annotation`` and checked against ``meta``'s range; ConfigError naming ``key``."""
    meta = {**(meta or {}), "_key": key}
    ok, out = _convert(value, annotation, meta)
    if not ok:
        raise ConfigError(f"{key}: expected {_describe(annotation, meta)}, got {value!r:.80}")
    return out


def _convert(value: Any, annotation: Any, meta: Mapping[str, Any]) -> tuple[bool, Any]:
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return True, value
    if isinstance(annotation, type) and is_dataclass(annotation):  # a nested settings node (method.train)
        if isinstance(value, annotation):
            return True, value
        if not isinstance(value, Mapping):
            return False, None
        return True, node_from_config(annotation, value, meta.get("_key", ""), ignore=())
    if origin is Union:
        for option in typing.get_args(annotation):
            ok, out = _convert(value, option, meta)
            if ok:
                return True, out
        return False, None
    if origin is Literal:
        for choice in typing.get_args(annotation):
            if value == choice and type(value) is type(choice):
                return True, choice
        return False, None
    if annotation is type(None):
        return value is None, None
    if annotation is bool:
        return isinstance(value, bool), value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False, None
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            return False, None
        return _in_range(int(value), meta), int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False, None
        v = float(value)
        if meta.get("finite", True) and not math.isfinite(v):
            return False, None
        return _in_range(v, meta), v
    if annotation is str:
        if isinstance(value, str):
            return True, value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return True, str(value)
        return False, None
    if annotation is dict or origin in (dict, Mapping, typing.Mapping):
        return isinstance(value, Mapping), dict(value) if isinstance(value, Mapping) else None
    if annotation is list or origin in (list, tuple):
        return isinstance(value, (list, tuple)), list(value) if isinstance(value, (list, tuple)) else None
    return True, value  # an annotation this helper does not check


def _in_range(v: float, meta: Mapping[str, Any]) -> bool:
    if math.isnan(v):
        return not any(meta.get(k) is not None for k in ("gt", "ge", "lt", "le"))
    return ((meta.get("gt") is None or v > meta["gt"]) and (meta.get("ge") is None or v >= meta["ge"])
            and (meta.get("lt") is None or v < meta["lt"]) and (meta.get("le") is None or v <= meta["le"]))


def _describe(annotation: Any, meta: Mapping[str, Any]) -> str:
    origin = typing.get_origin(annotation)
    if origin is Union:
        return " or ".join(_describe(a, meta) for a in typing.get_args(annotation))
    if origin is Literal:
        return " | ".join(repr(c) if isinstance(c, str) else str(c).lower() for c in typing.get_args(annotation))
    if annotation is type(None):
        return "null"
    if annotation is bool:
        return "true or false"
    if annotation in (int, float):
        noun = "an integer" if annotation is int else ("a finite number" if meta.get("finite", True) else "a number")
        bounds = [f"{op} {meta[k]:g}" for k, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if meta.get(k) is not None]
        return noun + (" " + " and ".join(bounds) if bounds else "")
    if annotation is str:
        return "a string"
    if annotation is dict or origin in (dict, Mapping, typing.Mapping):
        return "a mapping"
    return getattr(annotation, "__name__", str(annotation))


# ----------------------------------------------------------------------------- poses

#: a pose's 3x3 block R is taken as a rotation when every entry of RᵀR − I is within this
#: (0.01: a scale error under 0.5 %, far above the rounding of any text file written with
#: 4 or more decimals) and det R > 0 (no reflection)
ROTATION_TOLERANCE = 1e-2


def rotation_defects(poses: Any) -> tuple[Any, Any]:
    """(orthonormality error (N,), determinant (N,)) of the 3x3 blocks of (N, 3|4, 4) poses.

    The error is max |RᵀR − I| over the entries; rows with a non-finite coefficient give
    NaN for both (lost poses are not checked).
    """
    import numpy as np

    arr = np.asarray(poses, dtype=np.float64)
    R = arr[:, :3, :3]
    finite = np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    err = np.full(arr.shape[0], np.nan)
    det = np.full(arr.shape[0], np.nan)
    if finite.any():
        Rf = R[finite]
        with np.errstate(over="ignore", invalid="ignore"):
            gram = np.einsum("nji,njk->nik", Rf, Rf) - np.eye(3)
            e = np.abs(gram).reshape(-1, 9).max(axis=1)
            d = np.linalg.det(Rf)
        err[finite] = np.where(np.isfinite(e), e, np.inf)
        det[finite] = d
    return err, det


def non_rigid(poses: Any, tolerance: float = ROTATION_TOLERANCE) -> Any:
    """(N,) bool: finite poses whose 3x3 block is no rotation (see :data:`ROTATION_TOLERANCE`)."""
    import numpy as np

    err, det = rotation_defects(poses)
    finite = np.isfinite(err)
    bad = np.zeros(err.shape, dtype=bool)
    bad[finite] = (err[finite] > tolerance) | ~(det[finite] > 0)
    bad |= np.isinf(err)
    return bad


def rigid_message(poses: Any, k: int) -> str:
    """Why pose ``k`` of ``poses`` is refused by :func:`non_rigid` (for an error message)."""
    err, det = rotation_defects(poses[k:k + 1])
    if not det[0] > 0 and err[0] <= ROTATION_TOLERANCE:
        return f"its 3x3 block is a reflection (det {det[0]:.3g}), expected a rotation (det +1)"
    return (f"its 3x3 block is not a rotation (max |RᵀR − I| = {err[0]:.3g}, det {det[0]:.3g}; expected orthonormal "
            f"within {ROTATION_TOLERANCE:g} and det +1: no scale, shear or reflection)")


#: a camera centre farther than this from the world origin (1000 km) is refused as corrupt:
#: no scene livepose reconstructs is that large, and the volumes' integer block
#: coordinates would overflow long before 1e300 m
MAX_TRANSLATION_M = 1e6


def far_translation(poses: Any, limit: float = MAX_TRANSLATION_M) -> Any:
    """(N,) bool: finite poses whose translation exceeds ``limit`` metres in some axis."""
    import numpy as np

    arr = np.asarray(poses, dtype=np.float64)
    finite = np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    return finite & (np.abs(arr[:, :3, 3]) > limit).any(axis=1)
