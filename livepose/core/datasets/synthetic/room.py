"""Procedural indoor rooms: walls, floor, ceiling and furniture-like objects.

World frame: metres, z up, floor at z = 0, the room spans [0, width] x [0, depth].
Every triangle carries a material (texture) id; the free space in the middle of the
room is kept clear for the camera path (see :mod:`.trajectory`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# materials: 0 floor, 1 ceiling, 2 walls, 3.. furniture (cycled)
FLOOR, CEILING, WALL = 0, 1, 2
N_FURNITURE_MATERIALS = 9
N_MATERIALS = 3 + N_FURNITURE_MATERIALS

#: how far from the walls furniture may reach (the camera path stays inside)
MAX_FURNITURE_DEPTH = 0.6


@dataclass
class MeshBuilder:
    """Accumulates triangles (outward-facing winding) and one material id per triangle."""

    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    materials: list = field(default_factory=list)
    n_vertices: int = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: int) -> None:
        self.vertices.append(np.asarray(vertices, dtype=np.float64))
        self.faces.append(np.asarray(faces, dtype=np.int64) + self.n_vertices)
        self.materials.append(np.full(len(faces), material, dtype=np.int32))
        self.n_vertices += len(vertices)

    def box(self, lo, hi, material: int, inward: bool = False) -> None:
        """Axis-aligned box from corner ``lo`` to ``hi``; ``inward`` flips normals (the room)."""
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        v = np.array(
            [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
        )
        f = np.array(
            [[0, 2, 1], [0, 3, 2],  # bottom (-z)
             [4, 5, 6], [4, 6, 7],  # top (+z)
             [0, 1, 5], [0, 5, 4],  # -y
             [2, 3, 7], [2, 7, 6],  # +y
             [1, 2, 6], [1, 6, 5],  # +x
             [3, 0, 4], [3, 4, 7]]  # -x
        )
        if inward:
            f = f[:, ::-1]
        self.add(v, f, material)

    def cylinder(self, center_xy, radius: float, z0: float, z1: float, material: int, segments: int = 24) -> None:
        a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)], axis=1)
        bottom = np.column_stack([ring, np.full(segments, z0)])
        top = np.column_stack([ring, np.full(segments, z1)])
        v = np.vstack([bottom, top, [[center_xy[0], center_xy[1], z0], [center_xy[0], center_xy[1], z1]]])
        faces = []
        cb, ct = 2 * segments, 2 * segments + 1
        for i in range(segments):
            j = (i + 1) % segments
            faces += [[i, j, segments + j], [i, segments + j, segments + i], [cb, j, i], [ct, segments + i, segments + j]]
        self.add(v, np.array(faces), material)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.vstack(self.vertices), np.vstack(self.faces), np.concatenate(self.materials)


@dataclass
class Room:
    """A generated room: triangle soup with material ids, plus the layout numbers."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    materials: np.ndarray  # (F,) int32
    size: np.ndarray  # (3,) width (x), depth (y), height (z)
    center_radius: float  # radius of the central object (the path stays outside it)


