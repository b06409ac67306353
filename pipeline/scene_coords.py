"""Scene coordinates per pyramid level: what a registered frame's cells see, in world metres.

Depth is resized to the backbone resolution, back-projected with the intrinsics of that resolution,
and the 3D points are averaged over each cell (8x8 pixels at 1/8, then 2x2 cells per coarser level,
weighted by the number of valid pixels). Averaging points rather than depths keeps the pixel-centre
convention exact; a cell needs at least ``MIN_VALID`` of its pixels with depth, otherwise it is NaN
and never becomes a match candidate (the reference code instead filled holes from coarser levels,
which invents geometry at depth edges).
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import Intrinsics, backproject, transform
from .features import INPUT_HW, STRIDES

MIN_VALID = 0.25


def _pool(sum_xyz: np.ndarray, count: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = count.shape
    s = sum_xyz.reshape(h // f, f, w // f, f, 3).sum(axis=(1, 3))
    c = count.reshape(h // f, f, w // f, f).sum(axis=(1, 3))
    return s, c


def coordinate_pyramid(depth_m: np.ndarray, k: Intrinsics, pose_c2w: np.ndarray) -> list[np.ndarray]:
    """World coordinates (h_l, w_l, 3) float32 per level, coarse to fine, NaN where unknown.

    ``depth_m`` is in metres, registered to the image whose intrinsics are ``k`` (any size)."""
    h, w = depth_m.shape
    th, tw = INPUT_HW
    if (h, w) != (th, tw):
        depth_m = cv2.resize(depth_m, (tw, th), interpolation=cv2.INTER_NEAREST_EXACT)  # centre-aligned
        k = k.scaled(tw / w, th / h)
    pts = backproject(depth_m, k)
    valid = np.isfinite(pts).all(axis=-1)
    s, c = _pool(np.where(valid[..., None], pts, 0.0), valid.astype(np.float32), STRIDES[-1])
    levels = []
    area = float(STRIDES[-1] ** 2)
    for level in range(len(STRIDES)):
        if level:
            s, c = _pool(s, c, 2)
            area *= 4
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = s / c[..., None]
        mean[c < MIN_VALID * area] = np.nan
        levels.insert(0, transform(mean.astype(np.float32), pose_c2w))
    return levels
