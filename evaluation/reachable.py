"""How much of a query's coordinate map the frames it was matched against could have got right at all.

The dense stage can only answer a query cell with a point some retrieved frame holds. For each cell
whose true point is known, the error of the best such point is the distance to the nearest of the
retrieved frames' finest cells at the true point's projection: ``inf`` where it projects outside every
one of them or onto a cell without depth. The share of cells within 10 cm by that measure is the
ceiling of the ``coords <10cm`` column; the benchmark prints both, so that a short map can be told
apart from a wrong match (on the kitchen 18 % of the cells were out of reach of their 5 frames).
"""
from __future__ import annotations

import numpy as np

from pipeline.camera import invert_pose, project_elementwise
from pipeline.correlation import SceneView, level_intrinsics


def reachable_errors(true_world: np.ndarray, views: list[SceneView]) -> np.ndarray:
    """Per cell with finite truth (row-major, as :func:`evaluation.metrics.coordinate_accuracy`), the
    distance in metres from its true point (``(h, w, 3)`` world) to the nearest point the ``views``
    hold for it (their finest level, at the cell the true point projects to); ``inf`` where none does."""
    true = np.asarray(true_world, np.float64)
    pts = true[np.isfinite(true).all(axis=-1)]
    best = np.full(len(pts), np.inf)
    for v in views:
        xyz = np.asarray(v.xyz[-1], np.float64)
        hs, ws = xyz.shape[:2]
        u, w, front = project_elementwise(pts, invert_pose(v.pose), level_intrinsics(v.intrinsics, len(v.xyz) - 1))
        iu, iv = np.rint(np.where(front, u, -1)).astype(np.int64), np.rint(np.where(front, w, -1)).astype(np.int64)
        inside = front & (iu >= 0) & (iu < ws) & (iv >= 0) & (iv < hs)
        held = xyz[np.clip(iv, 0, hs - 1), np.clip(iu, 0, ws - 1)]
        err = np.linalg.norm(held - pts, axis=-1)
        best = np.minimum(best, np.where(inside & np.isfinite(err), err, np.inf))
    return best
