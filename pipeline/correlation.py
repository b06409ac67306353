"""The numpy stage between the backbone and the heads: cosine correlation, coarse to fine, top-K.

For each query cell this builds DSM's *cost-coordinate volume*: the K best-correlated scene
candidates (correlation value + 3D coordinate), sorted, with duplicates of the same 3D point seen
from several retrieved frames removed.

* Coarsest level: every query cell against every valid cell of the N retrieved frames.
* Finer levels: the estimate of the level above is upsampled (nearest: each coarse cell's four
  children share it, so the scene window is gathered once per parent), projected into every
  retrieved frame, and the d x d window around that projection is correlated.
* Coordinates live in the camera frame of the first retrieved frame (the *reference*), centred by
  the mean of all retrieved scene points of the level and divided by one scalar: their standard
  deviation at the coarsest level (absolute coordinates); at finer levels candidates are relative to
  the upsampled estimate and divided by ``std / 2**level`` so that a window's spread stays O(1).
* De-duplication: a candidate whose 3D point projects to the same rounded pixel of the reference
  camera (at that level) as a better-ranked one is dropped, as in the reference implementation.

The torch twin used in training (``model_export/correlation_torch.py``) must produce the same
volume; ``tests/test_correlation_parity.py`` checks that.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, invert_pose, project_elementwise, transform, transform_elementwise
from .features import STRIDES

TOP_K = 16
_PRESELECT = 3          # candidates kept before de-duplication, as a multiple of K


@dataclass
class SceneView:
    """One retrieved scene frame, as the store keeps it (computed once, at registration)."""

    feats: list[np.ndarray]     # per level (h, w, 64), L2-normalised (float16 on disk)
    xyz: list[np.ndarray]       # per level (h, w, 3) world metres, NaN = no depth
    pose: np.ndarray            # (4, 4) camera-to-world
    intrinsics: Intrinsics      # at the backbone resolution
    frame_id: int = -1
    kp_xyz: np.ndarray | None = None    # (n, 3) world points of the sparse keypoints (method=sparse)
    kp_desc: np.ndarray | None = None   # (n, 128) uint8 RootSIFT


@dataclass
class Temporal:
    """The previous frame of a video sequence, for DSM's temporal correlation: its query features and
    its *estimated* pose. ``alpha`` = min(s + 0.4, 1), s = its mean Net_conf confidence."""

    feats: list[np.ndarray]     # per level (h, w, 64) float32, L2-normalised
    pose: np.ndarray            # estimated camera-to-world
    intrinsics: Intrinsics      # at the backbone resolution
    alpha: float


def temporal_fusion(feats: np.ndarray, pts_world: np.ndarray, temporal: Temporal, level: int) -> np.ndarray:
    """Scene features fused with the previous frame's, so that for any query feature q
    ``q . fused = alpha * Corr_scene + (1 - alpha) * Corr_temporal``: each scene cell's world point is
    projected into the previous frame with its estimated pose and the previous frame's feature there
    is blended in. Correlation is linear in the scene feature, so fusing the N frames' cells once is
    exact and costs one projection per scene cell, instead of one per (query cell, candidate).
    Cells that project outside the previous frame (or have no depth) keep their scene feature: no
    evidence either way, rather than a penalty.

    ``feats`` (..., C) and ``pts_world`` (..., 3) of the same scene cells."""
    fp = temporal.feats[level]
    hp, wp, c = fp.shape
    u, v, front = project_elementwise(pts_world, invert_pose(temporal.pose), level_intrinsics(temporal.intrinsics, level))
    iu, iv = np.rint(u), np.rint(v)
    seen = front & (iu >= 0) & (iu < wp) & (iv >= 0) & (iv < hp) & np.isfinite(u) & np.isfinite(v)
    idx = np.where(seen, np.nan_to_num(iv, nan=0).astype(np.int64) * wp + np.nan_to_num(iu, nan=0).astype(np.int64), 0)
    a = temporal.alpha
    fused = a * feats + (1 - a) * fp.reshape(-1, c)[idx]
    return np.where(seen[..., None], fused, feats).astype(np.float32)


@dataclass
class Normaliser:
    """Maps reference-frame metres to the heads' normalised units at one level."""

    mean: np.ndarray            # (3,)
    scale: float                # absolute coordinates: (X - mean) / scale
    rel_scale: float            # relative coordinates at finer levels: (X - prev) / rel_scale


@dataclass
class CostVolume:
    corr: np.ndarray            # (h, w, K) float32, 0 where no candidate
    coords: np.ndarray          # (h, w, K, 3) float32 normalised (absolute at level 0, else relative)
    valid: np.ndarray           # (h, w, K) bool
    norm: Normaliser
    level: int


def level_intrinsics(k: Intrinsics, level: int) -> Intrinsics:
    s = 1.0 / STRIDES[level]
    return k.scaled(s, s)


