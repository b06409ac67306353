"""Map keypoints placed by the registered poses, not by one depth map alone.

Why: a keypoint lifted with its own frame's depth inherits that depth map's error, and a depth camera
and the poses it is registered with rarely agree to the centimetre: on kitchen-revisit-sfm (Kinect
depth, SfM poses) the depth-lifted map put `sparse` at 60 % within (1 cm, 1°) and the same keypoints
triangulated across the map's frames at 81 % (docs/history/accuracy.md). The poses are what a user
localizes against, so the points should agree with them, as a map triangulated from known poses
(hloc, COLMAP) does; depth stays as the prior that finds the matches and as the fallback.

How: a frame's keypoints are matched to those of up to ``NEIGHBOURS`` registered frames that see
the same place (camera centres ``MIN_BASELINE_M`` to ``MAX_DISTANCE_M`` apart, optical axes within
``MAX_AXIS_DEG``), each candidate sought near where the frame's points and the two poses put it
(:func:`pipeline.sparse.disc_matches_per_image`). A keypoint seen in at least one other frame is
triangulated (linear, all its views); views that miss by more than ``DROP_PX`` are dropped and it is
refitted; it is kept when every view agrees within ``MAX_PX``, its rays span at least
``MIN_RAY_DEG``, and it lies within ``MAX_DEPTH_CHANGE`` of its depth-lifted range. Every other
keypoint keeps the point it started from.

When (``pipeline.register``): an import stores its frames with depth-lifted points and ends by
triangulating each once, against neighbours on both sides, so the first frames of a walk get as
many views as the later ones; a frame uploaded alone is triangulated against the frames before it,
then again, from its depth-lifted points, with both sides once the uploads stop (``service.refiner``),
so it ends as an imported one would. A frame's points are replaced whole, so a crash mid-import
leaves every frame readable.
"""
from __future__ import annotations

import numpy as np

from .camera import Intrinsics, invert_pose, project_elementwise
from .sparse import disc_matches_per_image

NEIGHBOURS = 12
MIN_BASELINE_M = 0.08
"""Neighbours nearer than this are left out: from under 8 cm a view sees a point 2.3 m away (the
kitchen's depths are 1-3 m) within ``MIN_RAY_DEG`` of the frame's own ray, so it adds little angle,
and it takes the place of a wider one among the ``NEIGHBOURS`` (a walk's nearest frames are its next
ones). On the kitchen map an import's pass triangulated 47.6 % of the keypoints with 3 cm, 59.6 % with
8 cm (docs/results/triangulation-variants.txt)."""
MAX_DISTANCE_M = 1.0
MAX_AXIS_DEG = 40.0
MATCH_RADIUS_PX = 8.0       # around the depth's prediction: depth errors of a few cm at these baselines
MATCH_RATIO = 0.8
DROP_PX = 3.0
MAX_PX = 2.0
MIN_RAY_DEG = 2.0
MAX_DEPTH_CHANGE = 0.1


def neighbours(pose_c2w: np.ndarray, ids: np.ndarray, poses: np.ndarray, n: int = NEIGHBOURS) -> list[int]:
    """The ids of the (up to ``n``) registered frames nearest to a camera that see the same place:
    centres ``MIN_BASELINE_M``-``MAX_DISTANCE_M`` away (no baseline, no triangulation), optical axes
    within ``MAX_AXIS_DEG``. ``poses``: (m, 4, 4) camera-to-world, as ``SceneStore.cameras`` gives."""
    if len(ids) == 0:
        return []
    poses = np.asarray(poses, np.float64)
    dist = np.linalg.norm(poses[:, :3, 3] - pose_c2w[:3, 3], axis=1)
    cos = poses[:, :3, 2] @ pose_c2w[:3, 2]
    ok = (dist >= MIN_BASELINE_M) & (dist <= MAX_DISTANCE_M) & (cos >= np.cos(np.radians(MAX_AXIS_DEG)))
    cand = np.flatnonzero(ok)
    return [int(ids[i]) for i in cand[np.argsort(dist[cand], kind="stable")][:n]]


def view_pixels(view) -> np.ndarray:
    """A stored frame's keypoint pixels: kept since triangulation came; for frames stored before,
    their depth-lifted points projected back, which is where they were detected."""
    if view.kp_uv is not None:
        return np.asarray(view.kp_uv, np.float64)
    u, v, _ = project_elementwise(np.asarray(view.kp_xyz, np.float64), invert_pose(view.pose), view.intrinsics)
    return np.stack([u, v], axis=1)


