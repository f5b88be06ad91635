"""Procedural, seamlessly tiling colour textures with fine detail.

Photometric multi-view stereo needs texture at the scale of a few pixels, so every
material mixes a coarse pattern (tiles, planks, wallpaper motifs, plaid) with fractal
value noise down to single texels. Textures are square, periodic, float32 RGB in [0, 1].
"""

from __future__ import annotations

import numpy as np

from livepose.core.datasets.synthetic.room import CEILING, FLOOR, N_MATERIALS, WALL

TEXTURE_SIZE = 512
#: metres per texel (the texture repeats every TEXTURE_SIZE * TEXEL_M metres)
TEXEL_M = 0.008


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(size, size) periodic value noise in [0, 1] with ``cells`` lattice cells per side."""
    lattice = rng.random((cells, cells))
    x = np.arange(size) * cells / size
    i0 = np.floor(x).astype(np.int64)
    fr = x - i0
    fr = fr * fr * (3 - 2 * fr)  # smoothstep, no visible lattice creases
    i1 = (i0 + 1) % cells
    rows = lattice[:, i0] * (1 - fr) + lattice[:, i1] * fr  # (cells, size)
    return rows[i0, :] * (1 - fr)[:, None] + rows[i1, :] * fr[:, None]


def fractal_noise(rng: np.random.Generator, size: int, octaves=(4, 8, 16, 32, 64, 128, 256)) -> np.ndarray:
    """Sum of value-noise octaves (amplitude halves per octave), normalised to [0, 1]."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for cells in octaves:
        out += amp * value_noise(rng, size, cells)
        total += amp
        amp *= 0.6
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-9)