def normaliser(views: list[SceneView], level: int, world_to_ref: np.ndarray) -> Normaliser:
    pts = np.concatenate([v.xyz[level].reshape(-1, 3) for v in views])
    pts = transform(pts[np.isfinite(pts[:, 0])].astype(np.float64), world_to_ref)
    if len(pts) == 0:
        return Normaliser(np.zeros(3), 1.0, 1.0 / 2 ** level)
    mean = pts.mean(axis=0)
    std = float(np.sqrt(((pts - mean) ** 2).sum(axis=1).mean() / 3.0))
    std = max(std, 1e-3)
    return Normaliser(mean.astype(np.float32), std, std / 2 ** level)


def _pixel_keys(pts_world: np.ndarray, world_to_ref: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Integer key of the rounded reference-camera pixel of each world point; unique negative keys for
    points that cannot be projected, so they are never merged."""
    u, v, ok = project_elementwise(pts_world, world_to_ref, k)
    u = np.clip(np.rint(u), -1e6, 1e6).astype(np.int64)
    v = np.clip(np.rint(v), -1e6, 1e6).astype(np.int64)
    keys = (v + 2_000_000) * 4_000_001 + (u + 2_000_000)
    return np.where(ok, keys, -1 - np.arange(keys.size).reshape(keys.shape))


def select_top_k(corr: np.ndarray, keys: np.ndarray, k: int = TOP_K, sort: bool = True):
    """Indices (P, k) of the k best distinct candidates per row of ``corr`` (P, M), best first, and
    their validity. ``corr`` is -inf where a candidate does not exist; ``keys`` is (M,) or (P, M).

    With ``sort=False`` (the paper's ablation) the same k candidates are returned in their storage
    order (scene frame, then pixel) instead of best first."""
    p, m = corr.shape
    if keys.ndim == 1:
        keys = np.broadcast_to(keys, (p, m))
    if m < k:  # tiny scenes: pad with non-existent candidates
        corr = np.concatenate([corr, np.full((p, k - m), -np.inf, corr.dtype)], axis=1)
        keys = np.concatenate([keys, -10 ** 15 - np.arange(k - m) - np.zeros((p, 1), np.int64)], axis=1)
        m = k
    t = min(m, _PRESELECT * k)
    idx = np.argpartition(-corr, t - 1, axis=1)[:, :t] if t < m else np.broadcast_to(np.arange(m), (p, m))
    c = np.take_along_axis(corr, idx, axis=1)
    order = np.argsort(-c, axis=1, kind="stable")
    idx = np.take_along_axis(idx, order, axis=1)
    c = np.take_along_axis(c, order, axis=1)
    kk = np.take_along_axis(keys, idx, axis=1)
    earlier = np.tri(t, t, -1, dtype=bool)          # earlier[j, i] = i < j
    dup = ((kk[:, :, None] == kk[:, None, :]) & earlier).any(axis=2) | ~np.isfinite(c)
    keep = np.argsort(dup, axis=1, kind="stable")[:, :k]
    sel, valid = np.take_along_axis(idx, keep, axis=1), ~np.take_along_axis(dup, keep, axis=1)
    if not sort:  # the same K candidates, in storage order: what the sorting contributes, isolated
        order = np.argsort(np.where(valid, sel, np.iinfo(np.int64).max), axis=1, kind="stable")
        sel, valid = np.take_along_axis(sel, order, axis=1), np.take_along_axis(valid, order, axis=1)
    return sel, valid


def _gather(corr, cand_corr_idx, cand_xyz, valid, shape, k):
    corr_k = np.where(valid, np.take_along_axis(corr, cand_corr_idx, axis=1), 0.0).astype(np.float32)
    return corr_k.reshape(*shape, k), cand_xyz.reshape(*shape, k, 3), valid.reshape(*shape, k)


def coarse_volume(query: np.ndarray, views: list[SceneView], world_to_ref: np.ndarray,
                  k: int = TOP_K, sort: bool = True) -> CostVolume:
    """Level 0: every query cell against every valid scene cell of the retrieved frames."""
    h, w, c = query.shape
    feats = np.concatenate([v.feats[0].reshape(-1, c) for v in views]).astype(np.float32)
    xyz = np.concatenate([v.xyz[0].reshape(-1, 3) for v in views])
    ok = np.isfinite(xyz[:, 0])
    keys = _pixel_keys(xyz[ok], world_to_ref, level_intrinsics(views[0].intrinsics, 0))
    feats, xyz = feats[ok], transform(xyz[ok], world_to_ref)
    norm = normaliser(views, 0, world_to_ref)
    corr = query.reshape(-1, c) @ feats.T if len(feats) else np.zeros((h * w, 0), np.float32)
    sel, valid = select_top_k(corr, keys, k, sort)
    if len(feats) < k:
        sel = np.minimum(sel, max(len(feats) - 1, 0))
    cand = (xyz[sel] - norm.mean) / norm.scale if len(feats) else np.zeros((h * w, k, 3), np.float32)
    cand = np.where(valid[..., None], cand, 0.0).astype(np.float32)
    corr_k, coords, valid = _gather(corr if len(feats) else np.zeros((h * w, k), np.float32),
                                    sel, cand, valid, (h, w), k)
    return CostVolume(corr_k, coords, valid, norm, 0)


def window_cells(pts_world: np.ndarray, view: SceneView, level: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``window`` x ``window`` cells of ``view`` at ``level`` around the rounded projection of each
    world point (P, 3): (P, window^2) flat cell indices into that level's grid (0 where outside) and
    whether each is inside the image (and the point in front of the camera)."""
    hs, ws = view.xyz[level].shape[:2]
    r = window // 2
    dy, dx = (a.reshape(-1) for a in np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij"))
    u, v, front = project_elementwise(pts_world, invert_pose(view.pose), level_intrinsics(view.intrinsics, level))
    cu = np.clip(np.nan_to_num(np.rint(u), nan=-10 * ws), -10 * ws, 10 * ws).astype(np.int64)
    cv = np.clip(np.nan_to_num(np.rint(v), nan=-10 * hs), -10 * hs, 10 * hs).astype(np.int64)
    iy, ix = cv[:, None] + dy, cu[:, None] + dx
    inside = (iy >= 0) & (iy < hs) & (ix >= 0) & (ix < ws) & front[:, None]
    return np.where(inside, iy * ws + ix, 0), inside


def upsample(prev: np.ndarray) -> np.ndarray:
    """Nearest 2x upsampling of an (h, w, ...) map."""
    return prev.repeat(2, axis=0).repeat(2, axis=1)


def fine_volume(query: np.ndarray, views: list[SceneView], world_to_ref: np.ndarray, level: int,
                prev_ref: np.ndarray, window: int = 7, k: int = TOP_K, sort: bool = True) -> CostVolume:
    """Level >= 1: correlate each query cell with a window x window patch of every retrieved frame,
    centred on the projection of the upsampled estimate ``prev_ref`` ((h/2, w/2, 3), reference frame).
    """
    h, w, c = query.shape
    ph, pw = prev_ref.shape[:2]
    assert (2 * ph, 2 * pw) == (h, w), "prev estimate must be the level above"
    prev_world = np.stack(transform_elementwise(prev_ref.reshape(-1, 3), invert_pose(world_to_ref)), -1)
    flat_idx, ok_all = [], []
    hs, ws = views[0].xyz[level].shape[:2]
    for n, v in enumerate(views):
        idx, inside = window_cells(prev_world, v, level, window)
        flat_idx.append(n * hs * ws + idx)
        ok_all.append(inside)
    flat_idx = np.concatenate(flat_idx, axis=1)                        # (P', N d^2)
    inside = np.concatenate(ok_all, axis=1)
    feats = np.concatenate([v.feats[level].reshape(-1, c) for v in views])
    xyz = np.concatenate([v.xyz[level].reshape(-1, 3) for v in views])
    gx = xyz[flat_idx]                                                 # (P', M, 3) world
    exists = inside & np.isfinite(gx[..., 0])
    gx_ref = transform(gx, world_to_ref)
    gf = feats[flat_idx].astype(np.float32, copy=False)                # (P', M, C)
    children = query.reshape(ph, 2, pw, 2, c).transpose(0, 2, 1, 3, 4).reshape(ph * pw, 4, c)
    corr = np.matmul(children, gf.transpose(0, 2, 1))                  # (P', 4, M)
    corr = np.where(exists[:, None, :], corr, -np.inf).reshape(ph * pw * 4, -1)
    keys = _pixel_keys(gx, world_to_ref, level_intrinsics(views[0].intrinsics, level))
    keys = np.where(exists, keys, -1 - np.arange(keys.size).reshape(keys.shape))
    keys = np.repeat(keys, 4, axis=0)
    sel, valid = select_top_k(corr, keys, k, sort)
    norm = normaliser(views, level, world_to_ref)
    parent = np.repeat(np.arange(ph * pw), 4)
    cand = gx_ref[parent[:, None], sel]                                # (P, K, 3)
    prev_rep = prev_ref.reshape(-1, 3)[parent]
    cand = np.where(valid[..., None], (cand - prev_rep[:, None, :]) / norm.rel_scale, 0.0)
    corr_k = np.where(valid, np.take_along_axis(corr, sel, axis=1), 0.0).astype(np.float32)
    # rows are ordered (parent, child); put them back in raster order of this level
    raster = lambda a: a.reshape(ph, pw, 2, 2, *a.shape[1:]).swapaxes(1, 2).reshape(h, w, *a.shape[1:])
    return CostVolume(raster(corr_k), raster(cand.astype(np.float32)), raster(valid), norm, level)