def _solve(rays: np.ndarray, w2c: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Linear triangulation of every point over its views in ``use``: rays (n, V, 2) normalised image
    coordinates, w2c (V, 3, 4). Returns (n, 3) (NaN where degenerate)."""
    a = np.concatenate([rays[..., :1] * w2c[None, :, 2] - w2c[None, :, 0],
                        rays[..., 1:] * w2c[None, :, 2] - w2c[None, :, 1]], axis=1)    # (n, 2V, 4)
    a *= np.concatenate([use, use], axis=1)[..., None]
    h = np.linalg.eigh(np.swapaxes(a, 1, 2) @ a)[1][:, :, 0]   # least squares: A^T A's smallest vector
    with np.errstate(divide="ignore", invalid="ignore"):
        x = h[:, :3] / h[:, 3:]
    return np.where(np.abs(h[:, 3:]) > 1e-12, x, np.nan)


def _errors(x: np.ndarray, w2c: np.ndarray, fx, fy, cx, cy, uv: np.ndarray) -> np.ndarray:
    """Pixel errors (n, V) of points x (n, 3) in each view (per-view intrinsics arrays); inf behind it."""
    c = np.einsum("vij,nj->nvi", w2c[:, :, :3], x) + w2c[None, :, :, 3]
    front = c[..., 2] > 1e-6
    z = np.where(front, c[..., 2], 1.0)
    err = np.hypot(fx * c[..., 0] / z + cx - uv[..., 0], fy * c[..., 1] / z + cy - uv[..., 1])
    return np.where(front, err, np.inf)


def triangulate(uv: np.ndarray, xyz: np.ndarray, desc: np.ndarray, pose_c2w: np.ndarray, k: Intrinsics,
                views) -> tuple[np.ndarray, int]:
    """A frame's keypoint world points (n, 3) float32, triangulated across ``views`` (stored frames
    with keypoints) where that is sound, depth-lifted ``xyz`` elsewhere; and how many were
    triangulated. ``uv``: the keypoints' pixels, ``k`` the frame's intrinsics (backbone resolution)."""
    xyz = np.asarray(xyz, np.float64)
    views = [v for v in views if v.kp_xyz is not None and len(v.kp_xyz)]
    n = len(xyz)
    if n == 0 or not views:
        return xyz.astype(np.float32), 0
    centre = pose_c2w[:3, 3]
    poses = [pose_c2w] + [np.asarray(v.pose, np.float64) for v in views]
    ks = [k] + [v.intrinsics for v in views]
    w2c = np.stack([invert_pose(p)[:3] for p in poses])
    w2c[:, :, 3] += w2c[:, :, :3] @ centre         # world shifted to this camera: better conditioned
    obs = np.full((n, len(poses), 2), np.nan)
    obs[:, 0] = uv
    predicted = []
    for j in range(1, len(poses)):
        u, vv, front = project_elementwise(xyz, invert_pose(poses[j]), ks[j])
        predicted.append(np.where(front[:, None], np.stack([u, vv], axis=1), np.nan))
    theirs_uv = [view_pixels(v) for v in views]
    q_image = np.repeat(np.arange(len(views)), [len(t) for t in theirs_uv])
    theirs_uv = np.concatenate(theirs_uv)
    theirs, mine = disc_matches_per_image(theirs_uv, np.concatenate([v.kp_desc for v in views]),
                                          q_image, np.concatenate(predicted), np.tile(desc, (len(views), 1)),
                                          np.repeat(np.arange(len(views)), n), MATCH_RADIUS_PX, MATCH_RATIO)
    obs[mine % n, 1 + mine // n] = theirs_uv[theirs]   # every neighbour's matches at once
    seen = np.isfinite(obs[:, 1:, 0]).any(axis=1)
    if not seen.any():
        return xyz.astype(np.float32), 0
    idx = np.flatnonzero(seen)
    o = obs[idx]
    use = np.isfinite(o[..., 0])
    fx, fy, cx, cy = np.array([[q.fx, q.fy, q.cx, q.cy] for q in ks]).T
    o = np.nan_to_num(o)
    rays = np.stack([(o[..., 0] - cx) / fx, (o[..., 1] - cy) / fy], axis=-1)
    x = _solve(rays, w2c, use)
    use &= _errors(np.nan_to_num(x), w2c, fx, fy, cx, cy, o) <= DROP_PX
    x = _solve(rays, w2c, use)
    err = _errors(np.nan_to_num(x), w2c, fx, fy, cx, cy, o)
    ok = np.isfinite(x).all(axis=1) & use[:, 0] & (use.sum(axis=1) >= 2)
    ok &= np.where(use, err, 0.0).max(axis=1) <= MAX_PX
    centres = np.stack([p[:3, 3] for p in poses]) - centre                      # (V, 3), shifted world
    r = np.nan_to_num(x)[:, None, :] - centres[None]
    r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-12)
    cos_to_own = np.where(use, (r * r[:, :1]).sum(axis=-1), 1.0)
    ok &= cos_to_own.min(axis=1) <= np.cos(np.radians(MIN_RAY_DEG))
    depth_range = np.linalg.norm(xyz[idx] - centre, axis=1)
    ok &= np.abs(np.linalg.norm(np.nan_to_num(x), axis=1) / np.maximum(depth_range, 1e-9) - 1) <= MAX_DEPTH_CHANGE
    out = xyz.copy()
    out[idx[ok]] = x[ok] + centre
    return out.astype(np.float32), int(ok.sum())
