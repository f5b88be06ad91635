"""The pure-torch sparse conv equals a masked dense conv3d on the active set."""

from __future__ import annotations

import pytest
import torch

from livepose.core.nn.sparse import (
    KernelMap,
    SparseConv3d,
    SparseTensor,
    dense_reference,
    torchsparse_kernel_to_dense,
    torchsparse_offsets,
    unique_coords,
)


def _random_sites(n: int, box: int, stride: int = 1, seed: int = 0) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    coords = torch.unique(torch.randint(-box, box, (n, 3), generator=g) * stride, dim=0)
    feats = torch.randn(coords.shape[0], 5, generator=g, dtype=torch.float64)
    return SparseTensor(coords, feats, stride)


@pytest.mark.parametrize("k,stride", [(3, 1), (3, 2), (5, 1), (1, 1)])
def test_submanifold_matches_dense(k, stride):
    torch.manual_seed(1)
    x = _random_sites(300, 6, stride)
    conv = SparseConv3d(5, 7, kernel_size=k).double()
    out = conv(x)
    assert torch.equal(out.coords, x.coords)
    torch.testing.assert_close(out.feats, dense_reference(conv, x))


def test_down_and_transposed_up_match_dense():
    torch.manual_seed(2)
    x = _random_sites(300, 6)
    down = SparseConv3d(5, 4, kernel_size=2, stride=2, bias=True).double()
    y = down(x)
    assert y.stride == 2 and bool((y.coords % 2 == 0).all())
    # every parent has at least one child and every child has its parent
    assert y.coords.shape[0] == torch.unique(torch.div(x.coords, 2, rounding_mode="floor"), dim=0).shape[0]
    torch.testing.assert_close(y.feats, dense_reference(down, x))
    up = SparseConv3d(4, 3, kernel_size=2, stride=2, transposed=True).double()
    z = up(y, target=x)
    assert torch.equal(z.coords, x.coords)
    torch.testing.assert_close(z.feats, dense_reference(up, y, target=x))


