"""Pinhole cameras and rigid poses, with the conventions users know.

* Poses are camera-to-world 4x4 matrices, OpenCV axes (x right, y down, z forward), metres.
* Intrinsics are ``fx, fy, cx, cy`` in pixels, OpenCV's pixel-centre convention: the centre of the
  top-left pixel is (0, 0), with optional OpenCV ``distortion`` coefficients (:mod:`pipeline.lens`
  undoes them once, so every stage after it sees a pinhole camera). Resizing an image by ``s`` therefore maps ``u`` to ``(u + 0.5) * s - 0.5``;
  :meth:`Intrinsics.scaled` applies exactly that, so pooled grids and full images stay consistent
  (the reference DSM code ignores the half pixel, a known small bias we avoid).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError, finite_number
from .lens import check_monotonic, parse_distortion

KEYS = ("fx", "fy", "cx", "cy", "distortion")


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()    # OpenCV k1, k2, p1, p2[, k3[, k4, k5, k6]]; () = pinhole

    def __post_init__(self):
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))

    @classmethod
    def parse(cls, obj, field: str = "intrinsics") -> "Intrinsics":
        """Validate a ``{"fx","fy","cx","cy"[,"distortion"]}`` mapping (or a 4-sequence) from a request
        or a file. An unknown key is an error: a misspelt or unsupported field silently ignored would
        give a pose computed for another camera."""
        coeffs = ()
        if isinstance(obj, dict):
            unknown = [str(k) for k in obj if k not in KEYS]
            if unknown:
                raise InputError(field, f"unknown key(s) {', '.join(unknown)}; expected fx, fy, cx, cy and "
                                        "optionally distortion")
            missing = [k for k in ("fx", "fy", "cx", "cy") if k not in obj]
            if missing:
                raise InputError(field, f"missing key(s) {', '.join(missing)}; expected fx, fy, cx, cy")
            values = [obj["fx"], obj["fy"], obj["cx"], obj["cy"]]
            if obj.get("distortion") is not None:
                coeffs = parse_distortion(obj["distortion"], field)
        elif isinstance(obj, (list, tuple)) and len(obj) == 4:
            values = list(obj)
        else:
            raise InputError(field, 'expected a JSON object {"fx":..,"fy":..,"cx":..,"cy":..} (and optionally '
                                    '"distortion": [k1, k2, p1, p2, ...])')
        out = [finite_number(v, field, name) for name, v in zip(("fx", "fy", "cx", "cy"), values)]
        if out[0] <= 0 or out[1] <= 0:
            raise InputError(field, f"fx and fy must be positive, got fx={out[0]}, fy={out[1]}")
        return cls(*out, distortion=coeffs)

    def check_plausible(self, width: int, height: int, field: str = "intrinsics") -> "Intrinsics":
        """Reject intrinsics that cannot belong to a ``width`` x ``height`` image (focal lengths beyond
        1e-3..1e3 times the image size, principal point more than 10 image sizes away): they would
        only produce infinities downstream, never a pose."""
        size = max(width, height)
        for name, f in (("fx", self.fx), ("fy", self.fy)):
            if not 1e-3 * size <= f <= 1e3 * size:
                raise InputError(field, f"{name}={f:g} is implausible for a {width}x{height} image")
        if abs(self.cx) > 10 * width or abs(self.cy) > 10 * height:
            raise InputError(field, f"principal point ({self.cx:g}, {self.cy:g}) is far outside the "
                                    f"{width}x{height} image")
        check_monotonic(self.distortion, self.fx, self.fy, self.cx, self.cy, width, height, field)
        return self

    def pinhole(self) -> "Intrinsics":
        """The same camera without its lens distortion: what :func:`pipeline.lens.undistort` makes."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy)

    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        """Intrinsics of the same camera after resizing the image by ``sx`` (and ``sy``)."""
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          self.distortion)   # coefficients act on normalised coordinates: unchanged

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def as_dict(self) -> dict:
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.distortion:
            out["distortion"] = list(self.distortion)
        return out


