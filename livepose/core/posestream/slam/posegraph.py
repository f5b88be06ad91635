"""A pose graph on SE(3), solved by sparse Gauss-Newton, with prunable loop edges.

Nodes are 4x4 camera-to-world poses X_i. An edge (i, j, Z, info) says the pose of camera
j in camera i's frame is Z (``Z ~ inv(X_i) @ X_j``, i.e. Z maps points of camera j into
camera i), with a 6x6 information matrix ``info`` on the right-perturbation residual
``e = Log(inv(Z) @ inv(X_i) @ X_j)``, ordered (rotation, translation). Loop edges are
*uncertain*: after a least-squares solve, the loop edge whose residual stays largest (it
disagrees with the rest of the graph) is pruned if that residual exceeds ``prune_m``, and
the graph re-solved, until all agree. The first node (or those in ``fixed``) is held fixed: the gauge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["PoseGraph", "Edge", "point_information", "se3_exp", "se3_log"]


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], -1),
        np.stack([v[..., 2], z, -v[..., 0]], -1),
        np.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def _so3_exp(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rodrigues: (..., 3) rotation vectors -> rotations (..., 3, 3) and left Jacobians (..., 3, 3)."""
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    K2 = K @ K
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.5, (1.0 - np.cos(th)) / th ** 2)
    c = np.where(small, 1.0 / 6.0, (th - np.sin(th)) / th ** 3)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * K2, eye + b * K + c * K2


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(..., 6) twists (rotation, translation) -> (..., 4, 4) rigid transforms."""
    xi = np.asarray(xi, dtype=np.float64)
    R, J = _so3_exp(xi[..., :3])
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = np.einsum("...ij,...j->...i", J, xi[..., 3:])
    out[..., 3, 3] = 1.0
    return out


def se3_log(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> (..., 6) twists (rotation, translation)."""
    T = np.asarray(T, dtype=np.float64)
    shape = T.shape[:-2]
    T = T.reshape(-1, 4, 4)
    R = T[:, :3, :3]
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    small = theta < 1e-6
    factor = np.where(small, 0.5 + theta ** 2 / 12.0, theta / (2.0 * np.sin(np.where(small, 1.0, theta))))
    phi = w * factor[:, None]
    for k in np.flatnonzero(theta > np.pi - 1e-3):  # sin(theta) ~ 0: the axis comes from R + I
        B = (R[k] + np.eye(3)) / 2.0
        axis = B[:, int(np.argmax(np.diag(B)))]
        axis = axis / np.linalg.norm(axis)
        if axis @ w[k] < 0:
            axis = -axis
        phi[k] = axis * theta[k]
    _, J = _so3_exp(phi)
    rho = np.linalg.solve(J, T[:, :3, 3][..., None])[..., 0]
    return np.concatenate([phi, rho], -1).reshape(shape + (6,))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _adjoint(T: np.ndarray) -> np.ndarray:
    """(..., 6, 6) adjoint of rigid transforms in the (rotation, translation) twist order."""
    R = T[..., :3, :3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = _skew(T[..., :3, 3]) @ R
    return out


def point_information(points: np.ndarray, sigma: float, max_points: int = 200) -> np.ndarray:
    """6x6 information of a rigid fit from its inlier points in the *source* camera.

    The fit's cost is sum |Z Exp(e) p - q|^2 / sigma^2 over the correspondences; its
    Hessian in e is sum J^T J / sigma^2 with J = [-[p]x, I]. It is scaled to at most
    ``max_points`` points so that a fit with thousands of inliers does not swamp the
    graph (neighbouring points' errors are correlated).
    """
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    J = np.zeros((n, 3, 6))
    J[:, :, :3] = -_skew(p)
    J[:, :, 3:] = np.eye(3)
    H = np.einsum("nki,nkj->ij", J, J)
    scale = min(n, max_points) / max(n, 1) / sigma ** 2
    return H * scale


@dataclass
class Edge:
    """One relative-pose constraint (see the module docstring).

    Attributes:
        i, j: node ids; ``measurement`` ~ inv(X_i) @ X_j.
        measurement: (4, 4) rigid transform from camera j to camera i.
        information: (6, 6) information (rotation, translation order).
        loop: True for an uncertain edge (may be pruned when it disagrees with the graph).
        n_points: number of point correspondences behind it (scales the residual check).
    """

    i: int
    j: int
    measurement: np.ndarray
    information: np.ndarray
    loop: bool = False
    n_points: int = 1
    pruned: bool = False
    tag: str = ""


@dataclass
class SolveReport:
    """What one :meth:`PoseGraph.optimize` did."""

    iterations: int = 0
    pruned: list = field(default_factory=list)
    loops_active: int = 0
    final_cost: float = 0.0


class PoseGraph:
    """Nodes (4x4 poses keyed by int id) and edges; :meth:`optimize` moves the free nodes.

    Args:
        prune_m: after a solve, loop edges whose RMS point displacement exceeds this are
            pruned (worst first, one at a time, re-solving in between).
        sigma_m: the point noise the information matrices were made with.
    """

    def __init__(self, prune_m: float = 0.1, sigma_m: float = 0.02):
        self.poses: dict[int, np.ndarray] = {}
        self.edges: list[Edge] = []
        self.fixed: set[int] = set()
        self.prune_m = float(prune_m)
        self.sigma_m = float(sigma_m)

    def add_node(self, node: int, pose: np.ndarray, fixed: bool = False) -> None:
        self.poses[int(node)] = np.array(pose, dtype=np.float64)
        if fixed:
            self.fixed.add(int(node))

    def add_edge(self, edge: Edge) -> Edge:
        if edge.i not in self.poses or edge.j not in self.poses:
            raise KeyError(f"pose graph: edge ({edge.i}, {edge.j}) between unknown nodes")
        self.edges.append(edge)
        return edge

    def active_loops(self) -> list[Edge]:
        return [e for e in self.edges if e.loop and not e.pruned]

    def edge_rms_m(self, edge: Edge) -> float:
        """RMS point displacement (metres) the current poses leave on ``edge``."""
        X = self.poses
        e = se3_log(invert(edge.measurement) @ invert(X[edge.i]) @ X[edge.j])
        n_eff = max(1.0, float(np.trace(edge.information[3:, 3:])) * self.sigma_m ** 2 / 3.0)
        chi2 = float(e @ edge.information @ e)
        return float(np.sqrt(max(chi2, 0.0) * self.sigma_m ** 2 / n_eff))

    def _solve(self, max_iterations: int, tolerance: float) -> tuple[int, float]:
        """Gauss-Newton (lightly damped) on the free nodes; returns (iterations, final cost)."""
        from scipy.sparse import coo_matrix, identity
        from scipy.sparse.linalg import spsolve

        nodes = sorted(self.poses)
        index = {n: k for k, n in enumerate(nodes)}
        free_mask = np.array([n not in self.fixed for n in nodes])
        n_free = int(free_mask.sum())
        edges = [e for e in self.edges if not e.pruned]
        if not n_free or not edges:
            return 0, 0.0
        col = np.full(len(nodes), -1)
        col[free_mask] = np.arange(n_free)
        X = np.stack([self.poses[n] for n in nodes])
        ii = np.array([index[e.i] for e in edges])
        jj = np.array([index[e.j] for e in edges])
        Z_inv = np.linalg.inv(np.stack([e.measurement for e in edges]))
        info = np.stack([e.information for e in edges])
        ci, cj = col[ii], col[jj]
        # the sparsity pattern is fixed: block (a, b) of H for each edge and pair of its free ends
        pairs = [(0, 0), (0, 1), (1, 0), (1, 1)]
        cc = (ci, cj)
        keep = [(cc[a] >= 0) & (cc[b] >= 0) for a, b in pairs]
        rows = np.concatenate([cc[a][k] for (a, _), k in zip(pairs, keep)])
        cols = np.concatenate([cc[b][k] for (_, b), k in zip(pairs, keep)])
        r_idx = ((6 * rows)[:, None, None] + np.arange(6)[None, :, None] + np.zeros((1, 1, 6), int)).ravel()
        c_idx = ((6 * cols)[:, None, None] + np.zeros((1, 6, 1), int) + np.arange(6)[None, None, :]).ravel()
        cost = 0.0
        it = 0
        for it in range(1, max_iterations + 1):
            Xi, Xj = X[ii], X[jj]
            r = se3_log(Z_inv @ invert(Xi) @ Xj)
            cost = float(np.einsum("ei,eij,ej->", r, info, r))
            J = (-_adjoint(invert(Xj) @ Xi), np.broadcast_to(np.eye(6), (len(edges), 6, 6)))
            W = info
            b = np.zeros((n_free, 6))
            for a in (0, 1):
                g = np.einsum("eki,ekl,el->ei", J[a], W, r)
                ok = cc[a] >= 0
                np.add.at(b, cc[a][ok], g[ok])
            blocks = np.concatenate([np.einsum("eki,ekl,elj->eij", J[a][k], W[k], J[bb][k]) for (a, bb), k in zip(pairs, keep)])
            if not len(blocks):
                break
            # sparse LU (SuperLU, single-threaded): even at a few hundred unknowns a dense solve
            # through a multi-threaded BLAS costs far more CPU on a busy machine
            H = coo_matrix((blocks.ravel(), (r_idx, c_idx)), shape=(6 * n_free,) * 2).tocsc()
            damping = 1e-6 * max(float(H.diagonal().max()), 1.0)
            delta = spsolve(H + damping * identity(6 * n_free, format="csc"), -b.ravel())
            if not np.all(np.isfinite(delta)):
                break
            X[free_mask] = X[free_mask] @ se3_exp(delta.reshape(-1, 6))
            if np.max(np.abs(delta)) < tolerance:
                break
        for k, n in enumerate(nodes):
            if free_mask[k]:
                self.poses[n] = X[k]
        return it, cost

    def optimize(self, max_iterations: int = 10, tolerance: float = 1e-6) -> SolveReport:
        """Least squares (Gauss-Newton) to convergence; then prune the worst disagreeing loop edge and
        re-solve, until every loop edge agrees within ``prune_m``.

        Plain least squares, not a robust kernel: a true loop closure after long drift has a
        large residual at the start, which a kernel would wrongly discount; a wrong loop
        still stands out after the solve (the worst residual), and is pruned.
        """
        report = SolveReport()
        while True:
            its, cost = self._solve(max_iterations, tolerance)
            report.iterations += its
            report.final_cost = cost
            loops = self.active_loops()
            if not loops:
                break
            rms = np.array([self.edge_rms_m(e) for e in loops])
            worst = int(np.argmax(rms))
            if rms[worst] <= self.prune_m:
                break
            loops[worst].pruned = True
            report.pruned.append((loops[worst].i, loops[worst].j, float(rms[worst])))
        report.loops_active = len(self.active_loops())
        return report
