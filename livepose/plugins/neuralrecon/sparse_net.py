"""NeuralRecon's sparse 3D networks on livepose's pure-torch sparse conv.

:class:`SPVCNN` (one per level) and :class:`ConvGRU` (the fusion G+, and the same
architecture for the learned de-integration G-) keep the original's module tree and
names, so the official ``module.neucon_net.*`` keys map onto them by name.

Deviation from the original, on purpose: the original voxelises the fragment's voxel
centres again in an "aligned camera" frame before its sparse convs, so points and
voxels differ and it needs point<->voxel interpolation. Here the sparse convs run
directly on the level's world-aligned voxel grid, so the points *are* the voxels:
voxel->point at stride 1 is the identity, and at coarser strides it is the same
normalised trilinear interpolation (:func:`devoxelize`).
"""

from __future__ import annotations

import torch
from torch import nn

from livepose.core.nn.sparse import SparseBatchNorm, SparseConv3d, SparseReLU, SparseTensor, sparse_cat

__all__ = ["SPVCNN", "ConvGRU", "SConv3d", "devoxelize", "voxelize_mean", "spvcnn_channels"]


def devoxelize(coarse: SparseTensor, points: torch.Tensor) -> torch.Tensor:
    """Normalised trilinear interpolation of ``coarse`` features at integer ``points`` (N, 3).

    Missing corner voxels get weight 0 and the remaining weights are renormalised.
    Returns (N, C).
    """
    s = coarse.stride
    if s == 1:
        rows = coarse.index().query(points)
        if bool((rows < 0).any()):
            raise ValueError("devoxelize at stride 1 needs every point to be a voxel of the tensor")
        return coarse.feats[rows]
    u = points.double() / s
    base = torch.floor(u)
    frac = (u - base).float()
    base = base.long()
    out = coarse.feats.new_zeros(points.shape[0], coarse.feats.shape[1])
    total = coarse.feats.new_zeros(points.shape[0], 1)
    padded = torch.cat([coarse.feats, coarse.feats.new_zeros(1, coarse.feats.shape[1])], 0)
    index = coarse.index()
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                d = torch.tensor([dx, dy, dz], device=points.device)
                rows = index.query((base + d) * s)
                w = torch.prod(torch.where(d.bool(), frac, 1 - frac), dim=1, keepdim=True)
                w = torch.where(rows[:, None] >= 0, w, torch.zeros_like(w))
                out = out + w * padded[torch.where(rows < 0, torch.full_like(rows, index.n), rows)]
                total = total + w
    return out / total.clamp_min(1e-8)


def voxelize_mean(feats: torch.Tensor, points: torch.Tensor, target: SparseTensor) -> SparseTensor:
    """Mean of point features (N, C) inside each voxel of ``target`` (its sites, its stride)."""
    s = target.stride
    parents = torch.div(points, s, rounding_mode="floor") * s
    rows = target.index().query(parents)
    if bool((rows < 0).any()):
        raise ValueError("voxelize_mean: a point falls outside the target's voxels")
    n = target.coords.shape[0]
    summed = feats.new_zeros(n, feats.shape[1]).index_add(0, rows, feats)
    count = feats.new_zeros(n).index_add(0, rows, torch.ones_like(rows, dtype=feats.dtype))
    return target.replace(summed / count.clamp_min(1)[:, None])