def _place_along_wall(b: MeshBuilder, rng: np.random.Generator, W: float, D: float, Hc: float, wall: int) -> None:
    """Fill one wall with a row of furniture, leaving gaps, never deeper than MAX_FURNITURE_DEPTH."""
    length = W if wall in (0, 1) else D
    pos = rng.uniform(0.1, 0.4)
    while pos < length - 0.5:
        kind = rng.choice(["cabinet", "table", "shelf", "cylinder", "gap"], p=[0.25, 0.25, 0.25, 0.15, 0.10])
        width = float(rng.uniform(0.6, 1.3))
        if pos + width > length - 0.1:
            width = length - 0.1 - pos
            if width < 0.35:
                break
        depth = float(rng.uniform(0.3, MAX_FURNITURE_DEPTH))
        mat = int(3 + rng.integers(N_FURNITURE_MATERIALS))
        items: list[tuple[str, tuple, tuple]] = []
        if kind == "cabinet":
            h = float(rng.uniform(0.5, 1.9))
            items.append(("box", (pos, 0.0, 0.0), (pos + width, depth, h)))
            # a drawer front / door panel: relief detail on the front face
            items.append(("box", (pos + 0.05, depth, h * 0.15), (pos + width - 0.05, depth + 0.02, h * 0.85)))
            if h < 1.0:  # something standing on it
                w2 = float(rng.uniform(0.15, 0.35))
                items.append(("box", (pos + 0.1, 0.05, h), (pos + 0.1 + w2, 0.05 + w2, h + rng.uniform(0.1, 0.4))))
        elif kind == "table":
            h = float(rng.uniform(0.70, 0.78))
            t = 0.04
            items.append(("box", (pos, 0.0, h - t), (pos + width, depth, h)))
            for lx in (pos + 0.03, pos + width - 0.08):
                for ly in (0.03, depth - 0.08):
                    items.append(("box", (lx, ly, 0.0), (lx + 0.05, ly + 0.05, h - t)))
            w2 = float(rng.uniform(0.15, 0.3))
            items.append(("box", (pos + width * 0.5, 0.1, h), (pos + width * 0.5 + w2, 0.1 + w2 * 0.7, h + rng.uniform(0.05, 0.3))))
        elif kind == "shelf":
            h = float(rng.uniform(1.2, min(2.1, Hc - 0.2)))
            depth = min(depth, 0.4)
            s = 0.03
            items.append(("box", (pos, 0.0, 0.0), (pos + s, depth, h)))
            items.append(("box", (pos + width - s, 0.0, 0.0), (pos + width, depth, h)))
            items.append(("box", (pos, 0.0, 0.0), (pos + width, 0.015, h)))  # back panel
            n_boards = int(rng.integers(3, 6))
            for k in range(n_boards + 1):
                z = k * (h - s) / n_boards
                items.append(("box", (pos + s, 0.0, z), (pos + width - s, depth, z + s)))
                if k < n_boards:  # books / boxes on the board
                    x = pos + s + 0.02
                    while x < pos + width - s - 0.1:
                        bw = float(rng.uniform(0.03, 0.12))
                        bh = float(rng.uniform(0.5, 0.9)) * (h - s) / n_boards
                        if rng.random() < 0.7:
                            items.append(("box", (x, 0.03, z + s), (x + bw, depth * rng.uniform(0.6, 0.95), z + s + bh)))
                        x += bw + float(rng.uniform(0.0, 0.08))
        elif kind == "cylinder":
            r = float(min(rng.uniform(0.12, 0.28), depth / 2, width / 2))
            h = float(rng.uniform(0.35, 1.1))
            items.append(("cyl", (pos + width / 2, depth / 2, r), (0.0, h)))
        for it in items:
            m = mat if it is not items[-1] or kind in ("cylinder",) else int(3 + (mat + 4) % N_FURNITURE_MATERIALS)
            if it[0] == "box":
                lo, hi = _to_world(wall, W, D, it[1], it[2])
                b.box(lo, hi, m)
            else:
                (cx, cy, r), (z0, z1) = it[1], it[2]
                p = _to_world_point(wall, W, D, cx, cy)
                b.cylinder(p, r, z0, z1, m)
        pos += width + float(rng.uniform(0.05, 0.5))


def _to_world_point(wall: int, W: float, D: float, along: float, out: float) -> tuple[float, float]:
    """(along the wall, distance from the wall) -> world (x, y)."""
    if wall == 0:  # y = 0 wall
        return along, out
    if wall == 1:  # y = D wall
        return W - along, D - out
    if wall == 2:  # x = 0 wall
        return out, D - along
    return W - out, along  # x = W wall


def _to_world(wall: int, W: float, D: float, lo, hi):
    a = _to_world_point(wall, W, D, lo[0], lo[1])
    c = _to_world_point(wall, W, D, hi[0], hi[1])
    x0, x1 = sorted((a[0], c[0]))
    y0, y1 = sorted((a[1], c[1]))
    return (x0, y0, lo[2]), (x1, y1, hi[2])


