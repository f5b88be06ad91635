"""A pure-torch sparse 3D convolution (gather/scatter over a coordinate hash).

NeuralRecon's 3D networks run on torchsparse, a CUDA extension. livepose runs on the
CPU, so this module re-implements the three operations those networks use:

- a *submanifold* convolution (odd kernel, stride 1: outputs exist exactly at the input
  sites),
- a *down* convolution (kernel 2, stride 2: an output site exists wherever one of its
  8 children is active),
- a *transposed up* convolution (kernel 2, stride 2) onto a given finer set of sites.

Why gather/scatter rather than a masked dense ``conv3d``: a fragment volume is mostly
empty after occupancy pruning (a few percent of 96^3), so a gather over the active set
is both smaller and faster than a dense grid, and the cost follows the surface, not
the volume. :func:`dense_reference` gives the masked dense equivalent, which the tests
use to prove both agree on the active set.

Coordinates are integer voxel indices (N, 3) in *finest-grid units*; a tensor at
stride ``s`` has coordinates that are multiples of ``s`` (torchsparse's convention).
Weights are stored in the dense ``torch.nn.Conv3d`` layout (Cout, Cin, kx, ky, kz)
(``ConvTranspose3d``'s (Cin, Cout, kx, ky, kz) for the transposed conv), so that a
sparse layer and ``F.conv3d`` use the very same tensor; :func:`torchsparse_kernel_to_dense`
converts torchsparse's (k^3, Cin, Cout) kernels.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import nn
import torch.nn.functional as F

__all__ = [
    "SparseTensor",
    "CoordIndex",
    "KernelMap",
    "SparseConv3d",
    "SparseBatchNorm",
    "SparseReLU",
    "sparse_cat",
    "unique_coords",
    "dense_reference",
    "torchsparse_kernel_to_dense",
    "torchsparse_offsets",
]

_BITS = 20
_SHIFT = 1 << (_BITS - 1)


def encode(coords: torch.Tensor) -> torch.Tensor:
    """(N, 3) int64 coordinates in [-2^19, 2^19) -> (N,) unique int64 keys."""
    c = coords.long() + _SHIFT
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def decode(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`encode`: (N,) keys -> (N, 3) int64 coordinates."""
    mask = (1 << _BITS) - 1
    return torch.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], 1) - _SHIFT


def unique_coords(coords: torch.Tensor, return_inverse: bool = False):
    """``torch.unique(coords, dim=0)`` for (N, 3) integer coordinates, same order and inverse.

    Why: ``unique(dim=0)`` sorts rows with per-row tensor ops and took ~40 % of a
    NeuralRecon fragment pass; one 1-D unique over the packed keys gives the same
    lexicographic order (the packing is monotone per component) at a fraction of the cost.
    """
    c = coords.long()
    if c.numel() and (int(c.min()) < -_SHIFT or int(c.max()) >= _SHIFT):
        raise ValueError(f"unique_coords: coordinates must lie in [-2^{_BITS - 1}, 2^{_BITS - 1}), "
                         f"got [{int(c.min())}, {int(c.max())}]")
    keys = encode(c)
    if return_inverse:
        uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
        return decode(uniq), inverse
    return decode(torch.unique(keys, sorted=True))


class CoordIndex:
    """A sorted hash of a coordinate set: ``query`` returns row indices, -1 when absent."""

    def __init__(self, coords: torch.Tensor) -> None:
        keys = encode(coords)
        self.sorted_keys, self.order = torch.sort(keys)
        self.n = int(coords.shape[0])

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """(M, 3) -> (M,) int64 row of each coordinate in the indexed set, or -1."""
        if self.n == 0:
            return torch.full((coords.shape[0],), -1, dtype=torch.long, device=coords.device)
        keys = encode(coords)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.n - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))


