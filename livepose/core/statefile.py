"""Checkpoint files that cannot run code: arrays in safetensors, everything else as JSON.

WHY: a pickle (``torch.save`` / ``torch.load`` without ``weights_only``) runs whatever code
the file names while it is read, so a session or training checkpoint handed over by
someone else, or left in a shared run folder, could run code before any error shows.
A state file here is one safetensors file: every numpy array and torch tensor of the
state is one tensor, and the rest of the nested structure is JSON (stored as the
``__tree__`` tensor) in which each array is replaced by a reference to its tensor.
Reading parses JSON and raw little-endian numbers only; nothing in the file names a
class or a function, so a hostile file can at worst be refused.

The structure may hold: dicts (any keys of the types below), lists, tuples, str, int
(any size), float (NaN and infinities included), bool, None, numpy arrays and numpy
scalars of a numeric or bool dtype, and dense torch tensors. Anything else is refused
when writing, naming where in the state it sits. Old pickled checkpoints are
recognised and refused with a message saying so.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Union

import numpy as np

from livepose.core.errors import DataFormatError, OutputError

__all__ = ["STATE_FORMAT", "write_state", "read_state", "encode_state", "decode_state"]

#: the ``format`` entry of every state file's safetensors metadata
STATE_FORMAT = "livepose-state-1"
_TREE = "__tree__"
_TAGS = ("$dict", "$tuple", "$float", "$ndarray", "$npscalar", "$tensor")
_MAX_HEADER = 100_000_000  # the safetensors library's own limit on its JSON header

PathLike = Union[str, os.PathLike]


# ----------------------------------------------------------------------------- encoding


def encode_state(state: Any, what: str = "state") -> tuple[Any, dict[str, np.ndarray]]:
    """(JSON-able tree, {tensor name: contiguous array}) of ``state``; TypeError naming the bad entry."""
    arrays: dict[str, np.ndarray] = {}

    def add(arr: np.ndarray) -> str:
        name = f"a{len(arrays)}"
        arrays[name] = arr if arr.flags["C_CONTIGUOUS"] else np.copy(arr, order="C")  # keeps 0-d arrays 0-d
        return name

    def enc(obj: Any, where: str) -> Any:
        if isinstance(obj, np.generic):  # before float: np.float64 is a float subclass
            _check_dtype(obj.dtype, where)
            return {"$npscalar": add(np.asarray(obj))}
        if obj is None or isinstance(obj, (bool, str)):
            return obj
        if isinstance(obj, int):
            return int(obj)
        if isinstance(obj, float):
            return obj if math.isfinite(obj) else {"$float": repr(obj)}
        if isinstance(obj, np.ndarray):
            _check_dtype(obj.dtype, where)
            return {"$ndarray": add(obj)}
        if _is_tensor(obj):
            return _encode_tensor(obj, where, add)
        if isinstance(obj, (list, tuple)):
            items = [enc(v, f"{where}[{i}]") for i, v in enumerate(obj)]
            return {"$tuple": items} if isinstance(obj, tuple) else items
        if isinstance(obj, dict):
            if all(isinstance(k, str) and not k.startswith("$") for k in obj):
                return {k: enc(v, f"{where}[{k!r}]") for k, v in obj.items()}
            return {"$dict": [[enc(k, f"{where} key {k!r}"), enc(v, f"{where}[{k!r}]")] for k, v in obj.items()]}
        raise TypeError(
            f"{where}: a {type(obj).__module__}.{type(obj).__qualname__} cannot be stored in a livepose checkpoint "
            "(allowed: dict, list, tuple, str, int, float, bool, None, numpy arrays and scalars, dense torch tensors)"
        )

    return enc(state, what), arrays


def _check_dtype(dtype: np.dtype, where: str) -> None:
    """Numbers and bool only (object, string, datetime and complex arrays are refused)."""
    if dtype.kind not in "biuf" or dtype.itemsize > 8:
        raise TypeError(f"{where}: numpy dtype {dtype} cannot be stored in a livepose checkpoint (numbers and bool only)")


def _is_tensor(obj: Any) -> bool:
    torch = _torch_if_loaded()
    return torch is not None and isinstance(obj, torch.Tensor)


def _torch_if_loaded():
    """torch, if something imported it already (a state with tensors means it is loaded)."""
    import sys

    return sys.modules.get("torch")


def _encode_tensor(t: Any, where: str, add) -> dict[str, Any]:
    import torch

    if t.layout != torch.strided:
        raise TypeError(f"{where}: a {t.layout} torch tensor cannot be stored in a livepose checkpoint (dense tensors only)")
    t = t.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        return {"$tensor": add(t.view(torch.int16).numpy()), "dtype": "bfloat16"}
    try:
        arr = t.numpy()
    except TypeError as exc:
        raise TypeError(f"{where}: torch dtype {t.dtype} cannot be stored in a livepose checkpoint ({exc})") from None
    _check_dtype(arr.dtype, where)
    return {"$tensor": add(arr)}


# ----------------------------------------------------------------------------- decoding


def decode_state(tree: Any, arrays: dict[str, np.ndarray], source: str) -> Any:
    """Rebuild the state from :func:`encode_state`'s output; DataFormatError naming ``source``."""
    used: set[str] = set()

    def array(name: Any, where: str) -> np.ndarray:
        if not isinstance(name, str) or name not in arrays:
            raise DataFormatError(f"{source}: {where} refers to array {name!r}, which the file does not hold")
        used.add(name)
        return arrays[name]

    def dec(node: Any, where: str) -> Any:
        if node is None or isinstance(node, (bool, str, int, float)):
            return node
        if isinstance(node, list):
            return [dec(v, f"{where}[{i}]") for i, v in enumerate(node)]
        if not isinstance(node, dict):
            raise DataFormatError(f"{source}: {where}: unexpected JSON value {node!r:.60}")
        tags = [k for k in node if k.startswith("$")]
        if not tags:
            return {k: dec(v, f"{where}[{k!r}]") for k, v in node.items()}
        tag = tags[0]
        if len(tags) != 1 or tag not in _TAGS:
            raise DataFormatError(f"{source}: {where}: unknown entry {tags} (expected one of {list(_TAGS)})")
        value = node[tag]
        if tag == "$tuple":
            if not isinstance(value, list):
                raise DataFormatError(f"{source}: {where}: '$tuple' must hold a list")
            return tuple(dec(v, f"{where}[{i}]") for i, v in enumerate(value))
        if tag == "$dict":
            if not isinstance(value, list) or not all(isinstance(p, list) and len(p) == 2 for p in value):
                raise DataFormatError(f"{source}: {where}: '$dict' must hold [key, value] pairs")
            out = {}
            for i, (k, v) in enumerate(value):
                key = dec(k, f"{where} key {i}")
                try:
                    hash(key)
                except TypeError:
                    raise DataFormatError(f"{source}: {where}: key {i} is not hashable ({type(key).__name__})") from None
                out[key] = dec(v, f"{where}[{key!r}]")
            return out
        if tag == "$float":
            if value not in ("nan", "inf", "-inf"):
                raise DataFormatError(f"{source}: {where}: '$float' must be 'nan', 'inf' or '-inf', got {value!r:.40}")
            return float(value)
        if tag == "$ndarray":
            return array(value, where).copy()
        if tag == "$npscalar":
            arr = array(value, where)
            if arr.shape != ():
                raise DataFormatError(f"{source}: {where}: a numpy scalar must be a 0-d array, got shape {arr.shape}")
            return arr[()]
        return _decode_tensor(array(value, where), node.get("dtype"), source, where)

    try:
        return dec(tree, "state")
    except RecursionError:
        raise DataFormatError(f"{source}: the state is nested too deeply to be a livepose checkpoint") from None


