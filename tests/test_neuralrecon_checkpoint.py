"""The official-checkpoint loader maps module.* keys and torchsparse kernels onto our layout."""

from __future__ import annotations

import pytest
import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.sparse import SparseConv3d
from livepose.plugins.neuralrecon.checkpoint import load_official_checkpoint
from livepose.plugins.neuralrecon.model import NeuralRecon, NeuralReconConfig

SMALL = NeuralReconConfig(image_width=64, image_height=64, n_vox=16, voxel_size=0.1, width=0.25, alpha=0.5)


def _kernel_order(k: int) -> list[tuple[int, int, int]]:
    """torchsparse v1's kernel order (x fastest for odd k, z fastest for even), written out here."""
    if k % 2:
        r = range(-(k // 2), k // 2 + 1)
        return [(x, y, z) for z in r for y in r for x in r]
    return [(x, y, z) for x in range(k) for y in range(k) for z in range(k)]


def _to_torchsparse(weight: torch.Tensor, transposed: bool) -> torch.Tensor:
    """Our dense-layout weight -> a torchsparse kernel (k^3, Cin, Cout), (Cin, Cout) for k = 1."""
    k = weight.shape[-1]
    rows = []
    for off in _kernel_order(k):
        i = [o + (k // 2 if k % 2 else 0) for o in off]
        w = weight[:, :, i[0], i[1], i[2]]
        rows.append(w if transposed else w.t())
    kernel = torch.stack(rows)
    return kernel[0] if k == 1 else kernel


def _official_layout(model: NeuralRecon) -> dict:
    """A state dict laid out like the original's: module. prefix, torchsparse kernels, no G-."""
    convs = {n: m for n, m in model.named_modules() if isinstance(m, SparseConv3d)}
    out = {}
    for key, value in model.state_dict().items():
        if ".defusion_nets." in key:
            continue
        prefix = key.rsplit(".", 1)[0]
        if prefix in convs and key.endswith(".weight"):
            out[f"module.{prefix}.kernel"] = _to_torchsparse(value, convs[prefix].transposed)
        else:
            out[f"module.{key}"] = value
    return out


def test_official_layout_loads_exactly_and_reports_the_rest():
    torch.manual_seed(0)
    source = NeuralRecon(SMALL)
    for p in source.parameters():
        p.data.normal_()
    official = _official_layout(source)
    assert any(v.dim() == 3 and v.shape[0] == 27 for v in official.values())  # torchsparse kernels present
    assert any(k.endswith("up1.0.net.0.kernel") for k in official)  # a transposed one
    official["module.neucon_net.some_removed_layer.kernel"] = torch.zeros(27, 2, 2)
    official["module.backbone2d.not_ours.weight"] = torch.zeros(3)
    dropped = "module.neucon_net.tsdf_preds.0.bias"
    del official[dropped]
    official["module.neucon_net.occ_preds.0.weight"] = torch.zeros(1, 5)  # wrong shape

    target = NeuralRecon(SMALL)
    report = load_official_checkpoint(target, {"epoch": 47, "model": official})
    assert sorted(report.unmapped) == ["module.backbone2d.not_ours.weight", "module.neucon_net.some_removed_layer.kernel"]
    assert [m[0] for m in report.shape_mismatch] == ["neucon_net.occ_preds.0.weight"]
    assert "neucon_net.tsdf_preds.0.bias" in report.not_in_checkpoint
    assert all(".defusion_nets." in k or k in ("neucon_net.tsdf_preds.0.bias", "neucon_net.occ_preds.0.weight")
               for k in report.not_in_checkpoint)
    src, dst = source.state_dict(), target.state_dict()
    for key in report.loaded:
        torch.testing.assert_close(dst[key], src[key], msg=key)
    assert len(report.loaded) == len(official) - 3
    assert "could not be mapped" in report.summary()


def test_bad_checkpoint_files_name_the_file(tmp_path):
    with pytest.raises(DataFormatError, match="not found"):
        load_official_checkpoint(NeuralRecon(SMALL), tmp_path / "missing.ckpt")
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DataFormatError, match="bad.ckpt"):
        load_official_checkpoint(NeuralRecon(SMALL), bad)
    with pytest.raises(DataFormatError, match="state dict"):
        load_official_checkpoint(NeuralRecon(SMALL), {"model": {}})