@dataclass
class SparseTensor:
    """Features on a set of active voxels.

    Attributes:
        coords: (N, 3) int64 voxel coordinates in finest-grid units (multiples of ``stride``).
        feats: (N, C) float features.
        stride: the grid spacing of this tensor in finest-grid units.
        cache: kernel maps and coordinate indices, shared by tensors with the same coords.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int = 1
    cache: dict = field(default_factory=dict)

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same sites (and cached maps), new features."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)

    def index(self) -> CoordIndex:
        if "index" not in self.cache:
            self.cache["index"] = CoordIndex(self.coords)
        return self.cache["index"]


def _offsets(k: int, centred: bool, device: torch.device) -> torch.Tensor:
    """(k^3, 3) kernel offsets in (kx, ky, kz) weight order (z fastest, as ``view`` flattens), on ``device`` (the sites')."""
    r = range(-(k // 2), k // 2 + 1) if centred else range(k)
    return torch.tensor(list(itertools.product(r, r, r)), dtype=torch.long, device=device)


class KernelMap:
    """Which input site each output site reads through each kernel offset.

    Held two ways, built once per coordinate set and shared by every layer on it:
    ``table`` (N_out, K), the row of the input site at ``out + offset * scale`` or
    ``n_in`` when absent; and the list of present (output row, input row) pairs sorted by
    offset. :meth:`conv` uses the pairs when few are present (a surface: ~30 % of a
    3x3x3 neighbourhood), so that the cost follows the pairs and not N_out x K, and the
    table when most are (the coarse grid, solid occupied blocks), as one im2col gather
    and matmul, which beat a gather per offset by ~1.5x on the CPU.
    """

    SPARSE_BELOW = 0.6  # share of present pairs below which the pair list is used
    IM2COL_VALUES = 1 << 22  # most gathered values per chunk, either path (16 MB of float32)

    def __init__(self, table: torch.Tensor, n_in: int) -> None:
        self.table, self.n_in = table, n_in
        valid = table < n_in
        self.per_offset = valid.sum(0).tolist()
        self.starts = [0, *itertools.accumulate(self.per_offset)]  # each offset's first pair
        self.density = sum(self.per_offset) / max(1, table.numel())
        self._pairs: Optional[tuple[torch.Tensor, torch.Tensor]] = None

    def pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(P,) output rows and (P,) input rows of the present pairs, offset by offset."""
        if self._pairs is None:
            k, rows = torch.nonzero((self.table < self.n_in).t(), as_tuple=True)
            self._pairs = (rows, self.table[rows, k])
        return self._pairs

    def conv(self, feats: torch.Tensor, weight_kio: torch.Tensor) -> torch.Tensor:
        """sum_k feats[table[:, k]] @ W[k]; feats (N_in, Cin), W (K, Cin, Cout) -> (N_out, Cout)."""
        n_out, cout = self.table.shape[0], weight_kio.shape[2]
        if self.density < self.SPARSE_BELOW:
            rows, cols = self.pairs()
            out = feats.new_zeros(n_out, cout)
            budget = max(1, self.IM2COL_VALUES // max(1, feats.shape[1]))  # gathered rows per chunk
            starts = self.starts
            first = 0
            while first < len(self.per_offset):  # whole offsets per chunk, as many as the budget holds
                last = first + 1
                while last < len(self.per_offset) and starts[last + 1] - starts[first] <= budget:
                    last += 1
                lo, hi = starts[first], starts[last]
                if hi > lo:
                    parts = torch.split(feats[cols[lo:hi]], self.per_offset[first:last])
                    products = [g @ weight_kio[first + i] for i, g in enumerate(parts) if g.shape[0]]
                    out = out.index_add(0, rows[lo:hi], torch.cat(products).to(out.dtype))  # autocast: bf16/fp16 products
                first = last
            return out
        # im2col: one (rows, K * Cin) gather and one matmul, in row chunks of bounded size
        padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])], 0)
        k, cin = weight_kio.shape[:2]
        flat = weight_kio.reshape(k * cin, cout)
        step = max(1, self.IM2COL_VALUES // (k * cin))
        chunks = [padded[t].reshape(t.shape[0], k * cin) @ flat for t in torch.split(self.table, step)]
        return chunks[0] if len(chunks) == 1 else torch.cat(chunks)  # split always gives one chunk at least


def _kernel_map(index: CoordIndex, out_coords: torch.Tensor, offsets: torch.Tensor, scale: int) -> KernelMap:
    """The :class:`KernelMap` of ``out_coords`` reading ``index``'s sites at ``out + offset * scale``."""
    q = out_coords[:, None, :] + offsets[None, :, :] * scale
    rows = index.query(q.reshape(-1, 3)).reshape(out_coords.shape[0], offsets.shape[0])
    return KernelMap(torch.where(rows < 0, torch.full_like(rows, index.n), rows), index.n)


class SparseConv3d(nn.Module):
    """Sparse 3D convolution with the dense ``Conv3d`` weight layout.

    kernel_size odd and stride 1: submanifold conv (outputs at the input sites).
    kernel_size 2 and stride 2: down conv (outputs at the parents of the input sites).
    transposed (kernel 2, stride 2): ``forward(x, target)`` writes onto ``target``'s sites,
    which must be at half ``x``'s stride (the cached fine tensor of the matching down conv).
    kernel_size 1: a per-site linear map.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 transposed: bool = False, bias: bool = False) -> None:
        super().__init__()
        if transposed and (kernel_size != 2 or stride != 2):
            raise ValueError(f"transposed sparse conv supports kernel 2 / stride 2 only, got k={kernel_size} s={stride}")
        if not transposed and stride == 2 and kernel_size != 2:
            raise ValueError(f"strided sparse conv supports kernel 2 only, got k={kernel_size}")
        if stride == 1 and kernel_size % 2 == 0:
            raise ValueError(f"stride-1 sparse conv needs an odd kernel, got k={kernel_size}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.transposed = kernel_size, stride, transposed
        k = kernel_size
        shape = (in_channels, out_channels, k, k, k) if transposed else (out_channels, in_channels, k, k, k)
        self.weight = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * k ** 3
        nn.init.uniform_(self.weight, -1.0 / fan_in ** 0.5, 1.0 / fan_in ** 0.5)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, transposed={self.transposed}")

    def _kio(self) -> torch.Tensor:
        """The weight as (K, Cin, Cout) in ``_offsets`` order."""
        w = self.weight
        if self.transposed:
            return w.flatten(2).permute(2, 0, 1)
        return w.flatten(2).permute(2, 1, 0)

    def forward(self, x: SparseTensor, target: Optional[SparseTensor] = None) -> SparseTensor:
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(f"sparse conv expects {self.in_channels} input channels, got {x.feats.shape[1]}")
        k, s = self.kernel_size, x.stride
        if self.transposed:
            if target is None or target.stride * 2 != s:
                raise ValueError("transposed sparse conv needs the target (finer) tensor at half the input stride")
            key = ("up", s)
            if key not in target.cache:
                # fine site p reads coarse site p - offset*s_fine, the inverse of the down map
                target.cache[key] = _kernel_map(x.index(), target.coords, -_offsets(2, False, target.coords.device), target.stride)
            out = target.cache[key].conv(x.feats, self._kio())
            result = target.replace(out)
        elif self.stride == 2:
            key = ("down", s)
            if key not in x.cache:
                parents = unique_coords(torch.div(x.coords, 2 * s, rounding_mode="floor") * (2 * s))
                coarse = SparseTensor(parents, x.feats.new_zeros(0), 2 * s)
                x.cache[key] = (coarse, _kernel_map(x.index(), parents, _offsets(2, False, parents.device), s))
            coarse, kmap = x.cache[key]
            out = kmap.conv(x.feats, self._kio())
            result = coarse.replace(out)
        elif k == 1:
            result = x.replace(x.feats @ self.weight.flatten(1).t())
        else:
            key = ("sub", k, s)
            if key not in x.cache:
                x.cache[key] = _kernel_map(x.index(), x.coords, _offsets(k, True, x.coords.device), s)
            result = x.replace(x.cache[key].conv(x.feats, self._kio()))
        if self.bias is not None:
            result = result.replace(result.feats + self.bias)
        return result


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the active sites only (torchsparse's ``spnn.BatchNorm``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        if self.training and x.feats.shape[0] <= 1:
            # batch statistics of one site are undefined; fall back to the running ones
            return x.replace(F.batch_norm(x.feats, self.running_mean, self.running_var, self.weight, self.bias,
                                          False, 0.0, self.eps))
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.relu(x.feats))


def sparse_cat(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Channel concatenation of two tensors on the same sites (same coords, same order)."""
    if a.coords.shape != b.coords.shape or not torch.equal(a.coords, b.coords):
        raise ValueError("sparse_cat needs two tensors on the same sites")
    return a.replace(torch.cat([a.feats, b.feats], 1))


# ----------------------------------------------------------------------------- reference and conversion


def dense_reference(conv: SparseConv3d, x: SparseTensor, target: Optional[SparseTensor] = None) -> torch.Tensor:
    """The masked dense equivalent of ``conv(x)``: features at the output sites, (N_out, Cout).

    Scatter ``x`` into a zero-filled dense grid (at ``x``'s stride), run the dense
    ``conv3d`` / ``conv_transpose3d`` with the same weight, read the output grid back at
    the sparse output sites. Only for tests and small inputs.
    """
    s = x.stride
    origin = torch.div(x.coords.min(0).values, 2 * s, rounding_mode="floor") * (2 * s) - 4 * s
    grid_idx = torch.div(x.coords - origin, s, rounding_mode="floor")
    size = (int(grid_idx.max()) + 6) // 2 * 2 + 2
    dense = x.feats.new_zeros(1, x.feats.shape[1], size, size, size)
    dense[0, :, grid_idx[:, 0], grid_idx[:, 1], grid_idx[:, 2]] = x.feats.t()
    w = conv.weight
    if conv.transposed:
        out = F.conv_transpose3d(dense, w, stride=2)
        coords, step = target.coords, s // 2
    elif conv.stride == 2:
        out = F.conv3d(dense, w, stride=2)
        coords = unique_coords(torch.div(x.coords, 2 * s, rounding_mode="floor") * (2 * s))
        step = 2 * s
    else:
        out = F.conv3d(dense, w, padding=conv.kernel_size // 2)
        coords, step = x.coords, s
    idx = torch.div(coords - origin, step, rounding_mode="floor")
    res = out[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()
    if conv.bias is not None:
        res = res + conv.bias
    return res


def torchsparse_offsets(k: int) -> torch.Tensor:
    """(k^3, 3) offsets in torchsparse v1's kernel order: x fastest for odd k, z fastest for even k.

    Odd kernels span -(k//2)..k//2, even ones 0..k-1 (in units of the input stride).
    """
    if k % 2 == 1:
        r = list(range(-(k // 2), k // 2 + 1))
        return torch.tensor([[x, y, z] for z in r for y in r for x in r], dtype=torch.long)
    r = list(range(k))
    return torch.tensor([[x, y, z] for x in r for y in r for z in r], dtype=torch.long)


def torchsparse_kernel_to_dense(kernel: torch.Tensor, transposed: bool = False) -> torch.Tensor:
    """torchsparse ``spnn.Conv3d.kernel`` (k^3, Cin, Cout) or (Cin, Cout) -> our weight.

    Returns (Cout, Cin, k, k, k), or (Cin, Cout, k, k, k) for a transposed conv.
    """
    if kernel.dim() == 2:
        kernel = kernel[None]
    kk, cin, cout = kernel.shape
    k = round(kk ** (1.0 / 3.0))
    if k ** 3 != kk:
        raise ValueError(f"torchsparse kernel has {kk} offsets, which is not a cube k^3")
    offs = torchsparse_offsets(k)
    base = offs.min(0).values
    dense = kernel.new_zeros(k, k, k, cin, cout)
    i = offs - base
    dense[i[:, 0], i[:, 1], i[:, 2]] = kernel
    if transposed:
        return dense.permute(3, 4, 0, 1, 2).contiguous()
    return dense.permute(4, 3, 0, 1, 2).contiguous()