def _decode_tensor(arr: np.ndarray, dtype: Any, source: str, where: str):
    import torch

    t = torch.from_numpy(np.array(arr, copy=True))
    if dtype is None:
        return t
    if dtype == "bfloat16" and arr.dtype == np.int16:
        return t.view(torch.bfloat16)
    raise DataFormatError(f"{source}: {where}: unknown tensor dtype {dtype!r:.40}")


# ----------------------------------------------------------------------------- files


def write_state(path: PathLike, state: Any, kind: str) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file, then rename); returns the path.

    ``kind`` names what the file holds (``session``, ``run``, ``training``); :func:`read_state`
    checks it. Raises TypeError for a value that cannot be stored, :class:`OutputError`
    when the file cannot be written (the previous file, if any, is left as it was).
    """
    from safetensors.numpy import save_file

    path = Path(path)
    tree, arrays = encode_state(state, kind)
    try:
        text = json.dumps(tree, allow_nan=False, separators=(",", ":"))
    except ValueError as exc:  # pragma: no cover - encode_state tags every non-finite float
        raise TypeError(f"{kind}: cannot be written as JSON: {exc}") from None
    arrays[_TREE] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    from livepose.core.atomic import ensure_dir, replacing

    ensure_dir(path.parent)
    try:
        with replacing(path) as tmp:
            save_file(arrays, str(tmp), metadata={"format": STATE_FORMAT, "kind": kind})
    except OutputError as exc:
        raise OutputError(f"cannot write the {kind} checkpoint: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - safetensors reports a full disk as its own error type
        raise OutputError(f"{path}: cannot write the {kind} checkpoint ({type(exc).__name__}: {exc})") from None
    return path


def read_state(path: PathLike, kind: str, what: str = "checkpoint") -> Any:
    """The state :func:`write_state` wrote to ``path`` (of the same ``kind``).

    Raises :class:`DataFormatError` naming the file for a missing file, an old pickled
    checkpoint (refused: reading one could run code), another kind of state file, or
    anything malformed. Never unpickles and never imports what a file names.
    """
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: {what} not found")
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(9)
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    n_header = int.from_bytes(head[:8], "little") if len(head) == 9 else -1
    looks_safetensors = 2 <= n_header <= min(_MAX_HEADER, size - 8) and head[8:9] == b"{"
    if not looks_safetensors and (head.startswith(b"PK\x03\x04") or (head[:1] == b"\x80" and head[1:2] in b"\x02\x03\x04\x05")):
        raise DataFormatError(
            f"{path}: a pickled {what} (the format livepose wrote before version 0.2). It is not read, because "
            "loading a pickle can run arbitrary code; delete it and start afresh (a run: overwrite=true; training: "
            "a new out_dir), or convert it with a trusted older livepose"
        )
    if not looks_safetensors:
        raise DataFormatError(f"{path}: not a livepose {what} (expected a {STATE_FORMAT} safetensors file)")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            if meta.get("format") != STATE_FORMAT:
                raise DataFormatError(f"{path}: not a livepose {what} (format {meta.get('format')!r}, expected {STATE_FORMAT!r})")
            if meta.get("kind") != kind:
                raise DataFormatError(f"{path}: holds a {meta.get('kind')!r} state, expected a {kind!r} {what}")
            names = list(f.keys())
            if _TREE not in names:
                raise DataFormatError(f"{path}: the {what} lacks its {_TREE!r} entry")
            arrays = {name: f.get_tensor(name) for name in names}
    except DataFormatError:
        raise
    except (SafetensorError, OSError, ValueError, TypeError, MemoryError) as exc:
        raise DataFormatError(f"{path}: not a readable livepose {what} ({type(exc).__name__}: {exc})") from None
    raw = arrays.pop(_TREE)
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise DataFormatError(f"{path}: the {what}'s {_TREE!r} entry must be a 1-d uint8 array of JSON")
    try:
        tree = json.loads(raw.tobytes().decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise DataFormatError(f"{path}: the {what}'s structure is not valid JSON ({exc})") from None
    except RecursionError:
        raise DataFormatError(f"{path}: the {what}'s structure is nested too deeply") from None
    return decode_state(tree, arrays, str(path))


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"bare {name} is not JSON (non-finite floats are stored tagged)")
