"""The sparse peer: SIFT keypoints matched mutually to each retrieved frame, lifted to 3D with that
frame's depth and pose, then the same PnP. Both a fallback users can choose (``method=sparse``) and
the baseline the dense method is measured against.

RootSIFT (Hellinger-normalised SIFT) on the image at the backbone resolution: on the kitchen a
quick study put SIFT within 1 % of XFeat + mutual matching at a third of the time (REFERENCE_NOTES).
Descriptors are stored as uint8 (x 512 after the square root), 2000 keypoints at most per frame.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics, invert_pose, project_elementwise, transform
from .features import INPUT_HW, to_model_resolution
from .pnp import no_correspondences

MAX_KEYPOINTS = 2000


KEYPOINT_KINDS = {"sift": 128, "aliked": 64}
"""A scene's keypoint layer, chosen when it is created, and its descriptors' length. ``sift`` (the
default): OpenCV's RootSIFT, the fast one. ``aliked``: ALIKED-t16's learned keypoints
(:mod:`pipeline.aliked`), more precise across viewpoint gaps, at about twice SIFT's CPU. A scene's
frames and its queries use the same layer: their descriptors match only each other's."""
DEFAULT_KEYPOINTS = "sift"


@dataclass
class Keypoints:
    xy: np.ndarray          # (n, 2) float32 pixels at the backbone resolution
    desc: np.ndarray        # (n, D) uint8: RootSIFT (D = 128) or ALIKED's unit descriptors (D = 64)


_local = threading.local()


def _detector():
    """One SIFT object per thread: OpenCV does not promise a shared one is thread-safe."""
    if not hasattr(_local, "sift"):
        _local.sift = cv2.SIFT_create(nfeatures=MAX_KEYPOINTS)
    return _local.sift


# SIFT is most of a frame's CPU at registration and a large part of a query's; OpenCV releases the
# GIL, so it runs here beside the backbone and the correlation. One pool for the process, a worker per
# core, shared by registrations and queries so that concurrent ones do not queue behind each other.
_BACKGROUND = ThreadPoolExecutor(max_workers=os.cpu_count() or 2, thread_name_prefix="sift")


def in_background(fn, *args) -> Future:
    """``fn(*args)`` (SIFT work) on the process's keypoint threads."""
    return _BACKGROUND.submit(fn, *args)


def extract(rgb: np.ndarray, k: Intrinsics, kind: str = DEFAULT_KEYPOINTS) -> tuple[Keypoints, Intrinsics]:
    """The image's keypoints of the layer ``kind`` (:data:`KEYPOINT_KINDS`), at the backbone resolution."""
    rgb, k = to_model_resolution(rgb, k)
    if kind == "aliked":
        from . import aliked
        return aliked.extract(rgb), k
    if kind != "sift":
        raise ValueError(f"unknown keypoint layer {kind!r}")
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    kps, desc = _detector().detectAndCompute(gray, None)
    if desc is None or not kps:
        return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)), k
    desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-6)
    desc = np.clip(np.sqrt(desc) * 512, 0, 255).astype(np.uint8)
    xy = cv2.KeyPoint_convert(kps).reshape(-1, 2)     # the same float32 pixels, without a Python loop
    return Keypoints(xy, desc), k


LIFT_MIN_VALID = 5      # of the 3x3 depth pixels around a keypoint
LIFT_MAX_SPREAD = 0.05  # (max - min) / median of those: more is a depth edge, where no depth is the point's


def lift(kp: Keypoints, depth_m: np.ndarray, k_model: Intrinsics, pose_c2w: np.ndarray):
    """World points (m, 3) of the keypoints that have depth, their descriptors and their pixels
    (:func:`camera_points`)."""
    ok, pts = camera_points(kp, depth_m, k_model)
    return transform(pts, pose_c2w), kp.desc[ok], kp.xy[ok]


