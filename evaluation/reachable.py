"""How much of a query's coordinate map the frames it was matched against could have got right at all.

The dense stage answers each query cell with a point of one of the retrieved frames (top-1) or a
blend of such points (Net_coords). For each cell whose true point is known, the distance to the
nearest point the retrieved frames hold (their finest cells, anywhere in the frame) bounds how well
a method that picks held points can do: ``inf`` where the frames hold no point at all. The share of
cells within 10 cm by that measure is the ceiling of top-1's ``coords <10cm`` column (a blend can
pass it, barely); the benchmark prints both, so that a map short of frames can be told apart from
a wrong match (on the kitchen 15 % of the cells are out of reach of their 5 frames).
"""
from __future__ import annotations

import faiss
import numpy as np

from pipeline.correlation import SceneView


def reachable_errors(true_world: np.ndarray, views: list[SceneView]) -> np.ndarray:
    """Per cell with finite truth (row-major, as :func:`evaluation.metrics.coordinate_accuracy`), the
    distance in metres from its true point (``(h, w, 3)`` world) to the nearest finest-level point
    any of the ``views`` holds; ``inf`` where they hold none."""
    true = np.asarray(true_world, np.float64)
    pts = true[np.isfinite(true).all(axis=-1)]
    held = np.concatenate([np.asarray(v.xyz[-1], np.float64).reshape(-1, 3) for v in views]) if views \
        else np.zeros((0, 3))
    held = held[np.isfinite(held).all(axis=1)]
    if not len(held) or not len(pts):
        return np.full(len(pts), np.inf)
    origin = held.mean(axis=0)           # float32 search near the origin: sub-millimetre exact
    index = faiss.IndexFlatL2(3)
    index.add((held - origin).astype(np.float32))
    d2, _ = index.search((pts - origin).astype(np.float32), 1)
    return np.sqrt(np.maximum(d2[:, 0].astype(np.float64), 0.0))
