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

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, invert_pose, project_elementwise, transform, transform_elementwise
from .features import STRIDES, as_float32

TOP_K = 16
_PRESELECT = 3          # candidates kept before de-duplication, as a multiple of K
THREADS = min(2, os.cpu_count() or 1)   # blocks of the finer levels' work run in parallel
GATHER_CHUNK = 64
"""Coarse cells whose scene windows a finer level gathers and correlates at a time: at 1/8, 600 cells'
windows are 38 MB of float32 features, 64 cells' 4 MB. Gathered and multiplied chunk by chunk, they
are read back from cache, the same volume to the bit (each chunk's products are the same batched
matrix products): TUM cabinet's 1/8 volume 43 -> 34 ms a call on captured calls; with the float16
conversion of ``features.as_float32``, TUM's correlation stage 68 -> 51 ms a query
(``docs/results/speed-ab-dense-path-tum.txt``)."""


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
    kp_uv: np.ndarray | None = None     # (n, 2) their pixels in this frame (None: stored before pixels were kept)
    kp_lifted: np.ndarray | None = None  # (n, 3) their depth-lifted points (None: stored before they were kept)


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


def _top_columns(corr: np.ndarray, t: int) -> np.ndarray:
    """(P, t) column indices of the t largest entries of each row of ``corr`` (P, M), in column order.

    ``np.partition`` finds each row's t-th largest value and a comparison selects the columns, which
    is several times cheaper than ``np.argpartition`` (no index array to permute). Ties at that value
    go to the lowest columns (``argpartition`` picks among them arbitrarily)."""
    p, m = corr.shape
    if t >= m:
        return np.broadcast_to(np.arange(m), (p, m))
    thr = np.partition(corr, m - t, axis=1)[:, m - t:m - t + 1]     # the t-th largest of each row
    take = corr >= thr
    over = np.flatnonzero(take.sum(axis=1) > t)                    # ties at the threshold: rare
    if over.size:
        above = corr[over] > thr[over]
        tied = take[over] & ~above
        room = t - above.sum(axis=1, keepdims=True)
        take[over] = above | (tied & (np.cumsum(tied, axis=1) <= room))
    return np.flatnonzero(take).reshape(p, t) - (np.arange(p) * m)[:, None]


def _order_desc(c: np.ndarray) -> np.ndarray:
    """Per row, the positions of ``c`` (P, t) float32 sorted by value, largest first, ties in position
    order: ``np.argsort(-c, kind="stable")``, as one sort of int64 keys (the float's order-preserving
    integer image, then the position), which is 2-3x cheaper than the stable argsort."""
    bits = max(1, (c.shape[1] - 1).bit_length())
    u = (c + np.float32(0)).view(np.int32).astype(np.int64)     # + 0 turns -0.0 into +0.0
    u = np.where(u < 0, u ^ 0x7FFFFFFF, u)                        # monotone in the float's value
    return np.sort((-u << bits) | np.arange(c.shape[1]), axis=1) & ((1 << bits) - 1)


def _duplicates(kk: np.ndarray) -> np.ndarray:
    """(P, t) bool: candidate j of a row has the key of a candidate i < j of that row (rows best first).

    One sort of ``key * t + position`` per row puts equal keys side by side, the best-ranked first:
    O(t log t) per row instead of the O(t^2) comparison of every pair."""
    p, t = kk.shape
    s = np.sort(kk * t + np.arange(t), axis=1)     # keys < 1.3e13 in size (pads 1e15): no int64 overflow
    key = s // t
    dup = np.zeros((p, t), bool)
    np.put_along_axis(dup, s[:, 1:] - key[:, 1:] * t, key[:, 1:] == key[:, :-1], axis=1)
    return dup