def parse_pose(obj, field: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """Validate a camera-to-world 4x4 (nested lists, row-major, metres) and return it as float64.

    Rigid means: finite, last row (0, 0, 0, 1), R orthonormal to ``tol`` and det(R) = +1. A slightly
    non-orthonormal R (text files with 6 decimals) is re-orthonormalised so stored poses are exact.
    """
    try:
        m = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(field, "expected a 4x4 matrix of numbers (nested lists, row-major)") from None
    if m.shape != (4, 4):
        raise InputError(field, f"expected a 4x4 matrix, got shape {list(m.shape)}")
    if not np.all(np.isfinite(m)):
        raise InputError(field, "contains NaN or infinite values")
    if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
        raise InputError(field, f"last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    err = np.abs(r @ r.T - np.eye(3)).max()
    if err > tol:
        raise InputError(field, f"rotation part is not orthonormal (max |R R^T - I| = {err:.3g})")
    if np.linalg.det(r) < 0:
        raise InputError(field, "rotation part has determinant -1 (a reflection, not a rotation)")
    out = m.copy()
    out[:3, :3] = nearest_rotation(r)
    out[3] = [0, 0, 0, 1]
    return out


def invert_pose(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def quaternion_wxyz(r: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-12))
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.array(q)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return q.tolist()


def rotation_from_quaternion_wxyz(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def backproject(depth_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Camera-frame points (H, W, 3) of a depth map in metres; NaN where depth is 0 or not finite."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth_m.astype(np.float32)
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    return np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=-1)


def transform(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (..., 3) points (NaN stays NaN)."""
    return points @ t[:3, :3].T.astype(points.dtype) + t[:3, 3].astype(points.dtype)


def transform_elementwise(pts, t: np.ndarray) -> list:
    """x, y, z (float64) of points under the 4x4 ``t``, one elementwise operation at a time (see
    :func:`project_elementwise`)."""
    x, y, z = (pts[..., i].astype(np.float64) for i in range(3))
    return [t[i, 0] * x + t[i, 1] * y + t[i, 2] * z + t[i, 3] for i in range(3)]


def project_elementwise(pts, t: np.ndarray, k: Intrinsics):
    """Pixel (u, v) of world points in the camera with world-to-camera ``t``, in float64 with one
    elementwise operation at a time: bit-identical in numpy and torch, so both implementations round
    a point at a pixel border the same way (a matrix product may sum in another order). ``ok``: in
    front of the camera (z > 1e-6 m)."""
    c = transform_elementwise(pts, t)
    ok = np.isfinite(c[2]) & (c[2] > 1e-6)
    zs = np.where(ok, c[2], 1.0)
    u = k.fx * np.where(ok, c[0], 0.0) / zs + k.cx
    v = k.fy * np.where(ok, c[1], 0.0) / zs + k.cy
    return u, v, ok


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation closest to a 3x3 matrix (Frobenius norm): U V^T of its SVD, det +1."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    if np.linalg.det(u @ vt) < 0:
        u[:, -1] = -u[:, -1]
    return u @ vt


def rotation_angle_deg(m: np.ndarray) -> float:
    """Angle in degrees of the rotation nearest to ``m``.

    Why not ``arccos((trace(m) - 1) / 2)`` of ``m`` itself: ground-truth files are not exactly
    orthonormal, and near zero the trace formula turns a scale error into an angle (cos = 1 - 1.5 e
    for a scale 1 - e). 7-Scenes' redkitchen poses have singular values of 0.9998-0.99996: an exact
    estimate read 0.97-1.33° (median 1.11°) from the kitchen-revisit queries' truth. Projecting onto
    SO(3) first is what ``cv2.Rodrigues`` does, which the DSAC* and ACE evaluations use."""
    r = nearest_rotation(m)
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def pose_errors(est_c2w: np.ndarray | None, true_c2w: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in metres, rotation angle of R_est R_true^T in degrees); inf if no pose."""
    if est_c2w is None:
        return math.inf, math.inf
    dt = float(np.linalg.norm(est_c2w[:3, 3] - true_c2w[:3, 3]))
    return dt, rotation_angle_deg(est_c2w[:3, :3] @ true_c2w[:3, :3].T)
