"""The coordinate map matched again once the pose is known: each cell's 3D point chosen among the
retrieved frames' points that the pose puts in that cell.

Why: coarse to fine, a cell can only find its point inside the window its parent's estimate points
at. Where the parent was wrong the right point is never among the candidates, and Net_coords has
nothing right to regress from (on kitchen-revisit-sfm 13 of the 28 points between the map's 71.8 %
within 10 cm and 100 % were cells whose point a retrieved frame did hold). The final pose, fixed by
thousands of cells and keypoints together, is far more reliable than any one cell, and with it the
search for a cell's point is no longer a window but the cell itself: a retrieved frame's point
belongs to a query cell when the pose projects it there. Among the points of several frames and
surfaces (one seen through a gap, one occluded), the cell's feature picks the best-correlated, as
the correlation stage does. Cells that no retrieved point reaches keep Net_coords' estimate.

The point is placed on the ray through the cell's centre at the depth the chosen point has in the
query camera: the cell's own coordinate, rather than that of a neighbouring pixel of another frame.
"""
from __future__ import annotations

import numpy as np

from .camera import Intrinsics, invert_pose, transform
from .correlation import SceneView, level_intrinsics
from .features import STRIDES, as_float32


def _project(pts: np.ndarray, w2c: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel (u, v) at ``k``'s resolution and depth of world points (n, 3); u, v NaN behind the camera."""
    cam = transform(np.asarray(pts, np.float64), w2c)
    z = cam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        front = np.where(z > 1e-3, z, np.nan)
        return k.fx * cam[:, 0] / front + k.cx, k.fy * cam[:, 1] / front + k.cy, z


def accepted(coords_world: np.ndarray, pose_c2w: np.ndarray, intrinsics: Intrinsics, keep_px: float) -> np.ndarray:
    """(h, w) bool: the cells of a finest-level map (h, w, 3) whose point the pose reprojects within
    ``keep_px`` pixels (at the backbone resolution, whose ``intrinsics`` these are) of the cell's
    centre; NaN points are never accepted."""
    h, w = coords_world.shape[:2]
    k = level_intrinsics(intrinsics, len(STRIDES) - 1)
    eu, ev, _ = _project(coords_world.reshape(-1, 3), invert_pose(pose_c2w), k)
    gy, gx = np.divmod(np.arange(h * w), w)
    with np.errstate(invalid="ignore"):
        return (np.hypot(eu - gx, ev - gy) * (intrinsics.fx / k.fx) <= keep_px).reshape(h, w)


def _gather(views: list[SceneView], level: int, sizes: np.ndarray, at: np.ndarray, c: int) -> np.ndarray:
    """(len(at), C) float32 features of the stacked views' cells ``at`` (row ``sizes[n] + i`` is cell i
    of view n), read from each view's (memory-mapped, float16) array, converted whole by OpenCV
    (``as_float32``: cheaper than numpy's conversion of the rows asked for, 12.5 -> 11.5 ms a
    :func:`rematch` call on captured kitchen calls). Each of rematch's two passes converts again: every
    frame converted once and held for both took longer (9.4-11.4 against 8.7-8.9 ms a call), as ten
    frames' float32 features need fresh memory where one frame's at a time reuses the last's."""
    out = np.empty((len(at), c), np.float32)
    n = np.searchsorted(sizes, at, side="right") - 1
    for i, v in enumerate(views):
        rows = np.flatnonzero(n == i)
        if len(rows):
            out[rows] = as_float32(np.asarray(v.feats[level]).reshape(-1, c))[at[rows] - sizes[i]]
    return out


def rematch(coords_world: np.ndarray, query_feats: np.ndarray, views: list[SceneView], pose_c2w: np.ndarray,
            intrinsics: Intrinsics, score: str = "corr", keep_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) world coordinates at the finest level and (h, w) bool: the cells that got a point
    from the pose. ``coords_world`` (h, w, 3) is the dense stage's map, kept where no point lands and
    where its own estimate reprojects within ``keep_px`` pixels (backbone resolution) of the cell's
    centre; ``query_feats`` (h, w, C) the query's finest features, L2-normalised; ``intrinsics``
    those of the backbone resolution. ``score``: "corr" (the best-correlated point) or "nearest" (the
    point closest to the camera, a z-buffer: an ablation)."""
    h, w, c = query_feats.shape
    level = len(views[0].feats) - 1
    k = level_intrinsics(intrinsics, level)
    w2c = invert_pose(pose_c2w)
    out = coords_world.reshape(-1, 3).copy()
    # cells whose own estimate the pose already accepts keep it
    free = ~accepted(coords_world, pose_c2w, intrinsics, keep_px).reshape(-1) if keep_px > 0 else np.ones(h * w, bool)
    pts = np.concatenate([np.asarray(v.xyz[level]).reshape(-1, 3) for v in views])
    sizes = np.cumsum([0] + [v.xyz[level].shape[0] * v.xyz[level].shape[1] for v in views])
    u, v, z = _project(pts, w2c, k)
    iu, iv = np.rint(u), np.rint(v)
    got = np.zeros(h * w, bool)
    # the cells a point lands in first; then the holes between them (a frame nearer the surface than
    # the query spreads its points apart) from the points landing next to them: +0.4 to +0.6 points
    # of cells within 10 cm on the tuning sets
    for offsets in ([(0, 0)], [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]):
        at, cell = [], []
        for dy, dx in offsets:
            with np.errstate(invalid="ignore"):
                a = np.flatnonzero((iu + dx >= 0) & (iu + dx < w) & (iv + dy >= 0) & (iv + dy < h))
            c_ = ((iv[a] + dy) * w + iu[a] + dx).astype(np.int64)
            keep = free[c_] & ~got[c_]
            at.append(a[keep])
            cell.append(c_[keep])
        at, cell = np.concatenate(at), np.concatenate(cell)
        if score == "nearest":
            rank = z[at]
        else:
            rank = -np.einsum("ij,ij->i", query_feats.reshape(-1, c)[cell], _gather(views, level, sizes, at, c))
        order = np.lexsort((rank, cell))
        first = np.ones(len(order), bool)
        first[1:] = cell[order[1:]] != cell[order[:-1]]
        best, chosen = cell[order[first]], at[order[first]]
        ys, xs = np.divmod(best, w)
        ray = np.stack([(xs - k.cx) / k.fx, (ys - k.cy) / k.fy, np.ones(len(best))], axis=-1)
        out[best] = transform(ray * z[chosen, None], pose_c2w).astype(out.dtype)
        got[best] = True
    return out.reshape(h, w, 3), got.reshape(h, w)
