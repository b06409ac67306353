"""Smooth camera paths through a room, like a hand-held sequence (7-Scenes style).

Why this shape: localisation needs overlapping views and revisits. The camera centre runs a little
more than one loop (``loops = 1.15``) of a closed, smooth sum-of-sines curve around the room centre,
so the last frames revisit where the first ones were, looking the same way give or take a few
degrees and a few decimetres of height (small non-periodic terms). The camera looks roughly across the
room (towards its centre, plus a smooth yaw offset of up to ~±50 degrees and a downward pitch), so
consecutive frames overlap a lot and walls, floor and objects all appear.

Constraints: camera centres stay >= :data:`WALL_MARGIN` from the walls, at heights within
``[1.0, 1.8]`` m, and >= :data:`OBJECT_CLEARANCE` from every object box.

Poses are camera-to-world 4x4 float64, OpenCV camera axes (x right, y down, z forward), world z up.
"""
from __future__ import annotations

import numpy as np

from .layout import Layout

WALL_MARGIN = 0.5        # metres
OBJECT_CLEARANCE = 0.35  # metres
HEIGHT_RANGE = (1.0, 1.8)


def look_pose(centre: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose at ``centre`` looking along ``yaw`` (about world z, from +x towards +y)
    and ``pitch`` (up positive), rolled by ``roll`` about the optical axis; radians."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(fwd, x)  # points downwards in the world: OpenCV y is "down"
    cr, sr = np.cos(roll), np.sin(roll)
    x, y = cr * x + sr * y, -sr * x + cr * y
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, fwd, centre
    return pose


def _clearance(layout: Layout, pts: np.ndarray) -> np.ndarray:
    if not layout.objects:
        return np.full(len(pts), np.inf)
    return np.min([box.distance(pts) for box in layout.objects], axis=0)


def _centres(layout: Layout, rng: np.random.Generator, shrink: float) -> tuple:
    """A random closed curve: functions ``curve(s) -> (N, 2)`` xy and ``height(s) -> (N,)`` of the
    phase ``s`` (radians, period 2 pi for xy), and the loop centre; amplitudes scaled by ``shrink``."""
    size = layout.size
    c0 = size[:2] / 2 + rng.uniform(-0.1, 0.1, 2) * size[:2]
    room_half = size[:2] / 2 - WALL_MARGIN
    amp = room_half * rng.uniform(0.45, 0.8, 2) * shrink
    phase, turn = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
    harm = [(k, rng.uniform(0, 0.12, 2) * amp, rng.uniform(0, 2 * np.pi, 2)) for k in (2, 3)]

    def curve(ss):
        xy = np.stack([amp[0] * np.cos(ss + phase), turn * amp[1] * np.sin(ss + phase)], -1) + c0
        for k, a, ph in harm:
            xy += np.stack([a[0] * np.cos(k * ss + ph[0]), a[1] * np.sin(k * ss + ph[1])], -1)
        return np.clip(xy, WALL_MARGIN, size[:2] - WALL_MARGIN)

    zmid = rng.uniform(1.25, 1.55)
    zamp, zph, zfreq = rng.uniform(0.05, 0.22), rng.uniform(0, 2 * np.pi), rng.uniform(1.3, 2.7)

    def height(ss):
        return np.clip(zmid + zamp * np.sin(zfreq * ss + zph), *HEIGHT_RANGE)

    return curve, height, c0


def sample_trajectory(layout: Layout, n_frames: int, rng: np.random.Generator,
                      loops: float = 1.15) -> list[np.ndarray]:
    """``n_frames`` camera-to-world poses along a smooth path (see module doc)."""
    s = np.linspace(0.0, 2 * np.pi * loops, max(n_frames, 1))
    dense = np.linspace(0.0, 2 * np.pi * loops, 600)
    best = None
    for attempt in range(40):
        curve, height, c0 = _centres(layout, rng, shrink=1.0 - 0.012 * attempt)
        pts = np.column_stack([curve(dense), height(dense)])
        clear = _clearance(layout, pts).min()
        if best is None or clear > best[0]:
            best = (clear, curve, height, c0)
        if clear >= OBJECT_CLEARANCE:
            break
    _, curve, height, c0 = best
    xy, z = curve(s), height(s)
    centres = np.column_stack([xy, z])
    if best[0] < OBJECT_CLEARANCE:  # crowded room: lift colliding centres as far as allowed
        for i in range(len(centres)):
            for zz in np.linspace(centres[i, 2], HEIGHT_RANGE[1], 9):
                centres[i, 2] = zz
                if _clearance(layout, centres[i:i + 1])[0] >= OBJECT_CLEARANCE:
                    break
    # view direction: towards the room centre plus smooth offsets. The big yaw/pitch terms have
    # integer frequencies (periodic over one loop) so that revisits look at the same places;
    # a small non-periodic term (and the height) makes them differ slightly, as a real revisit.
    def offsets(amp_range):
        k1, k2 = rng.integers(1, 3), rng.integers(2, 5)
        a1, a2 = rng.uniform(*amp_range), rng.uniform(*amp_range) * 0.4
        p1, p2, p3 = rng.uniform(0, 2 * np.pi, 3)
        drift = 0.15 * amp_range[1] * np.sin(rng.uniform(0.3, 0.7) * s + p3)
        return a1 * np.sin(k1 * s + p1) + a2 * np.sin(k2 * s + p2) + drift

    to_c = c0 - xy
    base_yaw = np.unwrap(np.arctan2(to_c[:, 1], to_c[:, 0]))
    yaw = base_yaw + offsets((0.35, 0.8))
    pitch = -rng.uniform(0.12, 0.35) + offsets((0.08, 0.2))
    roll = offsets((0.02, 0.06))
    return [look_pose(centres[i], yaw[i], pitch[i], roll[i]) for i in range(len(s))]
