"""PnP + RANSAC on the finest coordinate map -> camera pose, and its refinement on other correspondences.

Two solvers behind one function: OpenCV's USAC (MAGSAC++ scoring, local optimisation) and poselib's
LO-RANSAC with a final bundle adjustment. ``benchmark`` measures both; the default is whichever was
more accurate there (see docs/history/accuracy.md, the ICL living room).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics, invert_pose, project_elementwise
from .features import INPUT_HW

# poselib's own floor is 1000 hypotheses whatever the inlier ratio, and every query's three RANSACs
# ran exactly that (a median 1001 iterations each, 67 ms of a 231 ms kitchen dsm query). Above it,
# RANSAC stops once the inliers found make a better model unlikely (success probability 0.9999):
# about 20 hypotheses at the dense map's 70 % inliers. With 100: the same accuracy to the query on
# kitchen-revisit-sfm (docs/history/speed.md), PnP 46 -> 17 ms, refinement 34 -> 22 ms.
MIN_ITERATIONS = 100


@dataclass
class PnPResult:
    ok: bool
    pose_c2w: np.ndarray | None
    inliers: np.ndarray          # (n,) bool over the input correspondences
    reason: str = ""


def _camera(k: Intrinsics) -> dict:
    """poselib's camera for the backbone resolution (pixel centres as OpenCV's)."""
    return {"model": "PINHOLE", "width": INPUT_HW[1], "height": INPUT_HW[0], "params": [k.fx, k.fy, k.cx, k.cy]}


def _poselib_pose(pose_c2w: np.ndarray):
    """poselib's CameraPose (world-to-camera) of a camera-to-world pose."""
    import poselib

    w2c = invert_pose(pose_c2w)
    pose = poselib.CameraPose()
    pose.R, pose.t = w2c[:3, :3], w2c[:3, 3]
    return pose


def no_correspondences() -> tuple[np.ndarray, np.ndarray]:
    """An empty set of 2D-3D correspondences, (pixels (0, 2), world points (0, 3)): what a matching step
    that found none returns, so that callers count and concatenate it as any other."""
    return np.zeros((0, 2)), np.zeros((0, 3))


def solve_pnp(pts2d: np.ndarray, pts3d: np.ndarray, k: Intrinsics, threshold_px: float = 6.0,
              solver: str = "poselib", max_iterations: int = 2000, min_inliers: int = 12,
              seed: int = 0, min_iterations: int = MIN_ITERATIONS, initial_pose: np.ndarray | None = None,
              trials_mult: float = 3.0) -> PnPResult:
    """Camera-to-world pose from 2D pixels (OpenCV pixel centres) and their world points (metres);
    ``min_iterations``: poselib's floor of hypotheses (OpenCV's USAC has none).

    ``initial_pose`` (camera-to-world; poselib only; OpenCV's USAC ignores it): a pose near the
    answer, scored as RANSAC's first model, which any better hypothesis replaces. What it saves is
    poselib's local optimisation, run on every new best model: a sample that only comes near that
    pose is no longer a new best (the stop's RANSAC on 53 recorded kitchen calls: a median 8 local
    optimisations -> 3, 215 hypotheses -> 204, 7.6 -> 4.1 ms).

    ``trials_mult`` (poselib only): how many times the hypotheses its stopping rule asks for are drawn
    (poselib's ``dyn_num_trials_mult``; 3, poselib's default, for every call but the keypoints')."""
    n = len(pts2d)
    none = np.zeros(n, bool)
    if n < max(min_inliers, 6):
        return PnPResult(False, None, none, f"only {n} usable correspondences (need {max(min_inliers, 6)})")
    pts2d = np.ascontiguousarray(pts2d, np.float64)
    pts3d = np.ascontiguousarray(pts3d, np.float64)
    if solver == "poselib":
        import poselib

        initial = {} if initial_pose is None else {"initial_pose": _poselib_pose(initial_pose)}
        pose, info = poselib.estimate_absolute_pose(
            pts2d, pts3d, _camera(k),
            {"max_reproj_error": threshold_px, "max_iterations": max_iterations,
             "min_iterations": min_iterations, "seed": seed,
             "dyn_num_trials_mult": trials_mult}, {}, **initial)
        inliers = np.asarray(info["inliers"], bool)
        w2c = np.eye(4)
        w2c[:3, :4] = pose.Rt
    elif solver == "opencv":
        cv2.setRNGSeed(seed)
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            pts3d, pts2d, k.matrix(), None, iterationsCount=max_iterations,
            reprojectionError=threshold_px, confidence=0.9999, flags=cv2.USAC_MAGSAC)
        inliers = np.zeros(n, bool)
        if not ok or idx is None:
            return PnPResult(False, None, none, "RANSAC found no pose")
        inliers[idx.reshape(-1)] = True
        w2c = np.eye(4)
        w2c[:3, :3] = cv2.Rodrigues(rvec)[0]
        w2c[:3, 3] = tvec.reshape(3)
    else:
        raise ValueError(f"unknown PnP solver {solver!r}")
    if inliers.sum() < min_inliers or not np.all(np.isfinite(w2c)):
        return PnPResult(False, None, inliers, f"only {int(inliers.sum())} inliers (need {min_inliers})")
    return PnPResult(True, invert_pose(w2c), inliers)


def reprojection_errors(pose_c2w: np.ndarray, pts2d: np.ndarray, pts3d: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Pixel distance between each 2D point and its world point projected with the pose (inf behind
    the camera)."""
    u, v, front = project_elementwise(np.asarray(pts3d), invert_pose(pose_c2w), k)
    pts2d = np.asarray(pts2d, np.float64)
    return np.where(front, np.hypot(u - pts2d[:, 0], v - pts2d[:, 1]), np.inf)


def refine_pose(pose_c2w: np.ndarray, pts2d: np.ndarray, pts3d: np.ndarray, k: Intrinsics,
                threshold_px: float, loss: str = "TRUNCATED") -> np.ndarray:
    """Non-linear refinement of a RANSAC pose on another set of correspondences, robust to the outliers
    among them (poselib's bundle adjustment): ``TRUNCATED`` = MSAC at the threshold, or ``CAUCHY`` at
    half of it, as poselib's own final refit. Returns camera-to-world; the input pose when there is
    too little to refine on or the solver returns no finite pose."""
    if len(pts2d) < 6:
        return pose_c2w
    import poselib

    init = _poselib_pose(pose_c2w)
    scale = threshold_px / 2 if loss == "CAUCHY" else threshold_px
    pose, _info = poselib.refine_absolute_pose(np.ascontiguousarray(pts2d, np.float64),
                                               np.ascontiguousarray(pts3d, np.float64), init, _camera(k),
                                               {"loss_type": loss, "loss_scale": scale})
    out = np.eye(4)
    out[:3, :4] = pose.Rt
    return invert_pose(out) if np.all(np.isfinite(out)) else pose_c2w
