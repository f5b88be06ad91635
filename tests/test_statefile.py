"""Checkpoints that cannot run code (issue 16, item 1): the state file format, every reading path.

A malicious pickle (its ``__reduce__`` creates a marker file) at each path livepose reads a
checkpoint from must create no marker and give a clear error; every bundled method's
``Reconstruction.state_dict()`` must survive the format exactly.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from livepose.core import plugins
from livepose.core.config import compose
from livepose.core.datasets import open_dataset
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.runner import CHECKPOINT_FILE, run_online
from livepose.core.scheduler import OnlineSession
from livepose.core.statefile import read_state, write_state
from scheduler_helpers import count_parts

pytestmark = pytest.mark.usefixtures("keep_logging")


class _Exploit:
    """Unpickling this calls ``open(marker, "w")``: the proof that a reader ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _malicious_files(tmp_path: Path) -> dict[str, tuple[bytes, Path]]:
    """The same exploit as a raw pickle and as a torch.save zip (the two old formats)."""
    out = {}
    for kind in ("pickle", "torch"):
        marker = tmp_path / f"marker-{kind}"
        payload = {"format": "livepose-session-1", "session": _Exploit(marker), "model": _Exploit(marker)}
        if kind == "pickle":
            data = pickle.dumps(payload, protocol=4)
        else:
            path = tmp_path / "tmp.pt"
            torch.save(payload, path)
            data = path.read_bytes()
            path.unlink()
        out[kind] = (data, marker)
    return out


def _equal(a, b, where="state") -> None:
    """Recursive exact equality, types included (a tuple stays a tuple, int keys stay int)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)[:5]} != {list(b)[:5]}"
        for k in a:
            _equal(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_round_trip_keeps_every_supported_type_exactly(tmp_path):
    state = {
        "ints": {0: np.arange(5, dtype=np.int64), -3: np.zeros((0, 3), np.float32), 2**70: "big key"},
        "tuple_keys": {(1, 2, 3): np.ones((2, 2), np.uint16), (0, -1, 5): np.array([True, False])},
        "floats": [1.5, float("nan"), float("inf"), -float("inf"), -0.0, 5e-324],
        "nested": ({"a": None, "b": True}, ["x", 3]),
        "scalars": [np.float32(1.25), np.int16(-7), np.bool_(True), np.float64(np.pi)],
        "tensors": [torch.arange(6).reshape(2, 3), torch.zeros(0, dtype=torch.float16), torch.tensor(3.5),
                    torch.ones(2, dtype=torch.bfloat16), torch.arange(12).reshape(3, 4).t()],  # non-contiguous
        "big_endian": np.arange(4, dtype=">f8"),
        "$dollar": "a key that looks like a tag",
        "rng": np.random.default_rng(5).bit_generator.state,
    }
    path = write_state(tmp_path / "s.ckpt", state, kind="session")
    back = read_state(path, kind="session")
    state["big_endian"] = state["big_endian"].astype("<f8")  # stored little-endian, equal values
    _equal(state, back)
    assert path.read_bytes()[8:9] == b"{" and b"\x80\x04" not in path.read_bytes()[:64]  # safetensors, not a pickle


@pytest.mark.parametrize("value", [object(), {1, 2}, np.array(["a"]), np.array([1 + 2j]), torch.eye(2).to_sparse(),
                                   b"bytes"], ids=["object", "set", "str-array", "complex", "sparse", "bytes"])
def test_what_cannot_be_stored_is_refused_when_writing_naming_where(tmp_path, value):
    with pytest.raises(TypeError, match=r"session\['x'\]\[1\]"):
        write_state(tmp_path / "s.ckpt", {"x": [0, value]}, kind="session")
    assert not (tmp_path / "s.ckpt").exists() and not list(tmp_path.iterdir())  # no partial file either


def test_malicious_pickle_at_every_reading_path_runs_nothing(tmp_path):
    """Session load, run resume (API and CLI) and the training harness's checkpoint.pt."""
    from livepose.core import cli
    from livepose.core.training.harness import fit, load_checkpoint

    for kind, (data, marker) in _malicious_files(tmp_path).items():
        folder = tmp_path / kind
        folder.mkdir()
        ckpt = folder / CHECKPOINT_FILE
        ckpt.write_bytes(data)
        with pytest.raises(DataFormatError, match=r"session\.ckpt: a pickled session checkpoint .* can run arbitrary code"):
            OnlineSession(count_parts(), "deintegrate", {}).load(ckpt)
        with pytest.raises(DataFormatError, match=r"a pickled run checkpoint"):
            run_online(compose("run", ["dataset.n_frames=10", "dataset.height=32", "dataset.width=32", f"resume={folder}"]),
                       tmp_path / f"out-{kind}")
        assert cli.main(["run", "dataset.n_frames=10", f"resume={ckpt}", f"hydra.run.dir={tmp_path / f'cli-{kind}'}"]) == 1
        train = tmp_path / f"train-{kind}"
        train.mkdir()
        (train / "checkpoint.pt").write_bytes(data)
        with pytest.raises(DataFormatError, match=r"checkpoint\.pt: a pickled training checkpoint"):
            load_checkpoint(train / "checkpoint.pt")
        model = torch.nn.Linear(2, 1)
        with pytest.raises(DataFormatError, match=r"checkpoint\.pt: a pickled training checkpoint"):
            fit(model, lambda split, rng: iter(lambda: torch.zeros(1, 2), None), lambda m, b: m(b).sum(),
                {"steps": 2, "progress": False}, train)  # resume=True is the default: it reads checkpoint.pt
        assert not marker.exists(), f"the {kind} exploit ran"