def camera_points(kp: Keypoints, depth_m: np.ndarray, k_model: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Which keypoints have depth (n,) and their camera-frame points (m, 3).

    The depth is the median of the valid pixels of the 3x3 window around the keypoint; a keypoint whose
    window straddles a depth edge (spread beyond ``LIFT_MAX_SPREAD``) or has fewer than
    ``LIFT_MIN_VALID`` valid pixels is dropped: a corner keypoint lifted with the background's depth
    is an outlier PnP must fight, and a single Kinect pixel is noisier than nine.

    ``depth_m`` is at the uploaded image's resolution (any size); keypoints and ``k_model`` are at the
    backbone resolution."""
    h, w = depth_m.shape
    th, tw = INPUT_HW
    u = np.rint((kp.xy[:, 0] + 0.5) * w / tw - 0.5).astype(int)
    v = np.rint((kp.xy[:, 1] + 0.5) * h / th - 0.5).astype(int)
    inside = (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
    du, dv = np.meshgrid(np.arange(-1, 2), np.arange(-1, 2))
    win = depth_m[np.clip(v[:, None] + dv.reshape(-1), 0, h - 1), np.clip(u[:, None] + du.reshape(-1), 0, w - 1)]
    win = np.where(np.isfinite(win) & (win > 0), win, np.nan).astype(np.float32)
    n_valid = np.isfinite(win).sum(axis=1)
    ok = inside & (n_valid >= LIFT_MIN_VALID)
    z = np.zeros(len(u), np.float32)
    if ok.any():
        sub = win[ok]
        med = np.nanmedian(sub, axis=1)
        spread = (np.nanmax(sub, axis=1) - np.nanmin(sub, axis=1)) / med
        z[ok] = np.where(spread <= LIFT_MAX_SPREAD, med, 0)
    ok &= z > 0
    x = (kp.xy[ok, 0] - k_model.cx) / k_model.fx * z[ok]
    y = (kp.xy[ok, 1] - k_model.cy) / k_model.fy * z[ok]
    return ok, np.stack([x, y, z[ok]], axis=1).astype(np.float32)


def mutual_matches(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, 2) index pairs that are each other's nearest neighbour (L2 on RootSIFT)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    m = matcher.match(a.astype(np.float32), b.astype(np.float32))
    return np.array([(x.queryIdx, x.trainIdx) for x in m], int).reshape(-1, 2)


DENSE_GRID_CELLS = 1 << 18
"""Up to this many grid cells (512 x 512 radii), :func:`pairs_within` finds each cell's
points in a table instead of by binary searches (its time in 60 kitchen frames' triangulation
0.41 -> 0.24 s)."""


def pairs_within(a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) with ``|a[i] - b[j]| < radius`` (2D points; NaN rows never pair), found
    through a grid of ``radius``-sized cells: only the 3x3 cells around each point of the smaller set
    are looked up among the other's, so the cost grows with the pairs found instead of with
    ``len(a) * len(b)`` (the full matrix was most of the refinement)."""
    ok_a, ok_b = np.isfinite(a).all(axis=1), np.isfinite(b).all(axis=1)
    if not ok_a.any() or not ok_b.any():
        return np.zeros(0, int), np.zeros(0, int)
    if ok_b.sum() < ok_a.sum():      # one binary search per cell around each point: from the fewer
        j, i = pairs_within(b, a, radius)
        return i, j
    rows, cols = np.flatnonzero(ok_a), np.flatnonzero(ok_b)
    ga = np.floor(a[rows] / radius).astype(np.int64)
    gb = np.floor(b[cols] / radius).astype(np.int64)
    lo_x = min(ga[:, 0].min(), gb[:, 0].min()) - 1
    lo_y = min(ga[:, 1].min(), gb[:, 1].min()) - 1
    width = max(ga[:, 0].max(), gb[:, 0].max()) - lo_x + 2
    kb = (gb[:, 1] - lo_y) * width + (gb[:, 0] - lo_x)
    order = np.argsort(kb, kind="stable")
    ka = (ga[:, 1] - lo_y) * width + (ga[:, 0] - lo_x)
    offsets = (np.arange(-1, 2)[:, None] * width + np.arange(-1, 2)[None, :]).reshape(-1, 1)
    keys = (ka[None, :] + offsets).reshape(-1)          # the 3x3 cells around every point, in one search
    cells = width * (max(ga[:, 1].max(), gb[:, 1].max()) - lo_y + 2)
    if cells <= DENSE_GRID_CELLS:       # where each cell's run starts, read off a table
        count = np.bincount(kb, minlength=cells)
        lo, n = (np.cumsum(count) - count)[keys], count[keys]
    else:                               # points far apart (a wild prediction): a binary search each
        sorted_kb = kb[order]
        lo = np.searchsorted(sorted_kb, keys, "left")
        n = np.searchsorted(sorted_kb, keys, "right") - lo
    if not n.any():
        return np.zeros(0, int), np.zeros(0, int)
    ia = np.repeat(np.tile(rows, len(offsets)), n)
    start = np.repeat(lo - np.cumsum(n) + n, n)          # each run's first position, repeated
    ib = cols[order[start + np.arange(n.sum())]]
    dx, dy = a[ia, 0] - b[ib, 0], a[ia, 1] - b[ib, 1]
    near = dx * dx + dy * dy < radius ** 2          # 7x einsum's speed on two columns, the same sums
    return ia[near], ib[near]


def disc_matches(q_xy: np.ndarray, q_desc: np.ndarray, s_uv: np.ndarray, s_desc: np.ndarray, radius_px: float,
                 ratio: float, s_group: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (query keypoint, scene keypoint) that are each other's best RootSIFT match among the
    keypoints within ``radius_px`` of each other (``s_uv``: where the scene keypoints are predicted
    in the query; NaN = not predicted), the query keypoint's best clearly better than its second best
    (``ratio`` on the distances; a keypoint with a single candidate passes). ``s_group`` (one small
    int per scene keypoint, e.g. its frame) makes each group a separate scene: a query keypoint gets
    a best match in each, ordered by group, then query keypoint."""
    qi, si, d = disc_candidates(q_xy, q_desc, s_uv, s_desc, radius_px)
    return best_mutual(qi, si, d, len(q_xy), len(s_uv), ratio, s_group)[:2]


def disc_matches_per_image(q_xy: np.ndarray, q_desc: np.ndarray, q_image: np.ndarray, s_uv: np.ndarray,
                           s_desc: np.ndarray, s_image: np.ndarray, radius_px: float,
                           ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`disc_matches` in many images at once: the query keypoints of image ``q_image[i]`` matched
    only to the scene keypoints predicted in that image (``s_image``), the same pairs, to the bit, as
    one call per image made in image order.

    Why: triangulation matches a frame against up to 12 neighbours, and one call per neighbour was some
    700 numpy calls on a few thousand elements a frame, each holding the GIL (the two-sided pass gained
    nothing from a second thread; now it does, docs/history/speed.md). Here the images are stacked in
    bands of the plane, far enough apart that no disc reaches the next band, so one pair search and
    one choice serve them all; whether a pair is within ``radius_px`` is then decided on the unshifted
    pixels, as :func:`pairs_within` decides it."""
    if len(q_xy) == 0 or len(s_uv) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    lo, hi = q_xy.min(axis=0) - radius_px, q_xy.max(axis=0) + radius_px
    pitch = hi[1] - lo[1] + 2 * radius_px
    reach = np.isfinite(s_uv).all(axis=1) & (s_uv >= lo).all(axis=1) & (s_uv <= hi).all(axis=1)
    banded = np.where(reach[:, None], s_uv + np.stack([np.zeros(len(s_uv)), pitch * s_image], axis=1), np.nan)
    q_banded = q_xy + np.stack([np.zeros(len(q_xy)), pitch * q_image], axis=1)
    si, qi = pairs_within(banded, q_banded, radius_px * (1 + 1e-6))
    dx, dy = s_uv[si, 0] - q_xy[qi, 0], s_uv[si, 1] - q_xy[qi, 1]
    near = dx * dx + dy * dy < radius_px ** 2
    qi, si = qi[near], si[near]
    return best_mutual(qi, si, descriptor_distances(q_desc, qi, s_desc, si), len(q_xy), len(s_uv), ratio)[:2]


def disc_candidates(q_xy: np.ndarray, q_desc: np.ndarray, s_uv: np.ndarray, s_desc: np.ndarray,
                    radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs :func:`disc_matches` chooses among: (query keypoint, scene keypoint, RootSIFT distance)
    of every pair within ``radius_px``."""
    qi, si = pairs_within(s_uv, q_xy, radius_px)[::-1]
    if len(qi) == 0:
        return qi, si, np.zeros(0, np.float32)
    return qi, si, descriptor_distances(q_desc, qi, s_desc, si)


DISTANCE_CHUNK = 4096
"""Pairs per block of :func:`descriptor_distances`."""


def _distance_buffers(width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This thread's blocks for :func:`descriptor_distances` (two uint8 gathers, their float32 difference)."""
    bufs = getattr(_local, "distance_buffers", {})
    _local.distance_buffers = bufs
    if width not in bufs:
        bufs[width] = (np.empty((DISTANCE_CHUNK, width), np.uint8), np.empty((DISTANCE_CHUNK, width), np.uint8),
                       np.empty((DISTANCE_CHUNK, width), np.float32))
    return bufs[width]


def descriptor_distances(q_desc: np.ndarray, qi: np.ndarray, s_desc: np.ndarray, si: np.ndarray) -> np.ndarray:
    """L2 distances (float32) between the descriptors of the pairs (``qi``, ``si``), in blocks of
    ``DISTANCE_CHUNK`` pairs gathered into this thread's buffers: the same values as one subtraction of
    every pair's descriptors, without allocating them: a kitchen frame's triangulation has up to 55 000
    pairs, 28 MB of float32, which glibc maps and faults in afresh on a call unless an earlier one
    raised its threshold (a frame's triangulation 25.0 -> 23.3 ms at the median, 46.7 -> 40.1 at p90:
    docs/results/registration-batched.txt)."""
    d = np.empty(len(qi), np.float32)
    gq, gs, diff = _distance_buffers(q_desc.shape[1])
    for a in range(0, len(qi), DISTANCE_CHUNK):
        m = min(DISTANCE_CHUNK, len(qi) - a)
        np.take(q_desc, qi[a:a + m], axis=0, out=gq[:m])
        np.take(s_desc, si[a:a + m], axis=0, out=gs[:m])
        np.subtract(gq[:m], gs[:m], out=diff[:m], dtype=np.float32)
        # einsum: 7x the speed of (diff ** 2).sum(axis=1), same values
        np.sqrt(np.einsum("ij,ij->i", diff[:m], diff[:m]), out=d[a:a + m])
    return d


def best_mutual(qi: np.ndarray, si: np.ndarray, d: np.ndarray, n_query: int, n_scene: int, ratio: float,
                s_group: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`disc_matches`' choice among candidate pairs (``disc_candidates``): the chosen pairs (query
    keypoint, scene keypoint) and their descriptor distances. The result does not depend on the order of
    the pairs (a tie for a query keypoint's best fails the ratio test)."""
    if len(qi) == 0:
        return qi, si, d
    # Sorted on one int64 key, (group and) query keypoint above the distance's float32 bits (a
    # non-negative float's bits order as it does): lexsort's order to the pair, a third faster (the
    # kitchen queries' disc matchings 5.4 -> 4.0 ms a call, the same matches)
    bits = d.view(np.int32).astype(np.int64)
    key = qi if s_group is None else s_group[si].astype(np.int64) * n_query + qi
    order = np.argsort((key.astype(np.int64) << 31) | bits, kind="stable")
    qi, si, d, key, bits = qi[order], si[order], d[order], key[order], bits[order]
    first = np.r_[True, key[1:] != key[:-1]]
    starts = np.flatnonzero(first)
    second = np.full(len(starts), np.inf)
    has_second = np.r_[starts[1:], len(qi)] - starts > 1
    second[has_second] = d[starts[has_second] + 1]
    best_q, best_s, best_d = qi[starts], si[starts], d[starts]
    good = best_d < ratio * second
    # mutual: no other query keypoint in the disc is closer to this scene keypoint (each scene
    # keypoint's nearest distance is the head of its run, sorted as above)
    by_s = np.sort((si.astype(np.int64) << 31) | bits)
    s_of = by_s >> 31
    head = np.r_[True, s_of[1:] != s_of[:-1]]
    nearest_for_s = np.full(n_scene, np.inf, np.float32)
    nearest_for_s[s_of[head]] = (by_s[head] & 0x7FFFFFFF).astype(np.int32).view(np.float32)
    good &= best_d <= nearest_for_s[best_s]
    return best_q[good], best_s[good], best_d[good]


class ProjectionMatcher:
    """The query's keypoints matched to the retrieved frames' keypoints *near where a pose puts them*,
    for one query and its frames, from one pose after another (:meth:`match`).

    Why: matching the whole image (:func:`mutual_matches`) loses every keypoint whose descriptor has
    a twin elsewhere (tiles, cupboard doors); with the dense pose the candidates are a handful of
    keypoints in a small disc, so the same descriptors give more and cleaner correspondences, each at
    SIFT's sub-pixel position.

    Why one object: the frames' keypoints are concatenated once, and the last matching's candidate
    pairs are kept. A matching in a disc of radius r from a pose that moves no scene keypoint's
    projection by more than s, where r + s is under the last disc's radius, has all its candidates
    among the last ones, so it only filters them: the same matches, without the pair search and the
    descriptor distances (the keypoints' last 4 px disc after their 12 px one moves a median 0.2 px
    on the kitchen)."""

    def __init__(self, kp: Keypoints, views, k: Intrinsics):
        self.kp, self.k = kp, k
        self._kept = None            # (radius, projections, (qi, si, d)) of the last matching
        self.reused = 0              # matchings that filtered the kept candidates (tests count them)
        views = [v for v in views if v.kp_xyz is not None and len(v.kp_xyz)]
        self.empty = not views or len(kp.xy) == 0
        if self.empty:
            return
        self.xyz = np.concatenate([np.asarray(v.kp_xyz, np.float64) for v in views])
        self.desc = np.concatenate([np.asarray(v.kp_desc) for v in views])
        self.group = np.repeat(np.arange(len(views), dtype=np.int64), [len(v.kp_xyz) for v in views])

    def match(self, pose_c2w: np.ndarray, radius_px: float, ratio: float = 0.9,
              distance_gate: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Pairs that are each other's best RootSIFT match among the keypoints within ``radius_px`` of
        where ``pose_c2w`` projects each scene keypoint (in its own frame), the query keypoint's best
        clearly better than its second best (``ratio``): (pixels (m, 2), world points (m, 3)).

        ``distance_gate`` (0: off): only the pairs whose descriptor distance is under that multiple of
        the median of the chosen pairs'. Why: in a small disc a query keypoint often has one candidate,
        which passes the ratio test whatever it looks like, so where its own point was not detected in
        that frame, a neighbour's is matched instead; such pairs sit within the disc, inside any robust
        loss's threshold, and pull the pose (ICL revisit, a tuning set: 17 % of the last 4 px disc's
        pairs are over 3 px off at the true pose, and their distances are a median 1.9x the others'
        within a query, while across queries the two overlap: a fixed threshold does not separate them)."""
        if self.empty:
            return no_correspondences()
        u, v, front = project_elementwise(self.xyz, invert_pose(pose_c2w), self.k)
        uv = np.where(front[:, None], np.stack([u, v], axis=1), np.nan)
        candidates = self._within_kept(uv, radius_px)
        if candidates is None:
            candidates = disc_candidates(self.kp.xy, self.kp.desc, uv, self.desc, radius_px)
            self._kept = (radius_px, uv, candidates)
        else:
            self.reused += 1
        qi, si, d = best_mutual(*candidates, len(self.kp.xy), len(uv), ratio, self.group)
        if distance_gate > 0 and len(d):
            near = d < distance_gate * np.median(d)
            qi, si = qi[near], si[near]
        return self.kp.xy[qi].astype(np.float64), self.xyz[si]

    def _within_kept(self, uv: np.ndarray, radius_px: float):
        """The kept candidates within ``radius_px`` of ``uv``, where they hold all of those; else None."""
        if self._kept is None:
            return None
        kept_radius, kept_uv, (qi, si, d) = self._kept
        now = np.isfinite(uv[:, 0])
        if np.any(now & ~np.isfinite(kept_uv[:, 0])):
            return None
        shift = np.max(np.hypot(*(uv[now] - kept_uv[now]).T), initial=0.0)
        if not radius_px + shift < kept_radius - 1e-6:
            return None
        dx, dy = uv[si, 0] - self.kp.xy[qi, 0], uv[si, 1] - self.kp.xy[qi, 1]
        near = dx * dx + dy * dy < radius_px ** 2        # as pairs_within decides, to the bit
        return qi[near], si[near], d[near]


def matches_by_projection(kp: Keypoints, views, pose_c2w: np.ndarray, k: Intrinsics, radius_px: float,
                          ratio: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """One matching of :class:`ProjectionMatcher`: (pixels (m, 2), world points (m, 3)) over all views."""
    return ProjectionMatcher(kp, views, k).match(pose_c2w, radius_px, ratio)
