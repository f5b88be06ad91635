"""A smooth handheld camera path through a room, with a revisit (loop).

The camera walks a wobbly closed curve around the middle of the room a little more than
once (``loops`` > 1), so the start of the sequence is seen again at the end, looking
mostly outward at walls and furniture with slow sweeps, gentle pitch and roll changes
and a small hand tremor. Poses are 4x4 camera-to-world, metres, OpenCV camera axes.
"""

from __future__ import annotations

import numpy as np

from livepose.core.datasets.synthetic.room import MAX_FURNITURE_DEPTH, Room


def look_rotation(forward: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 3, 3) camera-to-world rotations (OpenCV: x right, y down, z forward) for a z-up world."""
    f = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r2 = c * right + s * down
    d2 = -s * right + c * down
    return np.stack([r2, d2, f], axis=2)


def _smooth_wave(rng: np.random.Generator, t: np.ndarray, freqs_hz, amp: float) -> np.ndarray:
    out = np.zeros_like(t)
    for fz in freqs_hz:
        out += np.sin(2 * np.pi * fz * t + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.5, 1.0)
    return amp * out / len(freqs_hz)


def handheld_trajectory(room: Room, n_frames: int, fps: float, loops: float, seed: int) -> np.ndarray:
    """(n_frames, 4, 4) camera-to-world poses at ``fps`` through ``room``."""
    rng = np.random.default_rng([int(seed), 11])
    W, D, _ = room.size
    center = np.array([W / 2, D / 2])
    t = np.arange(n_frames) / fps
    # free ring between the central table and the furniture along the walls
    r_out = min(W, D) / 2 - MAX_FURNITURE_DEPTH - 0.45
    r_in = room.center_radius + 0.45
    r_mid = 0.5 * (r_in + r_out)
    r_amp = 0.35 * (r_out - r_in)
    # walking: the angle advances with a speed that varies (pauses, hurries)
    u = np.linspace(0.0, 1.0, n_frames)
    speed = 1.0 + 0.35 * np.sin(2 * np.pi * (1.7 * u + rng.uniform())) + 0.15 * np.sin(2 * np.pi * (4.3 * u + rng.uniform()))
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]))])
    theta = theta / theta[-1] * (2 * np.pi * loops) + rng.uniform(0, 2 * np.pi)
    ph = rng.uniform(0, 2 * np.pi, 3)
    wobble = np.sin(2 * theta + ph[0]) * 0.6 + np.sin(3 * theta + ph[1]) * 0.4
    # the second time round the path is slightly wider: a revisit, not an exact replay
    lap = (theta - theta[0]) / (2 * np.pi)
    radius = r_mid + r_amp * wobble + 0.04 * lap
    aspect = np.array([W, D]) / min(W, D)
    xy = center + np.stack([np.cos(theta), np.sin(theta)], axis=1) * radius[:, None] * aspect
    z = 1.45 + 0.06 * np.sin(theta * 1.5 + ph[2]) + _smooth_wave(rng, t, (1.6, 1.9), 0.012)  # step bob
    # look outward (at walls / furniture), sweeping towards the walking direction and back
    outward = np.arctan2(xy[:, 1] - center[1], xy[:, 0] - center[0])
    sweep = np.deg2rad(55.0) * np.sin(1.0 * theta + rng.uniform(0, 2 * np.pi))
    yaw = outward + sweep + _smooth_wave(rng, t, (0.9, 2.3), np.deg2rad(1.2))
    pitch = np.deg2rad(-14.0) + np.deg2rad(8.0) * np.sin(0.8 * theta + rng.uniform(0, 6)) + _smooth_wave(rng, t, (1.1, 2.7), np.deg2rad(0.8))
    roll = np.deg2rad(2.5) * np.sin(0.6 * theta + rng.uniform(0, 6)) + _smooth_wave(rng, t, (1.3, 3.1), np.deg2rad(0.6))
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    tremor = np.stack([_smooth_wave(rng, t, (2.1, 3.7, 5.3), 0.003) for _ in range(3)], axis=1)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = look_rotation(forward, roll)
    poses[:, :3, 3] = np.column_stack([xy, z]) + tremor
    return poses
