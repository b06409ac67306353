"""The sparse peer: SIFT keypoints matched mutually to each retrieved frame, lifted to 3D with that
frame's depth and pose, then the same PnP. Both a fallback users can choose (``method=sparse``) and
the baseline the dense method is measured against.

RootSIFT (Hellinger-normalised SIFT) on the image at the backbone resolution: on the kitchen a
quick study put SIFT within 1 % of XFeat + mutual matching at a third of the time (REFERENCE_NOTES).
Descriptors are stored as uint8 (x 512 after the square root), 2000 keypoints at most per frame.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics, transform
from .features import INPUT_HW, to_model_resolution

MAX_KEYPOINTS = 2000


@dataclass
class Keypoints:
    xy: np.ndarray          # (n, 2) float32 pixels at the backbone resolution
    desc: np.ndarray        # (n, 128) uint8 RootSIFT


_local = threading.local()


def _detector():
    """One SIFT object per thread: OpenCV does not promise a shared one is thread-safe."""
    if not hasattr(_local, "sift"):
        _local.sift = cv2.SIFT_create(nfeatures=MAX_KEYPOINTS)
    return _local.sift


def extract(rgb: np.ndarray, k: Intrinsics) -> tuple[Keypoints, Intrinsics]:
    rgb, k = to_model_resolution(rgb, k)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    kps, desc = _detector().detectAndCompute(gray, None)
    if desc is None or not kps:
        return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)), k
    desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-6)
    desc = np.clip(np.sqrt(desc) * 512, 0, 255).astype(np.uint8)
    xy = np.array([p.pt for p in kps], np.float32)
    return Keypoints(xy, desc), k


def lift(kp: Keypoints, depth_m: np.ndarray, k_model: Intrinsics, pose_c2w: np.ndarray):
    """World points (m, 3) of the keypoints that have depth, and their descriptors.

    ``depth_m`` is at the uploaded image's resolution (any size); keypoints and ``k_model`` are at the
    backbone resolution."""
    h, w = depth_m.shape
    th, tw = INPUT_HW
    u = np.rint((kp.xy[:, 0] + 0.5) * w / tw - 0.5).astype(int)
    v = np.rint((kp.xy[:, 1] + 0.5) * h / th - 0.5).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = np.zeros(len(u), np.float32)
    z[inside] = depth_m[v[inside], u[inside]]
    ok = inside & (z > 0) & np.isfinite(z)
    x = (kp.xy[ok, 0] - k_model.cx) / k_model.fx * z[ok]
    y = (kp.xy[ok, 1] - k_model.cy) / k_model.fy * z[ok]
    pts = np.stack([x, y, z[ok]], axis=1).astype(np.float32)
    return transform(pts, pose_c2w), kp.desc[ok]


def mutual_matches(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, 2) index pairs that are each other's nearest neighbour (L2 on RootSIFT)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    m = matcher.match(a.astype(np.float32), b.astype(np.float32))
    return np.array([(x.queryIdx, x.trainIdx) for x in m], int).reshape(-1, 2)
