"""Query degradations the protocols apply themselves, where no trainable scene has the difficulty.

Motion blur: the kitchen's blurriest queries hold most of its misses (by the variance of their
Laplacian, the 62 under 100, 29 % of the queries, hold 18 of `dsm`'s 33 outside (1 cm, 1°); the
blurriest 16 are 62.5 % within it, the sharpest 53 94.3 %; ``docs/results/blur-studies.txt``), and
the TUM fr1 scenes users have are known for it. No tuning scene is blurred (ICL is rendered, TUM fr3
cabinet's keyframes are sharp), so the tuning protocol blurs its queries itself
(``evaluation.tuning``: ``icl-revisit-blur``, ``tum-blur``) and ``dsmloc bench --query-blur`` does
the same for any scene. Only queries are blurred: a map is registered from the frames a user chose,
a query is whatever the camera saw while moving.
"""
from __future__ import annotations

import zlib

import cv2
import numpy as np


def motion_kernel(length_px: float, angle_deg: float) -> np.ndarray:
    """A linear motion-blur kernel: a line through the centre of an n x n square (n = ``length_px``
    rounded to odd, at least 3) from edge to edge, at ``angle_deg`` from the image's x axis (y down),
    normalised to sum 1."""
    n = max(3, int(round(length_px)) | 1)
    k = np.zeros((n, n), np.float32)
    c = n // 2                                     # the centre, and the half-length to each edge
    a = np.deg2rad(angle_deg)
    end = lambda s: (int(round((c + s * c * np.cos(a)) * 16)), int(round((c + s * c * np.sin(a)) * 16)))
    cv2.line(k, end(-1), end(1), 1.0, 1, cv2.LINE_AA, shift=4)
    return k / k.sum()


def motion_blur(rgb: np.ndarray, length_px: float, key: str) -> np.ndarray:
    """``rgb`` blurred along a line ``length_px`` long; its direction is drawn from ``key`` (the query's
    name), so that a run blurs each query the same way every time and queries differ from each other."""
    if length_px <= 0:
        return rgb
    angle = zlib.crc32(key.encode()) % 180
    return cv2.filter2D(rgb, -1, motion_kernel(length_px, angle), borderType=cv2.BORDER_REFLECT)