def select_top_k(corr: np.ndarray, keys: np.ndarray, k: int = TOP_K, sort: bool = True, group: int = 1):
    """Indices (P, k) of the k best distinct candidates per row of ``corr`` (P, M), best first, and
    their validity. ``corr`` is -inf where a candidate does not exist; ``keys`` is (M,), or (P / group, M)
    where every ``group`` consecutive rows share one row of keys (the children of one coarse cell).

    With ``sort=False`` (the paper's ablation) the same k candidates are returned in their storage
    order (scene frame, then pixel) instead of best first."""
    p, m = corr.shape
    if keys.ndim == 1:
        keys = keys[None]
        group = p
    if m < k:  # tiny scenes: pad with non-existent candidates
        corr = np.concatenate([corr, np.full((p, k - m), -np.inf, corr.dtype)], axis=1)
        keys = np.concatenate([keys, -10 ** 15 - np.arange(k - m) - np.zeros((len(keys), 1), np.int64)], axis=1)
        m = k
    t = min(m, _PRESELECT * k)
    idx = _top_columns(corr, t)
    c = np.take_along_axis(corr, idx, axis=1)
    order = _order_desc(c)
    idx = np.take_along_axis(idx, order, axis=1)
    c = np.take_along_axis(c, order, axis=1)
    kk = keys[np.arange(p)[:, None] // group, idx]
    dup = _duplicates(kk) | ~np.isfinite(c)
    keep = np.sort((dup.astype(np.int64) << 32) | np.arange(t), axis=1)[:, :k] & 0xFFFFFFFF   # stable: non-dups first
    sel, valid = np.take_along_axis(idx, keep, axis=1), ~np.take_along_axis(dup, keep, axis=1)
    if not sort:  # the same K candidates, in storage order: what the sorting contributes, isolated
        order = np.argsort(np.where(valid, sel, np.iinfo(np.int64).max), axis=1, kind="stable")
        sel, valid = np.take_along_axis(sel, order, axis=1), np.take_along_axis(valid, order, axis=1)
    return sel, valid


@dataclass
class SceneLevel:
    """The N retrieved frames' cells at one level, stacked once per query and level: every lookup of
    the correlation stage is then one gather by flat cell index, and the per-cell work (the move to the
    reference frame, the de-duplication key) is done once per scene cell instead of once per
    (query cell, candidate). Row ``n * hs * ws + y * ws + x`` is cell (y, x) of frame n; the last row
    is the sentinel that every window cell outside an image points at (no depth, zero feature)."""

    feats: np.ndarray           # (n + 1, C) float32 (float16 on disk, converted once here)
    xyz_ref: np.ndarray         # (n + 1, 3) float32, reference camera frame, NaN = no depth
    keys: np.ndarray            # (n + 1,) int64 reference-pixel keys (see _pixel_keys)
    ok: np.ndarray              # (n + 1,) bool: the cell has a 3D point
    hw: tuple[int, int]         # (hs, ws) of every frame at this level

    @property
    def sentinel(self) -> int:
        return len(self.ok) - 1


def scene_level(views: list[SceneView], level: int, world_to_ref: np.ndarray) -> SceneLevel:
    hs, ws, c = views[0].feats[level].shape
    n = len(views) * hs * ws
    feats = np.zeros((n + 1, c), np.float32)
    xyz = np.full((n + 1, 3), np.nan, np.float32)
    for i, v in enumerate(views):
        feats[i * hs * ws:(i + 1) * hs * ws] = as_float32(np.asarray(v.feats[level]).reshape(-1, c))
        xyz[i * hs * ws:(i + 1) * hs * ws] = np.asarray(v.xyz[level]).reshape(-1, 3)
    ok = np.isfinite(xyz[:, 0])
    keys = _pixel_keys(xyz, world_to_ref, level_intrinsics(views[0].intrinsics, level))
    return SceneLevel(feats, transform(xyz, world_to_ref), keys, ok, (hs, ws))


def coarse_volume(query: np.ndarray, views: list[SceneView], world_to_ref: np.ndarray,
                  k: int = TOP_K, sort: bool = True) -> CostVolume:
    """Level 0: every query cell against every valid scene cell of the retrieved frames."""
    h, w, c = query.shape
    scene = scene_level(views, 0, world_to_ref)
    cells = np.flatnonzero(scene.ok)
    feats, xyz, keys = scene.feats[cells], scene.xyz_ref[cells], scene.keys[cells]
    norm = normaliser(views, 0, world_to_ref)
    corr = query.reshape(-1, c) @ feats.T if len(feats) else np.zeros((h * w, 0), np.float32)
    sel, valid = select_top_k(corr, keys, k, sort)
    if len(feats) < k:
        sel = np.minimum(sel, max(len(feats) - 1, 0))
    cand = (xyz[sel] - norm.mean) / norm.scale if len(feats) else np.zeros((h * w, k, 3), np.float32)
    cand = np.where(valid[..., None], cand, 0.0).astype(np.float32)
    corr_k = np.where(valid, np.take_along_axis(corr, sel, axis=1), 0.0).astype(np.float32) if len(feats) \
        else np.zeros((h * w, k), np.float32)
    return CostVolume(corr_k.reshape(h, w, k), cand.reshape(h, w, k, 3), valid.reshape(h, w, k), norm, 0)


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
                prev_ref: np.ndarray, window: int = 7, k: int = TOP_K, sort: bool = True,
                threads: int | None = None) -> CostVolume:
    """Level >= 1: correlate each query cell with a window x window patch of every retrieved frame,
    centred on the projection of the upsampled estimate ``prev_ref`` ((h/2, w/2, 3), reference frame).

    Each coarse cell's window is gathered once for its four children; the coarse cells are split
    into ``threads`` (default :data:`THREADS`) blocks that run in parallel (numpy releases the GIL in the gathers, the matrix
    products and the partitions), each with its own, cache-sized temporaries.
    """
    h, w, c = query.shape
    ph, pw = prev_ref.shape[:2]
    assert (2 * ph, 2 * pw) == (h, w), "prev estimate must be the level above"
    scene = scene_level(views, level, world_to_ref)
    hs, ws = scene.hw
    prev_world = np.stack(transform_elementwise(prev_ref.reshape(-1, 3), invert_pose(world_to_ref)), -1)
    cells = []
    for n, v in enumerate(views):
        idx, inside = window_cells(prev_world, v, level, window)
        cells.append(np.where(inside, n * hs * ws + idx, scene.sentinel))
    cells = np.concatenate(cells, axis=1)                               # (P', N d^2) rows of scene.*
    children = query.reshape(ph, 2, pw, 2, c).transpose(0, 2, 1, 3, 4).reshape(ph * pw, 4, c)
    norm = normaliser(views, level, world_to_ref)
    prev_flat = prev_ref.reshape(-1, 3)

    def block(lo: int, hi: int):
        cb = cells[lo:hi]
        corr = np.empty((hi - lo, 4, cb.shape[1]), np.float32)                  # (b, 4, M)
        for a in range(lo, hi, GATHER_CHUNK):     # each chunk's windows gathered while they fit in cache
            b = min(a + GATHER_CHUNK, hi)
            np.matmul(children[a:b], np.take(scene.feats, cells[a:b], axis=0).transpose(0, 2, 1),
                      out=corr[a - lo:b - lo])
        corr = np.where(scene.ok[cb][:, None, :], corr, -np.inf).reshape(4 * (hi - lo), -1)
        sel, valid = select_top_k(corr, scene.keys[cb], k, sort, group=4)
        parent = np.arange(4 * (hi - lo)) // 4
        cand = scene.xyz_ref[cb[parent[:, None], sel]]                   # (4b, K, 3)
        cand = np.where(valid[..., None], (cand - prev_flat[lo + parent][:, None, :]) / norm.rel_scale, 0.0)
        corr_k = np.where(valid, np.take_along_axis(corr, sel, axis=1), 0.0)
        return corr_k.astype(np.float32), cand.astype(np.float32), valid

    parts = _blocks(block, ph * pw, THREADS if threads is None else threads)
    corr_k, cand, valid = (np.concatenate([p[i] for p in parts]) for i in range(3))
    # rows are ordered (parent, child); put them back in raster order of this level
    raster = lambda a: a.reshape(ph, pw, 2, 2, *a.shape[1:]).swapaxes(1, 2).reshape(h, w, *a.shape[1:])
    return CostVolume(raster(corr_k), raster(cand), raster(valid), norm, level)


def _blocks(fn, n: int, threads: int) -> list:
    """``fn(lo, hi)`` over ``threads`` contiguous blocks of range(n), in order."""
    bounds = np.linspace(0, n, max(1, min(threads, n)) + 1).astype(int)
    spans = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
    if len(spans) == 1:
        return [fn(*spans[0])]
    futures = [_pool().submit(fn, a, b) for a, b in spans[1:]]
    return [fn(*spans[0])] + [f.result() for f in futures]


@functools.lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix="correlation")