def make_room(scene: int, seed: int = 0) -> Room:
    """Room number ``scene`` (deterministic for ``seed``)."""
    rng = np.random.default_rng([int(seed), int(scene), 7])
    W = float(rng.uniform(4.8, 6.0))
    D = float(rng.uniform(5.2, 6.4))
    Hc = float(rng.uniform(2.5, 2.9))
    b = MeshBuilder()
    # the shell, split into floor / ceiling / walls so each gets its own material
    b.add(np.array([[0, 0, 0], [W, 0, 0], [W, D, 0], [0, D, 0]]), np.array([[0, 1, 2], [0, 2, 3]]), FLOOR)
    b.add(np.array([[0, 0, Hc], [W, 0, Hc], [W, D, Hc], [0, D, Hc]]), np.array([[0, 2, 1], [0, 3, 2]]), CEILING)
    walls = [
        (np.array([[0, 0, 0], [W, 0, 0], [W, 0, Hc], [0, 0, Hc]]), np.array([[0, 1, 2], [0, 2, 3]])),  # y = 0, normal +y
        (np.array([[0, D, 0], [W, D, 0], [W, D, Hc], [0, D, Hc]]), np.array([[0, 2, 1], [0, 3, 2]])),  # y = D, normal -y
        (np.array([[0, 0, 0], [0, D, 0], [0, D, Hc], [0, 0, Hc]]), np.array([[0, 2, 1], [0, 3, 2]])),  # x = 0, normal +x
        (np.array([[W, 0, 0], [W, D, 0], [W, D, Hc], [W, 0, Hc]]), np.array([[0, 1, 2], [0, 2, 3]])),  # x = W, normal -x
    ]
    for v, f in walls:
        b.add(v, f, WALL)
    # relief on the walls: a door frame and picture frames
    door_wall = int(rng.integers(4))
    for wall in range(4):
        length = W if wall in (0, 1) else D
        if wall == door_wall:
            a0 = float(rng.uniform(0.3, length - 1.3))
            lo, hi = _to_world(wall, W, D, (a0, 0.0, 0.0), (a0 + 0.9, 0.04, 2.05))
            b.box(lo, hi, int(3 + rng.integers(N_FURNITURE_MATERIALS)))
        for _ in range(int(rng.integers(1, 3))):
            w = float(rng.uniform(0.4, 0.9))
            a0 = float(rng.uniform(0.2, length - w - 0.2))
            z0 = float(rng.uniform(1.3, 1.7))
            lo, hi = _to_world(wall, W, D, (a0, 0.0, z0), (a0 + w, 0.03, z0 + w * rng.uniform(0.5, 0.9)))
            b.box(lo, hi, int(3 + rng.integers(N_FURNITURE_MATERIALS)))
    for wall in range(4):
        _place_along_wall(b, rng, W, D, Hc, wall)
    # a low round table in the middle with a few things on it (seen when looking inward)
    cr = float(rng.uniform(0.25, 0.35))
    cx, cy = W / 2, D / 2
    b.cylinder((cx, cy), 0.05, 0.0, 0.45, int(3 + rng.integers(N_FURNITURE_MATERIALS)), segments=12)
    b.cylinder((cx, cy), cr, 0.45, 0.48, int(3 + rng.integers(N_FURNITURE_MATERIALS)), segments=32)
    for _ in range(3):
        a = rng.uniform(0, 2 * np.pi)
        rr = rng.uniform(0.0, cr - 0.12)
        s = float(rng.uniform(0.06, 0.12))
        px, py = cx + rr * np.cos(a), cy + rr * np.sin(a)
        b.box((px - s, py - s, 0.48), (px + s, py + s, 0.48 + rng.uniform(0.05, 0.3)), int(3 + rng.integers(N_FURNITURE_MATERIALS)))
    v, f, m = b.build()
    # the shell (first 12 triangles) faces into the room
    tri = v[f[:12]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, np.array([W / 2, D / 2, Hc / 2]) - tri.mean(axis=1)) > 0
    f[:12][~inward] = f[:12][~inward][:, ::-1]
    return Room(vertices=v, faces=f, materials=m, size=np.array([W, D, Hc]), center_radius=cr)