def test_hostile_state_files_are_refused_naming_the_file(tmp_path):
    good = write_state(tmp_path / "good.ckpt", {"a": np.arange(3)}, kind="session")
    raw = good.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])

    def variant(name: str, data: bytes) -> Path:
        p = tmp_path / name
        p.write_bytes(data)
        return p

    def with_header(name: str, h: dict, body: bytes = raw[8 + n:]) -> Path:
        text = json.dumps(h).encode()
        return variant(name, len(text).to_bytes(8, "little") + text + body)

    def with_tree(name: str, tree) -> Path:
        arrays = {"a0": np.arange(3)}
        from safetensors.numpy import save_file

        text = tree if isinstance(tree, str) else json.dumps(tree)
        arrays["__tree__"] = np.frombuffer(text.encode(), np.uint8)
        save_file(arrays, str(tmp_path / name), metadata={"format": "livepose-state-1", "kind": "session"})
        return tmp_path / name

    cases = {
        variant("empty.ckpt", b""): "not a livepose session",
        variant("text.ckpt", b"not a checkpoint at all"): "not a livepose session",
        variant("huge_header.ckpt", (10**15).to_bytes(8, "little") + b"{}"): "not a livepose session",
        variant("truncated.ckpt", raw[:-5]): "not a readable livepose session",
        with_header("other_format.ckpt", {**header, "__metadata__": {"format": "x", "kind": "session"}}): "format 'x'",
        with_header("other_kind.ckpt", {**header, "__metadata__": {"format": "livepose-state-1", "kind": "training"}}):
            "holds a 'training' state",
        with_tree("missing_array.ckpt", {"a": {"$ndarray": "a7"}}): "refers to array 'a7'",
        with_tree("unknown_tag.ckpt", {"a": {"$eval": "__import__('os')"}}): "unknown entry",
        with_tree("bad_float.ckpt", {"a": {"$float": "1e999"}}): "'\\$float' must be",
        with_tree("bad_pairs.ckpt", {"$dict": [[1]]}): "pairs",
        with_tree("unhashable.ckpt", {"$dict": [[[1, 2], 3]]}): "not hashable",
        with_tree("deep.ckpt", "[" * 100_000 + "]" * 100_000): "nested too deeply",
        with_tree("bare_nan.ckpt", '{"a": NaN}'): "not valid JSON",
    }
    for path, message in cases.items():
        with pytest.raises(DataFormatError, match=message) as err:
            read_state(path, kind="session", what="session checkpoint")
        assert path.name in str(err.value)


def test_a_session_checkpoint_without_its_parts_is_a_clear_error(tmp_path):
    s = OnlineSession(count_parts(), "deintegrate", {"bundle_size": 2})
    state = s.state_dict()
    for key, value in (("bundles", None), ("poses", {"0": [1, 2]}), ("frames", {0: {"index": 0}})):
        broken = {**state}
        if value is None:
            del broken[key]
        else:
            broken[key] = value
        path = write_state(tmp_path / f"{key}.ckpt", broken, kind="session")
        with pytest.raises(DataFormatError, match=f"{key}.ckpt"):
            OnlineSession(count_parts(), "deintegrate", {"bundle_size": 2}).load(path)
    run_state = write_state(tmp_path / CHECKPOINT_FILE, {"format": "livepose-run-2", "t": 3}, kind="run")  # no 'session'
    with pytest.raises(DataFormatError, match=r"the run checkpoint lacks \['inputs', 'session'"):
        run_online(compose("run", ["dataset.n_frames=10", "dataset.height=32", "dataset.width=32", f"resume={run_state}"]),
                   tmp_path / "out")