class BasicConvolutionBlock(nn.Module):
    def __init__(self, inc: int, outc: int, ks: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.net = nn.Sequential(SparseConv3d(inc, outc, ks, stride), SparseBatchNorm(outc), SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


class BasicDeconvolutionBlock(nn.Module):
    def __init__(self, inc: int, outc: int) -> None:
        super().__init__()
        self.net = nn.Sequential(SparseConv3d(inc, outc, 2, 2, transposed=True), SparseBatchNorm(outc), SparseReLU())

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        y = self.net[0](x, target)
        return self.net[2](self.net[1](y))


class ResidualBlock(nn.Module):
    def __init__(self, inc: int, outc: int, ks: int = 3) -> None:
        super().__init__()
        self.net = nn.Sequential(
            SparseConv3d(inc, outc, ks), SparseBatchNorm(outc), SparseReLU(),
            SparseConv3d(outc, outc, ks), SparseBatchNorm(outc),
        )
        self.downsample = nn.Identity() if inc == outc else nn.Sequential(SparseConv3d(inc, outc, 1), SparseBatchNorm(outc))
        self.relu = SparseReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.net(x)
        skip = self.downsample(x)
        return self.relu(y.replace(y.feats + skip.feats))


def spvcnn_channels(level: int, width: float = 1.0) -> list[int]:
    """The original's ``cs = [32, 64, 128, 96, 96] * cr`` with ``cr = width / 2^level``."""
    cr = width / 2 ** level
    return [max(1, int(cr * c)) for c in (32, 64, 128, 96, 96)]


class SPVCNN(nn.Module):
    """Sparse U-Net (two k2/s2 downs, two transposed ups) with a point (per-voxel) branch.

    Input: a stride-1 :class:`SparseTensor` on a level's voxel grid, ``in_channels`` features.
    Output: (N, cs[4]) features at the same sites.
    """

    def __init__(self, in_channels: int, level: int, width: float = 1.0) -> None:
        super().__init__()
        cs = spvcnn_channels(level, width)
        self.out_channels = cs[4]
        self.stem = nn.Sequential(SparseConv3d(in_channels, cs[0], 3), SparseBatchNorm(cs[0]), SparseReLU())
        self.stage1 = nn.Sequential(BasicConvolutionBlock(cs[0], cs[0], 2, 2), ResidualBlock(cs[0], cs[1]), ResidualBlock(cs[1], cs[1]))
        self.stage2 = nn.Sequential(BasicConvolutionBlock(cs[1], cs[1], 2, 2), ResidualBlock(cs[1], cs[2]), ResidualBlock(cs[2], cs[2]))
        self.up1 = nn.ModuleList([
            BasicDeconvolutionBlock(cs[2], cs[3]),
            nn.Sequential(ResidualBlock(cs[3] + cs[1], cs[3]), ResidualBlock(cs[3], cs[3])),
        ])
        self.up2 = nn.ModuleList([
            BasicDeconvolutionBlock(cs[3], cs[4]),
            nn.Sequential(ResidualBlock(cs[4] + cs[0], cs[4]), ResidualBlock(cs[4], cs[4])),
        ])
        self.point_transforms = nn.ModuleList([
            nn.Sequential(nn.Linear(cs[0], cs[2]), nn.BatchNorm1d(cs[2]), nn.ReLU(True)),
            nn.Sequential(nn.Linear(cs[2], cs[4]), nn.BatchNorm1d(cs[4]), nn.ReLU(True)),
        ])

    def _point_transform(self, i: int, feats: torch.Tensor) -> torch.Tensor:
        block = self.point_transforms[i]
        if self.training and feats.shape[0] <= 1:  # BatchNorm1d cannot take batch stats of one row
            lin, bn, relu = block
            return relu(nn.functional.batch_norm(lin(feats), bn.running_mean, bn.running_var, bn.weight, bn.bias, False))
        return block(feats)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        points = x.coords
        x0 = self.stem(x)
        z0 = x0.feats
        x1 = self.stage1(x0)
        x2 = self.stage2(x1)
        z1 = devoxelize(x2, points) + self._point_transform(0, z0)
        y3 = voxelize_mean(z1, points, x2)
        y3 = self.up1[0](y3, x1)
        y3 = self.up1[1](sparse_cat(y3, x1))
        y4 = self.up2[0](y3, x0)
        y4 = self.up2[1](sparse_cat(y4, x0))
        return y4.feats + self._point_transform(1, z1)


class SConv3d(nn.Module):
    """3x3x3 sparse conv plus a per-voxel linear skip (the original's GRU gate conv)."""

    def __init__(self, inc: int, outc: int) -> None:
        super().__init__()
        self.net = SparseConv3d(inc, outc, 3)
        self.point_transforms = nn.Sequential(nn.Linear(inc, outc))

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return self.net(x).feats + self.point_transforms(x.feats)


class ConvGRU(nn.Module):
    """Sparse convolutional GRU: h' = (1 - z) h + z q on the sites of ``h`` and ``x``.

    G+ (fusion) and G- (learned de-integration) are two instances of this class:
    G+ reads the fragment's new feature volume, G- the stale bundle's feature volume,
    and both rewrite the same global hidden state.
    """

    def __init__(self, hidden_dim: int, input_dim: int) -> None:
        super().__init__()
        self.convz = SConv3d(hidden_dim + input_dim, hidden_dim)
        self.convr = SConv3d(hidden_dim + input_dim, hidden_dim)
        self.convq = SConv3d(hidden_dim + input_dim, hidden_dim)

    def forward(self, h: SparseTensor, x: torch.Tensor) -> torch.Tensor:
        """h: hidden state (N, Ch) on its sites; x: (N, Cx) input on the same sites -> (N, Ch)."""
        hx = h.replace(torch.cat([h.feats, x], 1))
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(h.replace(torch.cat([r * h.feats, x], 1))))
        return (1 - z) * h.feats + z * q
