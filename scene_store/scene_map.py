"""A scene at a glance, for the viewer and any other client: its cameras and a subsampled point cloud of
the map, bounded in size whatever the scene holds (``GET /v1/scenes/{id}/map``).

The points are the finest-level scene coordinates the store already keeps per frame (one 3D point per
8x8 cell of the 640x480 image, averaged from the registered depth), so nothing is recomputed. Subsampling
is deterministic: evenly spaced frames (at most ``max_points // 100``, so a 10 000-frame scene does not
open 10 000 files), then evenly spaced valid cells of each.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POINTS_PER_FRAME_MIN = 100
"""At least this many points from each frame that is sampled: fewer, better spread frames would draw the
same room with less IO."""


@dataclass
class MapCamera:
    frame_id: int
    name: str | None
    pose: list                 # 4x4 camera-to-world
    intrinsics: dict           # fx, fy, cx, cy at the backbone resolution (``width`` x ``height``)


@dataclass
class SceneMap:
    scene_id: str
    frames: int                # registered frames in all
    cameras: list[MapCamera]   # evenly spaced, at most max_cameras
    points: np.ndarray         # (n, 3) float32 world metres, n <= max_points
    width: int                 # the image size the intrinsics belong to
    height: int


def _even(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` evenly spaced indices of ``range(n)``, first and last included."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))


def scene_map(store, scene_id: str, max_points: int, max_cameras: int) -> SceneMap:
    """Cameras and up to ``max_points`` map points of ``scene_id`` (``NotFoundError`` if unknown)."""
    from pipeline.features import INPUT_HW

    frames = store.list_frames(scene_id)
    cams = [MapCamera(f.id, f.name, f.pose, f.intrinsics) for f in (frames[i] for i in _even(len(frames), max_cameras))]
    sampled = [frames[i].id for i in _even(len(frames), max(1, max_points // POINTS_PER_FRAME_MIN))]
    chunks = []
    if sampled and max_points > 0:
        quota = -(-max_points // len(sampled))
        for view in store.load_views(scene_id, sampled):
            xyz = np.asarray(view.xyz[-1], np.float32).reshape(-1, 3)
            xyz = xyz[np.isfinite(xyz).all(axis=1)]
            chunks.append(xyz[_even(len(xyz), quota)])
    points = np.concatenate(chunks) if chunks else np.zeros((0, 3), np.float32)
    points = points[_even(len(points), max_points)]
    return SceneMap(scene_id, len(frames), cams, points, INPUT_HW[1], INPUT_HW[0])
