"""Real lenses: OpenCV distortion coefficients, checked, and undone once at the door.

The choice: every image (and every depth map registered to it) is **undistorted to a pinhole camera of
the same size and the same fx, fy, cx, cy** before anything else sees it, at registration and at query
time alike. Why this rather than undistorting keypoints and rays:

* every later stage — the backbone's dense grid, the projection of scene points into a window of each
  scene frame, the refinement, SIFT, PnP — assumes a pinhole camera, and stays one code path;
* a scene registered with one lens and queried with another (a robot and a phone) meet in the same
  pinhole space;
* the same intrinsics keep the image's scale, so the backbone's resize and the answer's pose need no
  new camera; the cost is one ``cv2.remap`` per image (maps cached per camera, a few ms).

Pixels of the pinhole image that the lens never saw stay black in the image and without depth in the
depth map (nearest-neighbour there: interpolating depth across an edge would invent surfaces).

Coefficients are OpenCV's order, ``[k1, k2, p1, p2]``, ``[k1, k2, p1, p2, k3]`` or the rational
``[k1, k2, p1, p2, k3, k4, k5, k6]``. A model is refused when it folds over inside the image: the
distorted radius must grow with the undistorted one until it has covered the image's farthest corner.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from .errors import InputError, finite_number

LENGTHS = (4, 5, 8)


def parse_distortion(obj, field: str) -> tuple[float, ...]:
    """A JSON list of 4, 5 or 8 finite numbers -> a tuple; all zeros -> () (a pinhole)."""
    if not isinstance(obj, (list, tuple)):
        raise InputError(field, f"distortion must be a list of {', '.join(map(str, LENGTHS))} numbers "
                                f"(OpenCV order k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {obj!r}")
    if len(obj) not in LENGTHS:
        raise InputError(field, f"distortion has {len(obj)} coefficients; expected 4 (k1, k2, p1, p2), "
                                "5 (+ k3) or 8 (+ k3, k4, k5, k6)")
    out = [finite_number(v, field, f"distortion[{i}]") for i, v in enumerate(obj)]
    for i, v in enumerate(out):
        if abs(v) > 1e4:
            raise InputError(field, f"distortion[{i}]={v:g} is implausible")
    return tuple(out) if any(out) else ()


def radial(coeffs: tuple[float, ...], r: np.ndarray) -> np.ndarray:
    """Distorted radius of undistorted normalised radius ``r`` (the radial part of OpenCV's model)."""
    c = list(coeffs) + [0.0] * (8 - len(coeffs))
    k1, k2, k3, k4, k5, k6 = c[0], c[1], c[4], c[5], c[6], c[7]
    r2 = r * r
    return r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


def check_monotonic(coeffs: tuple[float, ...], fx: float, fy: float, cx: float, cy: float, width: int,
                    height: int, field: str) -> None:
    """InputError unless the radial model is increasing, with a positive denominator, over every radius
    that matters: until the distorted radius reaches the image's farthest corner (every recorded pixel
    has one direction), and as far as the pinhole image of the same intrinsics reaches (no pixel of it
    samples the image from a turned-back or flipped direction). Past a fold two directions meet in
    one pixel, and the undistorted image would show a ghost of another part of the scene."""
    if not coeffs:
        return
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]])
    reach = float(np.max(np.hypot((corners[:, 0] - cx) / fx, (corners[:, 1] - cy) / fy)))
    r = np.linspace(0.0, 4.0 * reach + 1.0, 8001)
    c = list(coeffs) + [0.0] * (8 - len(coeffs))
    r2 = r * r
    denominator = 1 + r2 * (c[5] + r2 * (c[6] + r2 * c[7]))
    rd = radial(coeffs, r)
    covered = np.flatnonzero((rd >= reach) & (denominator > 0))
    end = max(int(covered[0]) if covered.size else len(r) - 1, int(np.searchsorted(r, reach)))
    if not covered.size or not (np.diff(rd[:end + 1]) > 0).all() or not (denominator[:end + 1] > 0).all():
        raise InputError(field, f"distortion {list(coeffs)} folds over inside the {width}x{height} image (the "
                                "distorted radius stops growing before the farthest corner): check the "
                                "coefficients and their order (k1, k2, p1, p2, k3, ...)")


@lru_cache(maxsize=16)
def _maps(fx: float, fy: float, cx: float, cy: float, coeffs: tuple[float, ...], width: int, height: int):
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    return cv2.initUndistortRectifyMap(k, np.array(coeffs, np.float64), None, k, (width, height), cv2.CV_32FC1)


def undistort(image: np.ndarray, k, nearest: bool = False) -> np.ndarray:
    """``image`` (an RGB image, or a depth map with ``nearest``) of the camera ``k`` (an
    :class:`pipeline.camera.Intrinsics` with ``distortion``) resampled to the pinhole camera with the
    same fx, fy, cx, cy and size; unseen pixels are 0."""
    if not k.distortion:
        return image
    h, w = image.shape[:2]
    mx, my = _maps(k.fx, k.fy, k.cx, k.cy, tuple(k.distortion), w, h)
    return cv2.remap(image, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def distort_points(px: np.ndarray, k) -> np.ndarray:
    """Pixels (n, 2) of the undistorted pinhole image of ``k`` -> where the lens recorded them: what
    the caller's own image shows (for answers that point into the uploaded photo)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if not k.distortion or not len(px):
        return px
    rays = np.stack([(px[:, 0] - k.cx) / k.fx, (px[:, 1] - k.cy) / k.fy, np.ones(len(px))], axis=1)
    kk = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], np.float64)
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), kk, np.array(k.distortion, np.float64))
    return out.reshape(-1, 2)
