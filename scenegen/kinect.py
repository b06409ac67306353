"""Kinect-v1-like depth corruption, so models trained on synthetic depth see realistic failures.

Modelled effects (numbers from Khoshelham & Elberink 2012 and Nguyen et al. 2012):

* axial noise ``sigma(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2``, applied in inverse depth
  (the sensor measures disparity) and then quantised to disparity steps (``1/z`` in multiples of
  :data:`INV_DEPTH_STEP`), which gives the typical depth "terraces" growing with z^2;
* holes along depth discontinuities (occlusion shadow of the projector; more on the far side);
* holes on surfaces seen at grazing angles;
* random blob-shaped dropouts;
* no depth (0) outside the working range ``[MIN_RANGE, MAX_RANGE]`` metres.

Hole masks come from upsampled coarse random fields, so holes are blobs, not salt-and-pepper.
"""
from __future__ import annotations

import cv2
import numpy as np

MIN_RANGE = 0.4          # metres
MAX_RANGE = 4.5          # metres
INV_DEPTH_STEP = 2.5e-3  # 1/m, disparity quantisation expressed in inverse depth


def _blob_field(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """Spatially correlated uniform-ish field in [0, 1] with features ~``cell`` pixels wide."""
    small = rng.random((h // cell + 2, w // cell + 2), dtype=np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def corrupt_depth(depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Kinect-like copy of an exact z-depth map (float32 metres, 0 = none); see module doc.

    ``cos_incidence`` is |cos| of the angle between each pixel's ray and the surface normal.
    """
    z = depth.astype(np.float32)
    h, w = z.shape
    valid = (z >= MIN_RANGE) & (z <= MAX_RANGE)
    zc = np.where(valid, z, np.float32(1.0))
    sigma = np.float32(0.0012) + np.float32(0.0019) * (zc - np.float32(0.4)) ** 2
    inv = 1.0 / zc + rng.standard_normal((h, w), dtype=np.float32) * sigma / (zc * zc)
    inv = np.round(inv / np.float32(INV_DEPTH_STEP)) * np.float32(INV_DEPTH_STEP)
    out = np.where(valid & (inv > 0), 1.0 / np.maximum(inv, 1e-6), 0).astype(np.float32)

    # depth discontinuities: local range in a 3x3 window larger than a z-dependent threshold
    k3 = np.ones((3, 3), np.uint8)
    zmax, zmin = cv2.dilate(z, k3), cv2.erode(z, k3)
    edge = ((zmax - zmin) > 0.03 + 0.02 * z).astype(np.uint8)
    band = cv2.dilate(edge, np.ones((5, 5), np.uint8)).astype(bool)
    far_side = z > zmin + 0.5 * (zmax - zmin)
    p_drop = np.where(band, np.where(far_side, 0.8, 0.35), 0.0)
    # grazing angles: below ~17 degrees from the surface the return gets unreliable
    p_drop = np.maximum(p_drop, np.clip((0.3 - cos_incidence) / 0.3, 0, 1))
    holes = _blob_field(rng, h, w, 3) < p_drop
    holes |= _blob_field(rng, h, w, 12) < 0.03  # random dropouts (~1-3 % of the image)
    out[holes] = 0
    return out
