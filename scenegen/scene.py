"""Whole synthetic sequences: a room, a camera path, rendered RGB-D frames, and 7-Scenes export.

Seeds: everything derives from ``seed`` through independent ``np.random.SeedSequence`` streams
(``[seed, 1]`` layout, ``[seed, 2]`` textures, ``[seed, 3]`` trajectory, ``[seed, 4, i]`` frame
``i``'s photometric / depth noise), so the same seed gives bit-identical frames, and frame ``i``
does not depend on how many frames were asked for except through the trajectory spacing.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from .photos import load_photos
from .render import Room, default_intrinsics
from .trajectory import sample_trajectory

MOVABLE = ("item", "crate", "bench")   # what a later visit may find taken away or turned
TURN_CLEARANCE = 0.1                   # metres a turned object keeps from every later camera, else it goes


@dataclass
class SyntheticFrame:
    rgb: np.ndarray        # (H, W, 3) uint8 RGB
    depth_m: np.ndarray    # (H, W) float32 z-depth in metres, 0 = no depth
    pose: np.ndarray       # (4, 4) float64 camera-to-world, OpenCV axes, metres


@dataclass
class SyntheticScene:
    frames: list[SyntheticFrame]
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy; top-left pixel centre is (0, 0)
    seed: int
    room: Room | None = field(default=None, repr=False, compare=False)  # re-render other poses with it
    # frames from ``changed_from`` on were rendered in ``changed_room`` (:func:`rearranged`)
    changed_room: Room | None = field(default=None, repr=False, compare=False)
    changed_from: int | None = None
    changes: list[str] = field(default_factory=list)   # what was changed, e.g. "crate 3 removed"

    def room_of(self, i: int) -> Room | None:
        """The room frame ``i`` was rendered in."""
        if self.changed_room is not None and i >= self.changed_from:
            return self.changed_room
        return self.room


def rearranged(room: Room, n: int, rng: np.random.Generator, keep_clear: np.ndarray) -> tuple[Room, list[str]]:
    """The same room as a later visit finds it: ``n`` of its movable objects (:data:`MOVABLE`, drawn at
    random) each taken away or turned 45-135 degrees where it stands. A turned object that would come
    within :data:`TURN_CLEARANCE` of a camera centre in ``keep_clear`` (k, 3) is taken away instead.
    Every other surface keeps its texture: textures are seeded per box, and no box is added or
    dropped (one taken away is sunk below the floor). Returns the room and what changed."""
    layout = copy.deepcopy(room.layout)
    movable = [i for i, b in enumerate(layout.boxes) if b.name in MOVABLE]
    changes = []
    for i in sorted(rng.permutation(movable)[:n].tolist()):
        box = layout.boxes[i]
        turned = copy.deepcopy(box)
        turned.yaw += float(rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 4, 3 * np.pi / 4))
        if rng.random() < 0.5 and np.min(turned.distance(keep_clear), initial=np.inf) >= TURN_CLEARANCE:
            layout.boxes[i] = turned
            changes.append(f"{box.name} {i} turned")
        else:
            box.centre = box.centre - np.array([0.0, 0.0, 10.0])
            changes.append(f"{box.name} {i} removed")
    return Room(layout, room.seed, room.photos), changes


def generate_scene(seed: int, n_frames: int = 60, width: int = 640, height: int = 480,
                   fov_deg: float = 60.0, kinect_noise: bool = False, photos: bool = False,
                   changes: int = 0, changed_from: int | None = None) -> SyntheticScene:
    """Build the room for ``seed``, walk a smooth path of ``n_frames`` poses and render them.

    ``fov_deg`` is the horizontal field of view (square pixels). Depth is exact z-depth unless
    ``kinect_noise`` is set. Auto-exposure is imitated by a slowly varying gain (±10 %) along the
    sequence plus small per-frame jitter. ``photos`` mixes real photographs into the textures (training
    rooms; needs scikit-image). With ``changes``, the frames from ``changed_from`` on (default: the
    second half) see the room with that many objects taken away or turned (:func:`rearranged`).
    """
    room = Room.build(seed, load_photos() if photos else None)
    intr = default_intrinsics(width, height, fov_deg)
    traj_rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    poses = sample_trajectory(room.layout, n_frames, traj_rng)
    g_amp, g_freq, g_ph = traj_rng.uniform(0.03, 0.1), traj_rng.uniform(0.5, 2.0), traj_rng.uniform(0, 2 * np.pi)
    scene = SyntheticScene(frames=[], intrinsics=intr, seed=seed, room=room)
    if changes:
        scene.changed_from = n_frames // 2 if changed_from is None else changed_from
        later = np.array([p[:3, 3] for p in poses[scene.changed_from:]]).reshape(-1, 3)
        scene.changed_room, scene.changes = rearranged(
            room, changes, np.random.default_rng(np.random.SeedSequence([seed, 6])), later)
    for i, pose in enumerate(poses):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 4, i]))
        gain = float(np.exp(g_amp * np.sin(2 * np.pi * g_freq * i / max(n_frames, 1) + g_ph)))
        rgb, depth = scene.room_of(i).render(pose, intr, width, height, rng=rng, gain=gain,
                                             kinect_noise=kinect_noise)
        scene.frames.append(SyntheticFrame(rgb=rgb, depth_m=depth, pose=pose))
    return scene


def write_7scenes_layout(scene: SyntheticScene, folder) -> None:
    """Write ``scene`` as a 7-Scenes-style sequence folder (created if missing):

    * ``frame-000000.color.png``: 8-bit RGB (lossless PNG),
    * ``frame-000000.depth.png``: uint16 depth in millimetres, 0 = invalid,
    * ``frame-000000.pose.txt``: 4x4 camera-to-world, metres, space-separated rows,
    * ``camera-intrinsics.txt``: the 3x3 K matrix (pixel-centre convention, cx = (W - 1) / 2).
    """
    os.makedirs(folder, exist_ok=True)
    fx, fy, cx, cy = scene.intrinsics
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    np.savetxt(os.path.join(folder, "camera-intrinsics.txt"), k, fmt="%.10g", delimiter=" ")
    for i, fr in enumerate(scene.frames):
        stem = os.path.join(folder, f"frame-{i:06d}")
        if not cv2.imwrite(stem + ".color.png", cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {stem}.color.png")
        mm = np.where(fr.depth_m > 0, np.round(fr.depth_m.astype(np.float64) * 1000.0), 0)
        cv2.imwrite(stem + ".depth.png", np.clip(mm, 0, 65535).astype(np.uint16))
        np.savetxt(stem + ".pose.txt", fr.pose, fmt="%.10f", delimiter=" ")
