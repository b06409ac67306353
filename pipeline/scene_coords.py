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

from .camera import Intrinsics, transform
from .features import INPUT_HW, STRIDES

MIN_VALID = 0.25


def _pool(sums: np.ndarray, f: int) -> np.ndarray:
    """(h, w, c) -> (h / f, w / f, c): sums over f x f blocks."""
    h, w, c = sums.shape
    return sums.reshape(h // f, f, w // f, f, c).sum(axis=(1, 3))


def coordinate_pyramid(depth_m: np.ndarray, k: Intrinsics, pose_c2w: np.ndarray) -> list[np.ndarray]:
    """World coordinates (h_l, w_l, 3) float32 per level, coarse to fine, NaN where unknown.

    ``depth_m`` is in metres, registered to the image whose intrinsics are ``k`` (any size).

    A cell's mean camera point is ((sum u z - cx sum z) / fx, (sum v z - cy sum z) / fy, sum z) over
    its n valid pixels, divided by n: four sums per cell instead of a point per pixel (float64, so
    the subtraction loses nothing): 2.5 ms against 18 for back-projecting every pixel (one run), and
    4-6x faster than pooling four per-pixel channels."""
    h, w = depth_m.shape
    th, tw = INPUT_HW
    if (h, w) != (th, tw):
        depth_m = cv2.resize(depth_m, (tw, th), interpolation=cv2.INTER_NEAREST_EXACT)  # centre-aligned
        k = k.scaled(tw / w, th / h)
    z = np.asarray(depth_m, np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    f = STRIDES[-1]
    cells = z.reshape(th // f, f, tw // f, f)
    by_column = cells.sum(axis=1)                                     # (h8, w8, f): each cell's columns
    by_row = cells.sum(axis=3)                                        # (h8, f, w8): each cell's rows
    s_z = by_column.sum(axis=-1)
    s_uz = (by_column * np.arange(tw, dtype=np.float64).reshape(tw // f, f)).sum(axis=-1)
    s_vz = (by_row * np.arange(th, dtype=np.float64).reshape(th // f, f, 1)).sum(axis=1)
    count = valid.reshape(th // f, f, tw // f, f).sum(axis=(1, 3)).astype(np.float64)
    sums = np.stack([(s_uz - k.cx * s_z) / k.fx, (s_vz - k.cy * s_z) / k.fy, s_z, count], axis=-1)
    levels = []
    area = float(f * f)
    for level in range(len(STRIDES)):
        if level:
            sums = _pool(sums, 2)
            area *= 4
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = sums[..., :3] / sums[..., 3:]
        mean[sums[..., 3] < MIN_VALID * area] = np.nan
        levels.insert(0, transform(mean, pose_c2w).astype(np.float32))
    return levels