def _palette(rng: np.random.Generator, light: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Two related colours (an HSV-ish pick): the pattern mixes between them."""
    base = rng.uniform(0.55, 0.9, 3) if light else rng.uniform(0.15, 0.85, 3)
    other = np.clip(base * rng.uniform(0.45, 0.8) + rng.uniform(-0.12, 0.12, 3), 0.03, 1.0)
    return base, other


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, None, :] * (1 - t[..., None]) + b[None, None, :] * t[..., None]


class NoiseBank:
    """A few periodic noise fields; textures take shifted / transposed copies of them.

    Generating fresh fractal noise per material costs ~0.1 s each; a shifted periodic
    field is just as random-looking for a texture and costs nothing.
    """

    def __init__(self, rng: np.random.Generator, size: int = TEXTURE_SIZE, n: int = 3):
        self.rng = rng
        self.grain = [fractal_noise(rng, size, (64, 128, 256, size)) for _ in range(n)]
        self.cloud = [fractal_noise(rng, size, (4, 8, 16, 32, 64, 128)) for _ in range(n)]

    def _pick(self, fields: list) -> np.ndarray:
        f = fields[int(self.rng.integers(len(fields)))]
        f = np.roll(f, (int(self.rng.integers(f.shape[0])), int(self.rng.integers(f.shape[1]))), axis=(0, 1))
        return f.T if self.rng.random() < 0.5 else f

    def grain_field(self) -> np.ndarray:
        return self._pick(self.grain)

    def cloud_field(self) -> np.ndarray:
        return self._pick(self.cloud)


def make_texture(rng: np.random.Generator, kind: str, size: int = TEXTURE_SIZE, bank: "NoiseBank | None" = None) -> np.ndarray:
    """One (size, size, 3) float32 texture of ``kind``: tiles, planks, wallpaper, plaid, stone, plaster."""
    bank = bank or NoiseBank(rng, size, n=1)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    grain = bank.grain_field()  # per-texel detail
    cloud = bank.cloud_field()
    a, b = _palette(rng, light=kind in ("plaster", "wallpaper"))
    if kind == "tiles":
        n = int(rng.choice([4, 8]))
        period = size // n
        gx, gy = (xx % period), (yy % period)
        grout = ((gx < 3) | (gy < 3)).astype(np.float64)
        tile_id = (xx // period) + n * (yy // period)
        shade = (np.sin(tile_id * 12.9898) * 43758.5453) % 1.0
        t = 0.25 * shade + 0.45 * cloud + 0.3 * grain
        img = _mix(a, b, t)
        img = img * (1 - 0.6 * grout[..., None])
    elif kind == "planks":
        n = int(rng.choice([8, 16]))
        period = size // n
        plank = yy // period
        offset = ((np.sin(plank * 78.233) * 43758.5453) % 1.0) * size
        wob = 6 * np.sin((xx + offset) * 2 * np.pi * 3 / size + plank)
        rings = 0.5 + 0.5 * np.sin((yy % period + wob) * 2 * np.pi / (period / 3.0) + 8 * cloud)
        seam = ((yy % period) < 2) | (((xx + offset) % (size / 2)) < 2)
        t = 0.45 * rings + 0.3 * grain + 0.25 * ((np.sin(plank * 3.7) * 43758.5) % 1.0)
        img = _mix(a, b, t) * (1 - 0.55 * seam[..., None])
    elif kind == "wallpaper":
        n = int(rng.choice([8, 16]))
        period = size / n
        cx, cy = (xx % period) / period - 0.5, (yy % period) / period - 0.5
        motif = (np.abs(cx) + np.abs(cy) < 0.3).astype(np.float64)  # diamonds
        dots = ((cx * cx + cy * cy) < 0.01).astype(np.float64)
        stripes = 0.5 + 0.5 * np.sin(xx * 2 * np.pi / (period / 4))
        t = 0.35 * motif + 0.15 * stripes + 0.25 * grain + 0.25 * cloud
        img = _mix(a, b, np.clip(t - 0.3 * dots, 0, 1))
    elif kind == "plaid":
        n = int(rng.choice([8, 16, 32]))
        period = size / n
        bx = (xx % period) < period * 0.35
        by = (yy % period) < period * 0.35
        c = rng.uniform(0.1, 0.9, 3)
        img = _mix(a, b, 0.5 * grain + 0.3 * cloud)
        img = np.where((bx ^ by)[..., None], 0.6 * img + 0.4 * c[None, None, :], img)
        img = np.where((bx & by)[..., None], 0.5 * img, img)
    elif kind == "stone":
        t = np.clip(1.6 * (cloud - 0.5) + 0.5, 0, 1) * 0.6 + 0.4 * grain
        veins = np.abs(np.sin(cloud * 40.0)) < 0.08
        img = _mix(a, b, t) * (1 - 0.4 * veins[..., None])
    else:  # plaster: light, but with enough fine texture for matching
        t = 0.5 * cloud + 0.5 * grain
        img = _mix(a, b, 0.35 * t)
        speck = bank.grain_field() > 0.72
        img = img * (1 - 0.25 * speck[..., None])
    # a per-texel hue jitter, so neighbouring texels are never identical
    img = img * (0.9 + 0.2 * grain[..., None]) + 0.04 * (rng.random((size, size, 3)) - 0.5)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


FURNITURE_KINDS = ("planks", "plaid", "stone", "tiles", "wallpaper", "planks", "stone", "plaid", "tiles")


def make_textures(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(N_MATERIALS, size, size, 3) float32: floor, ceiling, walls, then furniture materials."""
    out = np.empty((N_MATERIALS, size, size, 3), dtype=np.float32)
    bank = NoiseBank(rng, size)
    kinds = {FLOOR: str(rng.choice(["tiles", "planks", "stone"])), CEILING: "plaster", WALL: str(rng.choice(["wallpaper", "plaster", "plaid"]))}
    for m in range(N_MATERIALS):
        kind = kinds.get(m, FURNITURE_KINDS[(m - 3) % len(FURNITURE_KINDS)])
        out[m] = make_texture(rng, kind, size, bank)
    return out