@pytest.mark.parametrize("path", ["pairs", "pairs_chunked", "im2col", "im2col_chunked"])
def test_both_kernel_map_paths_match_dense(path, monkeypatch):
    """The pair list (sparse neighbourhoods) and the im2col gather (dense ones), each in
    one chunk or in several, compute the same conv, forward and backward."""
    monkeypatch.setattr(KernelMap, "SPARSE_BELOW", 2.0 if path.startswith("pairs") else -1.0)
    if path == "im2col_chunked":
        monkeypatch.setattr(KernelMap, "IM2COL_VALUES", 5 * 27 * 7)  # 7 rows per chunk
    if path == "pairs_chunked":
        monkeypatch.setattr(KernelMap, "IM2COL_VALUES", 5 * 150)  # ~150 pairs: one or a few offsets per chunk
    torch.manual_seed(3)
    dense_block = torch.stack(torch.meshgrid(*[torch.arange(5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = unique_coords(torch.cat([dense_block, torch.randint(-8, 8, (60, 3))]))
    x = SparseTensor(coords, torch.randn(coords.shape[0], 5, dtype=torch.float64, requires_grad=True))
    conv = SparseConv3d(5, 4, kernel_size=3, bias=True).double()
    out = conv(x)
    torch.testing.assert_close(out.feats, dense_reference(conv, x))
    grad_sparse = torch.autograd.grad(out.feats.square().sum(), [x.feats, conv.weight])
    grad_dense = torch.autograd.grad(dense_reference(conv, x).square().sum(), [x.feats, conv.weight])
    for a, b in zip(grad_sparse, grad_dense):
        torch.testing.assert_close(a, b)
    down = SparseConv3d(5, 3, kernel_size=2, stride=2).double()
    torch.testing.assert_close(down(x).feats, dense_reference(down, x))


def test_gradients_flow_to_weights_and_features():
    x = _random_sites(100, 4)
    x.feats.requires_grad_(True)
    conv = SparseConv3d(5, 2).double()
    conv(x).feats.sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
    assert x.feats.grad.abs().sum() > 0


def _torchsparse_semantics(x: SparseTensor, kernel: torch.Tensor, transposed_target=None) -> torch.Tensor:
    """What torchsparse v1 computes, written from its definition: out[o] = sum_n in[o + off_n*s] K[n]."""
    k = round(kernel.shape[0] ** (1 / 3))
    offs = torchsparse_offsets(k)
    lut = {tuple(c.tolist()): i for i, c in enumerate(x.coords)}
    if transposed_target is not None:
        s = transposed_target.stride
        out = torch.zeros(transposed_target.coords.shape[0], kernel.shape[2], dtype=x.feats.dtype)
        for j, p in enumerate(transposed_target.coords.tolist()):
            for n, off in enumerate(offs.tolist()):
                q = tuple(p[d] - off[d] * s for d in range(3))
                if q in lut:
                    out[j] += x.feats[lut[q]] @ kernel[n]
        return out
    s = x.stride
    out = torch.zeros(x.coords.shape[0], kernel.shape[2], dtype=x.feats.dtype)
    for j, o in enumerate(x.coords.tolist()):
        for n, off in enumerate(offs.tolist()):
            q = tuple(o[d] + off[d] * s for d in range(3))
            if q in lut:
                out[j] += x.feats[lut[q]] @ kernel[n]
    return out


def test_torchsparse_kernel_layout_converts_exactly():
    torch.manual_seed(3)
    x = _random_sites(60, 3)
    kernel = torch.randn(27, 5, 6, dtype=torch.float64)
    conv = SparseConv3d(5, 6, 3).double()
    with torch.no_grad():
        conv.weight.copy_(torchsparse_kernel_to_dense(kernel))
    torch.testing.assert_close(conv(x).feats, _torchsparse_semantics(x, kernel))
    # an asymmetric kernel makes the check sensitive to the offset order
    assert not torch.allclose(torchsparse_kernel_to_dense(kernel), torchsparse_kernel_to_dense(kernel.flip(0)))


def test_torchsparse_transposed_kernel_converts_exactly():
    torch.manual_seed(4)
    fine = _random_sites(80, 4)
    coarse = SparseConv3d(5, 5, 2, 2).double()(fine)
    kernel = torch.randn(8, 5, 3, dtype=torch.float64)
    up = SparseConv3d(5, 3, 2, 2, transposed=True).double()
    with torch.no_grad():
        up.weight.copy_(torchsparse_kernel_to_dense(kernel, transposed=True))
    torch.testing.assert_close(up(coarse, target=fine).feats,
                               _torchsparse_semantics(coarse.replace(coarse.feats.detach()), kernel, fine))


def test_bad_configurations_are_rejected():
    with pytest.raises(ValueError, match="odd kernel"):
        SparseConv3d(2, 2, kernel_size=2)
    with pytest.raises(ValueError, match="kernel 2"):
        SparseConv3d(2, 2, kernel_size=3, stride=2)
    with pytest.raises(ValueError, match="input channels"):
        SparseConv3d(3, 2)(_random_sites(10, 2))
    with pytest.raises(ValueError, match="not a cube"):
        torchsparse_kernel_to_dense(torch.zeros(26, 2, 2))


@pytest.mark.parametrize("n", [0, 1, 300, 4000])
def test_unique_coords_matches_torch_unique_rows(n):
    g = torch.Generator().manual_seed(n)
    c = torch.randint(-(2**19), 2**19, (n, 3), generator=g)
    c[: n // 2] = torch.randint(-5, 5, (n // 2, 3), generator=g)  # many repeats
    c = torch.cat([c, c[: n // 3]])
    ref, ref_inv = torch.unique(c, dim=0, return_inverse=True)
    got, got_inv = unique_coords(c, return_inverse=True)
    assert torch.equal(got, ref) and torch.equal(got_inv, ref_inv)
    assert torch.equal(unique_coords(c), ref)


def test_unique_coords_out_of_range_is_named():
    with pytest.raises(ValueError, match=r"coordinates must lie in \[-2\^19, 2\^19\), got \[0, 524288\]"):
        unique_coords(torch.tensor([[0, 0, 2**19]]))