#: each bundled method, built small: (method node overrides, frame size)
METHODS = {
    "rgbd": ["method=rgbd", "method.voxel_size=0.08"],
    "deepvideomvs": ["method=deepvideomvs"],
    "atlas": ["method=atlas"],
    "neuralrecon": ["method=neuralrecon", "method.untrained=true", "method.exact_site_removal=true", "method.model.n_vox=16",
                    *(f"+method.model.{k}={v}" for k, v in
                      dict(image_width=64, image_height=64, voxel_size=0.1, width=0.25, alpha=0.5).items())],
}


def _feed(session: OnlineSession, dataset, gt: np.ndarray, ts: range) -> None:
    for t in ts:
        session.add_frame(dataset[t], gt[t])
        if t == ts.stop - 1 and t >= 4:  # move two early frames: an update (de-integration) before the save
            moved = {i: gt[i] @ np.array([[1, 0, 0, 0.3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]) for i in (0, 1)}
            session.update_poses(moved)
        session.step()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(METHODS))
def test_every_methods_state_survives_a_state_file_exactly(tmp_path, name):
    """numpy arrays, tensors, dicts with int and tuple keys, lists, tuples, ints: all back, bit for bit."""
    node = compose("run", METHODS[name]).method
    spec = plugins.get_method(name)
    parts = spec.build(node)
    dataset = open_dataset({"name": "synthetic", "n_frames": 40, "height": 64, "width": 80})
    gt = dataset.gt_poses
    filt = {"bundle_size": 2, "keyframe_translation_m": 0.03, "update_threshold_m": 0.2}
    first = OnlineSession(parts, "deintegrate", filt)
    _feed(first, dataset, gt, range(0, 12))
    assert first.counts["new"] >= 2 and first.counts["update"] >= 1, first.counts
    path = first.save(tmp_path / "session.ckpt")
    second = OnlineSession(parts, "deintegrate", filt).load(path)
    _equal(first.reconstruction.state_dict(), second.reconstruction.state_dict(), f"{name} state")
    np.testing.assert_array_equal(first.mesh().vertices, second.mesh().vertices)
    _feed(first, dataset, gt, range(12, 16))  # the loaded state works on: same result as the original
    _feed(second, dataset, gt, range(12, 16))
    _equal(first.reconstruction.state_dict(), second.reconstruction.state_dict(), f"{name} state after more steps")


def test_the_old_resume_identity_is_replaced_by_the_fingerprint(tmp_path):
    """A checkpoint of another scene folder with the same name is refused, the differing key named."""
    import shutil

    from livepose.core.posestream import write_posestream
    from livepose.core.posestream.static import static_stream

    src = tmp_path / "a" / "scene"
    _tiny_dvmvs(src)
    other = tmp_path / "b" / "scene"  # same basename, another folder (a copy with one pose moved)
    shutil.copytree(src, other)
    write_posestream(tmp_path / "stream.txt", static_stream(open_dataset({"name": "dvmvs", "root": str(src)}).gt_poses))
    base = ["dataset=dvmvs", "posestream=livepose", f"posestream.file={tmp_path / 'stream.txt'}", "method.voxel_size=0.1",
            "eval.stride=4", "eval.trim=false", "filter.bundle_size=2", "filter.keyframe_translation_m=0.0",
            "checkpoint_every=3", "save_meshes=false"]

    class Stop(Exception):
        pass

    def stop(t, events):
        if t == 4:
            raise Stop

    with pytest.raises(Stop):
        run_online(compose("run", [*base, f"dataset.root={src}"]), tmp_path / "run", on_step=stop)
    with pytest.raises(ConfigError, match=r"other settings for \['dataset.root'\].*saved '.*a/scene', now '.*b/scene'"):
        run_online(compose("run", [*base, f"dataset.root={other}", f"resume={tmp_path / 'run'}"]), tmp_path / "run")
    m = run_online(compose("run", [*base, f"dataset.root={src}", f"resume={tmp_path / 'run'}"]), tmp_path / "run")
    assert m["n_frames"] == 8 and m["fingerprint_inputs"]["dataset.root"] == str(src.resolve())


def _tiny_dvmvs(root: Path, n: int = 8, size=(24, 32)) -> None:
    """A DeepVideoMVS scene folder of n frames looking at a wall 1.5 m away, the camera sliding sideways."""
    from PIL import Image

    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    h, w = size
    K = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    np.savetxt(root / "K.txt", K)
    poses = []
    for i in range(n):
        Image.fromarray(np.full((h, w, 3), (40 + 20 * i) % 256, np.uint8)).save(root / "images" / f"{i:04d}.png")
        Image.fromarray(np.full((h, w), 1500, np.uint16)).save(root / "depth" / f"{i:04d}.png")
        p = np.eye(4)
        p[0, 3] = 0.05 * i
        poses.append(p.reshape(-1))
    np.savetxt(root / "poses.txt", np.array(poses))
