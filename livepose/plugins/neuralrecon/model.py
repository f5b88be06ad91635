"""NeuralRecon with a persistent sparse hidden state, G+ fusion and learned G- de-integration.

One call of :meth:`NeuralRecon.process_fragment` handles one bundle (fragment):

1. 2D features (MNASNet + FPN) of the bundle's views;
2. the fragment bounding volume (FBV) placed from the bundle's poses;
3. three levels, coarse to fine (voxel 4x, 2x, 1x ``voxel_size``): back-project the mean
   view feature (+ normalised depth), concatenate the previous level's output, run that
   level's SPVCNN, then a GRU over the union of the global hidden state inside the FBV
   and the new sites; the GRU's output replaces the global state inside the FBV and
   feeds the TSDF and occupancy heads; voxels with occupancy logit > threshold are
   refined at the next level;
4. the finest level's TSDF replaces the global TSDF map inside the FBV. When no voxel
   survives a level's occupancy test, the original returns before fusing, so the global
   TSDF stays as it was (``empty_fragment="keep"``, our default for G+); ``"clear"``
   substitutes the empty result (the FBV's surface is wiped). A G- pass always clears:
   an empty result is what removing the bundle's surface should leave.

``mode="integrate"`` uses G+ (``gru_fusion.fusion_nets``); ``mode="deintegrate"`` runs the
same pipeline on the *stale* bundle (its old poses) with G- (``gru_fusion.defusion_nets``),
which learns to output the hidden state without that bundle. Both rewrite one shared
scene state (:class:`SceneState`); there is no second scene volume.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Hashable, Mapping, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from livepose.core.errors import ConfigError
from livepose.core.nn.sparse import CoordIndex, SparseTensor, decode, encode, unique_coords
from livepose.plugins.neuralrecon.backbone import MnasMulti, normalise_image
from livepose.plugins.neuralrecon.config import EMPTY_FRAGMENT  # what a pass with nothing left does to the TSDF map
from livepose.plugins.neuralrecon.geometry import back_project, place_fragment_volume
from livepose.plugins.neuralrecon.sparse_net import SPVCNN, ConvGRU

__all__ = ["NeuralReconConfig", "NeuralRecon", "SceneState", "FragmentResult", "level_loss", "log_transform"]

N_LEVELS = 3


@dataclass
class NeuralReconConfig:
    """Network and volume settings (defaults: the original's ScanNet configuration).

    Attributes:
        image_width, image_height: network input size (multiples of 32).
        n_vox: FBV side in finest voxels (multiple of 8).
        voxel_size: finest voxel (metres); levels use 4x, 2x, 1x.
        alpha: MNASNet depth multiplier.
        width: multiplier of the 3D channel widths (1.0 = the original's 96/48/24).
        max_depth: frustum depth for the FBV placement (metres).
        z_placement / floor_z: see :func:`geometry.place_fragment_volume`.
        thresholds: occupancy logit threshold per level.
        train_num_sample: survivors kept per level during training.
        pos_weight: factor of the occupancy BCE's positive weight.
        loss_weights: per-level loss weights.
    """

    image_width: int = 640
    image_height: int = 480
    n_vox: int = 96
    voxel_size: float = 0.04
    alpha: float = 1.0
    width: float = 1.0
    max_depth: float = 3.0
    z_placement: str = "centre"
    floor_z: float = -0.2
    thresholds: tuple = (0.0, 0.0, 0.0)
    train_num_sample: tuple = (4096, 16384, 65536)
    pos_weight: float = 1.5
    loss_weights: tuple = (1.0, 0.8, 0.64)

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> ConfigError:
            return ConfigError(f"method.model.{name}: expected {expected}, got {getattr(self, name)!r}")

        for name in ("image_width", "image_height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 32 or v % 32:
                raise bad(name, "an integer multiple of 32, >= 32")
        if not isinstance(self.n_vox, int) or self.n_vox < 8 or self.n_vox % 8:
            raise bad("n_vox", "an integer multiple of 8, >= 8")
        for name in ("voxel_size", "alpha", "width", "max_depth", "pos_weight"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise bad(name, "a finite number > 0")
        if self.z_placement not in ("centre", "floor"):
            raise bad("z_placement", "'centre' or 'floor'")
        for name in ("thresholds", "train_num_sample", "loss_weights"):
            v = tuple(getattr(self, name))
            if len(v) != N_LEVELS:
                raise bad(name, f"{N_LEVELS} values, one per level")
            object.__setattr__(self, name, v)

    @classmethod
    def from_mapping(cls, cfg: Optional[Mapping[str, Any]]) -> "NeuralReconConfig":
        cfg = dict(cfg or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ConfigError(f"method.model: unknown field(s) {unknown}; known: {sorted(known)}")
        tuples = {"thresholds", "train_num_sample", "loss_weights"}
        return cls(**{k: (tuple(v) if k in tuples else v) for k, v in cfg.items()})

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


@dataclass
class SceneState:
    """The global scene: a sparse hidden state per level and the finest TSDF map.

    Attributes:
        hidden_coords: per level, (M_i, 3) int64 world voxel indices at that level's size.
        hidden_feats: per level, (M_i, C_i) float32 GRU hidden states.
        tsdf_coords: (M, 3) int64 finest world voxel indices (sample point ``ijk * voxel_size``).
        tsdf_values: (M,) float32 TSDF normalised by the truncation, |t| < 1.
        site_counts: per level, (M_i,) int32: how many recorded integrations produced each
            site (site bookkeeping, see :meth:`NeuralRecon.process_fragment`'s ``key``).
        bundle_sites: key -> one entry per recorded integration of that key, each a list
            of per-level (K_i,) int64 packed coordinates (``core.nn.sparse.encode``) of the
            sites that integration produced.
        tracked: True while every integration so far was recorded (had a key); only
            then is a site with count 0 known to come from no integrated bundle.
    """

    hidden_coords: list = field(default_factory=list)
    hidden_feats: list = field(default_factory=list)
    tsdf_coords: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, dtype=torch.long))
    tsdf_values: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    site_counts: list = field(default_factory=list)
    bundle_sites: dict = field(default_factory=dict)
    tracked: bool = True

    def __post_init__(self) -> None:
        self.check_counts()

    def check_counts(self) -> None:
        """Sites set without bookkeeping (old saved states, edited states) make the state untracked."""
        if len(self.site_counts) != len(self.hidden_coords) or any(
                n.shape[0] != c.shape[0] for n, c in zip(self.site_counts, self.hidden_coords)):
            self.tracked = self.tracked and all(c.shape[0] == 0 for c in self.hidden_coords)
            self.site_counts = [torch.zeros(c.shape[0], dtype=torch.int32, device=c.device) for c in self.hidden_coords]

    @classmethod
    def empty(cls, channels: list[int], device: torch.device | str = "cpu") -> "SceneState":
        """No site yet; every tensor on ``device`` (the network's: the state is its input and output)."""
        return cls([torch.zeros(0, 3, dtype=torch.long, device=device) for _ in channels],
                   [torch.zeros(0, c, device=device) for c in channels],
                   torch.zeros(0, 3, dtype=torch.long, device=device), torch.zeros(0, device=device))

    def to(self, device: torch.device | str) -> "SceneState":
        """The same state with every tensor on ``device`` (no copy where it already is)."""
        move = lambda ts: [t.to(device) for t in ts]  # noqa: E731
        return SceneState(move(self.hidden_coords), move(self.hidden_feats), self.tsdf_coords.to(device),
                          self.tsdf_values.to(device), move(self.site_counts),
                          {k: [move(rec) for rec in v] for k, v in self.bundle_sites.items()}, self.tracked)

    def memory_bytes(self) -> int:
        ts = self.hidden_coords + self.hidden_feats + self.site_counts + [self.tsdf_coords, self.tsdf_values]
        ts += [k for entries in self.bundle_sites.values() for record in entries for k in record]
        return int(sum(t.numel() * t.element_size() for t in ts))


@dataclass
class FragmentResult:
    """What one fragment pass produced (for losses and tests)."""

    origin: np.ndarray
    levels: list = field(default_factory=list)  # per level dict(coords, tsdf, occ, loss parts)
    loss: Optional[torch.Tensor] = None
    deleted_sites: list = field(default_factory=list)  # per level, sites a keyed de-integration deleted
    empty: bool = False  # no voxel survived some level's occupancy test


def log_transform(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log(x.abs() + 1)


def level_loss(tsdf: torch.Tensor, occ: torch.Tensor, tsdf_gt: torch.Tensor, pos_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """NeuralRecon's per-level loss: weighted occupancy BCE + L1 on log-transformed TSDF.

    tsdf, occ (logit), tsdf_gt: (N,). Occupancy target is |tsdf_gt| < 1. Unlike the
    original, a level without any occupied target still gets the BCE (weight 1): after a
    de-integration a region can become empty, and the network must learn to clear it.
    """
    occ_gt = tsdf_gt.abs() < 1
    n_all = occ_gt.numel()
    n_pos = int(occ_gt.sum())
    if n_all == 0:
        z = tsdf.sum() * 0
        return z, z
    w = torch.tensor((n_all - n_pos) / n_pos * pos_weight if n_pos else 1.0, device=occ.device)
    occ_loss = F.binary_cross_entropy_with_logits(occ, occ_gt.float(), pos_weight=w)
    if n_pos == 0:
        return occ_loss, tsdf.sum() * 0
    tsdf_loss = (log_transform(tsdf[occ_gt]) - log_transform(tsdf_gt[occ_gt])).abs().mean()
    return occ_loss, tsdf_loss


class _Fusion(nn.Module):
    """Holds G+ (``fusion_nets``, the original's names) and G- (``defusion_nets``, ours)."""

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        self.fusion_nets = nn.ModuleList(ConvGRU(c, c) for c in channels)
        self.defusion_nets = nn.ModuleList(ConvGRU(c, c) for c in channels)


class NeuConNet(nn.Module):
    def __init__(self, cfg: NeuralReconConfig, feature_channels: list[int]) -> None:
        super().__init__()
        self.channels = [max(1, int(96 * cfg.width / 2 ** i)) for i in range(N_LEVELS)]
        # input channels: back-projected (finest-first feature list reversed) + 1 depth,
        # plus the previous level's output feature, tsdf and occupancy
        fc = feature_channels[::-1]  # coarse first: stride 16, 8, 4
        ch_in = [fc[0] + 1] + [fc[i] + 1 + self.channels[i - 1] + 2 for i in range(1, N_LEVELS)]
        self.sp_convs = nn.ModuleList(SPVCNN(ch_in[i], i, cfg.width) for i in range(N_LEVELS))
        for i, net in enumerate(self.sp_convs):
            if net.out_channels != self.channels[i]:
                raise ConfigError(f"method.model.width={cfg.width} gives inconsistent level-{i} channels")
        self.tsdf_preds = nn.ModuleList(nn.Linear(c, 1) for c in self.channels)
        self.occ_preds = nn.ModuleList(nn.Linear(c, 1) for c in self.channels)
        self.gru_fusion = _Fusion(self.channels)


GTFunction = Callable[[int, np.ndarray], np.ndarray]


def _inside_volume(coords: torch.Tensor, origin: torch.Tensor, interval: int, n: int) -> torch.Tensor:
    """(M, 3) level coordinates -> (M,) bool: inside the FBV of ``n`` voxels per side at that
    level, whose corner is ``origin`` (finest voxel units)."""
    rel = coords - torch.div(origin, interval, rounding_mode="floor")
    return ((rel >= 0) & (rel < n)).all(1)


class NeuralRecon(nn.Module):
    """The whole network; the module tree mirrors the original (``backbone2d``, ``neucon_net``)."""

    def __init__(self, cfg: Optional[NeuralReconConfig] = None) -> None:
        super().__init__()
        self.cfg = cfg or NeuralReconConfig()
        self.backbone2d = MnasMulti(self.cfg.alpha)
        self.neucon_net = NeuConNet(self.cfg, self.backbone2d.out_channels)

    @property
    def channels(self) -> list[int]:
        return self.neucon_net.channels

    @property
    def device(self) -> torch.device:
        """Where the network's weights are (``method.device``); a fragment pass computes there."""
        return next(self.parameters()).device

    def new_state(self) -> SceneState:
        return SceneState.empty(self.channels, self.device)

    # ------------------------------------------------------------------ inputs

    def prepare_views(self, images: list[np.ndarray], intrinsics: list[np.ndarray]) -> tuple[torch.Tensor, np.ndarray]:
        """Resize RGB uint8 (H, W, 3) views to the network size; scale intrinsics to match.

        Returns (V, h, w, 3) uint8 tensor (on the CPU: :meth:`process_fragment` moves it) and (V, 3, 3) intrinsics.
        """
        w, h = self.cfg.image_width, self.cfg.image_height
        out, ks = [], []
        for img, k in zip(images, intrinsics):
            img = np.asarray(img)
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"expected an (H, W, 3) RGB image, got shape {img.shape}")
            t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()
            if t.shape[-2:] != (h, w):
                t = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)
            out.append(t[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8))
            s = np.diag([w / img.shape[1], h / img.shape[0], 1.0])
            ks.append(s @ np.asarray(k, dtype=np.float64))
        return torch.stack(out), np.stack(ks)

    def place(self, intrinsics: np.ndarray, poses: np.ndarray) -> np.ndarray:
        c = self.cfg
        return place_fragment_volume(intrinsics, poses, (c.image_height, c.image_width), c.n_vox, c.voxel_size,
                                     c.max_depth, c.z_placement, c.floor_z)

    # ------------------------------------------------------------------ the fragment pass

    def process_fragment(self, state: SceneState, images: torch.Tensor, intrinsics: np.ndarray, poses: np.ndarray,
                         mode: str = "integrate", gt: Optional[GTFunction] = None,
                         key: Optional[Hashable] = None, empty_fragment: str = "keep") -> FragmentResult:
        """Integrate (G+) or de-integrate (G-) one bundle into ``state`` in place.

        Args:
            state: the scene; its hidden states and TSDF map inside the FBV are replaced.
            images: (V, h, w, 3) uint8 at the network size (see :meth:`prepare_views`).
            intrinsics: (V, 3, 3) for that size.
            poses: (V, 4, 4) camera-to-world (metres, OpenCV axes); for ``deintegrate``
                the stale poses the bundle was integrated with.
            mode: ``"integrate"`` or ``"deintegrate"``.
            gt: training only: ``gt(level, world_points (N, 3)) -> tsdf (N,)`` the training
                target after this step (``method.train.target``); the result then carries the loss.
            key: site bookkeeping (e.g. the bundle id). ``integrate`` with a key records the
                sites this pass produced at every level (the dense coarse grid of its FBV,
                then the children of its occupied voxels) and counts them per site. A
                ``deintegrate`` with a recorded key releases that record after G-; a site
                no recorded integration produced any more is then deleted from the
                hidden state and the TSDF map. That part of the removal is exact: a
                site of the global state exists only because some pass produced it, so
                without the stale bundle it would not exist. G- still rewrites every
                site the stale bundle shares with others. No key: no record, and no
                deletion.
            empty_fragment: an ``integrate`` pass in which no voxel survives a level's
                occupancy test leaves the global TSDF map unchanged (``"keep"``, the
                original) or wipes it inside the FBV (``"clear"``). The hidden states of
                the levels that ran are updated either way, as in the original.
        """
        if mode not in ("integrate", "deintegrate"):
            raise ValueError(f"mode must be 'integrate' or 'deintegrate', got {mode!r}")
        if empty_fragment not in EMPTY_FRAGMENT:
            raise ValueError(f"empty_fragment must be one of {EMPTY_FRAGMENT}, got {empty_fragment!r}")
        cfg = self.cfg
        net = self.neucon_net
        grus = net.gru_fusion.fusion_nets if mode == "integrate" else net.gru_fusion.defusion_nets
        poses = np.asarray(poses, dtype=np.float64)
        origin = self.place(intrinsics, poses)
        result = FragmentResult(origin=origin)
        state.check_counts()
        record_new: Optional[list] = None
        if mode == "integrate":
            if key is None:
                state.tracked = False
            else:
                record_new = []
        dev = self.device  # images, cameras and the state meet the network there
        feats2d = self.backbone2d(normalise_image(images.to(dev)))  # finest first
        world_to_cam = torch.from_numpy(np.linalg.inv(poses)[:, :3, :]).float().to(dev)
        k_full = torch.from_numpy(np.asarray(intrinsics)).float().to(dev)
        origin_t = torch.from_numpy(origin).long().to(dev)
        total = None
        prev_local, prev_feat = None, None
        final_coords = torch.zeros(0, 3, dtype=torch.long, device=dev)
        final_tsdf = torch.zeros(0, device=dev)
        for i in range(N_LEVELS):
            interval = 2 ** (N_LEVELS - 1 - i)
            n_i = cfg.n_vox // interval
            level_voxel = cfg.voxel_size * interval
            # sites in finest-unit FBV-local coordinates (multiples of interval)
            if i == 0:
                r = torch.arange(n_i, device=dev) * interval
                local = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
            else:
                d = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], device=dev) * interval
                local = (prev_local[:, None, :] + d[None]).reshape(-1, 3)
                prev_feat = prev_feat.repeat_interleave(8, dim=0)
            fmap = feats2d[N_LEVELS - 1 - i]
            stride = cfg.image_width / fmap.shape[-1]
            k_s = k_full.clone()
            k_s[:, :2] /= stride
            proj = k_s @ world_to_cam
            points = (origin_t + local).float() * cfg.voxel_size
            volume, _count = back_project(points, fmap, proj)
            x_in = volume if i == 0 else torch.cat([volume, prev_feat], 1)
            level_coords = torch.div(origin_t + local, interval, rounding_mode="floor")  # world, level units
            x = net.sp_convs[i](SparseTensor(level_coords, x_in))
            # ---- GRU over the union of the global state inside the FBV and the new sites
            g_c, g_f = state.hidden_coords[i], state.hidden_feats[i]
            inside = _inside_volume(g_c, origin_t, interval, n_i)
            sites, inv = unique_coords(torch.cat([g_c[inside], level_coords]), return_inverse=True)
            n_g = int(inside.sum())
            g_n = state.site_counts[i]
            counts = torch.zeros(sites.shape[0], dtype=torch.int32, device=dev)
            counts[inv[:n_g]] = g_n[inside]
            if record_new is not None:
                counts.index_add_(0, inv[n_g:], torch.ones(level_coords.shape[0], dtype=torch.int32, device=dev))
                record_new.append(encode(level_coords))
            h = x.new_zeros(sites.shape[0], x.shape[1])
            h[inv[:n_g]] = g_f[inside].to(h.dtype)
            xu = x.new_zeros(sites.shape[0], x.shape[1]).index_copy(0, inv[n_g:], x)
            h_new = grus[i](SparseTensor(sites, h), xu)
            state.hidden_coords[i] = torch.cat([g_c[~inside], sites])
            state.hidden_feats[i] = torch.cat([g_f[~inside], h_new.detach().float()])
            state.site_counts[i] = torch.cat([g_n[~inside], counts])
            tsdf = net.tsdf_preds[i](h_new)[:, 0]
            occ = net.occ_preds[i](h_new)[:, 0]
            entry = {"coords": sites, "tsdf": tsdf, "occ": occ, "n_sites": int(sites.shape[0])}
            if gt is not None:
                world = sites.double().cpu().numpy() * level_voxel  # the training target is numpy, on the CPU
                tsdf_gt = torch.from_numpy(np.asarray(gt(i, world), dtype=np.float32)).to(dev)
                occ_l, tsdf_l = level_loss(tsdf, occ, tsdf_gt, cfg.pos_weight)
                entry.update(occ_loss=float(occ_l.detach()), tsdf_loss=float(tsdf_l.detach()), tsdf_gt=tsdf_gt)
                part = cfg.loss_weights[i] * (occ_l + tsdf_l)
                total = part if total is None else total + part
            result.levels.append(entry)
            keep = occ > cfg.thresholds[i]
            if self.training and int(keep.sum()) > cfg.train_num_sample[i]:
                idx = torch.nonzero(keep)[:, 0]
                drop = idx[torch.randperm(idx.numel(), device=dev)[: idx.numel() - cfg.train_num_sample[i]]]
                keep[drop] = False
            if not bool(keep.any()):
                result.empty = True
                break
            if i == N_LEVELS - 1:
                final_coords = sites[keep]
                final_tsdf = tsdf[keep].detach()
            else:
                prev_local = sites[keep] * interval - origin_t
                prev_feat = torch.cat([h_new[keep], tsdf[keep, None], occ[keep, None]], 1)
        if not (result.empty and mode == "integrate" and empty_fragment == "keep"):
            self._substitute_tsdf(state, origin_t, final_coords, final_tsdf)
        if record_new is not None:
            state.bundle_sites.setdefault(key, []).append(record_new)
        elif mode == "deintegrate" and key is not None:
            result.deleted_sites = self._release(state, key, origin_t)
        result.loss = total
        return result

    def _release(self, state: SceneState, key: Hashable, origin: torch.Tensor) -> list[int]:
        """Drop ``key``'s latest record; delete the sites inside its FBV that no recorded
        integration produced (hidden state and TSDF map). Returns the deletions per level."""
        entries = state.bundle_sites.get(key)
        if not entries:
            return []
        record = entries.pop()
        if not entries:
            del state.bundle_sites[key]
        deleted = []
        for i in range(len(state.hidden_coords)):
            counts = state.site_counts[i]
            if i < len(record) and record[i].numel():
                rows = CoordIndex(state.hidden_coords[i]).query(decode(record[i]))
                counts[rows[rows >= 0]] -= 1  # a record holds each site once
            if not state.tracked:
                deleted.append(0)
                continue
            interval = 2 ** (N_LEVELS - 1 - i)
            inside = _inside_volume(state.hidden_coords[i], origin, interval, self.cfg.n_vox // interval)
            gone = inside & (counts <= 0)
            deleted.append(int(gone.sum()))
            if deleted[-1]:
                state.hidden_coords[i] = state.hidden_coords[i][~gone]
                state.hidden_feats[i] = state.hidden_feats[i][~gone]
                state.site_counts[i] = counts[~gone]
        if state.tracked and deleted and deleted[-1]:
            alive = CoordIndex(state.hidden_coords[-1]).query(state.tsdf_coords) >= 0
            state.tsdf_coords, state.tsdf_values = state.tsdf_coords[alive], state.tsdf_values[alive]
        return deleted

    def _substitute_tsdf(self, state: SceneState, origin: torch.Tensor, coords: torch.Tensor, tsdf: torch.Tensor) -> None:
        """Direct substitution of the TSDF map inside the FBV (the original's ``fuse_to_global``)."""
        inside = _inside_volume(state.tsdf_coords, origin, 1, self.cfg.n_vox)
        near = tsdf.abs() < 1
        state.tsdf_coords = torch.cat([state.tsdf_coords[~inside], coords[near]])
        state.tsdf_values = torch.cat([state.tsdf_values[~inside], tsdf[near].float()])


def extract_mesh(state: SceneState, voxel_size: float):
    """Marching cubes (level 0) over the densified TSDF map; unknown voxels are 1. -> trimesh."""
    import trimesh
    from skimage import measure

    if state.tsdf_coords.shape[0] == 0:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    c = state.tsdf_coords.cpu().numpy()  # marching cubes is numpy / scikit-image, on the CPU
    lo = c.min(0) - 1
    dims = c.max(0) - lo + 2
    vol = np.ones(tuple(dims), dtype=np.float32)
    idx = c - lo
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = np.clip(state.tsdf_values.cpu().numpy(), -1, 1)
    if vol.min() >= 0 or vol.max() <= 0:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    verts, faces, _n, _v = measure.marching_cubes(vol, level=0)
    verts = (verts + lo) * voxel_size
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)
