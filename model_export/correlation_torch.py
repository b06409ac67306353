"""Torch twin of ``pipeline/correlation.py``, used in training (batched on the device of the heads).

Same definitions, same candidate order, same de-duplication; ``tests/test_correlation_parity.py``
compares the two volumes on the same inputs. Kept as a faithful port (not shared code) because the
service must not import torch and training wants tensors on whatever device it runs.
"""
from __future__ import annotations

import torch

from pipeline.camera import invert_pose
from pipeline.correlation import TOP_K, _PRESELECT, level_intrinsics, normaliser

_BIG = 4_000_001
_OFF = 2_000_000


def _t(a, dtype=torch.float32, device="cpu"):
    return torch.as_tensor(a, dtype=dtype, device=device)


def _transform(p, t):
    """Like pipeline.camera.transform: computed in the points' dtype (float32), as numpy does."""
    t = t.to(p.dtype)
    return p @ t[:3, :3].T + t[:3, 3]


def _transform_elementwise(pts, t):
    x, y, z = (pts[..., i].double() for i in range(3))
    return [float(t[i, 0]) * x + float(t[i, 1]) * y + float(t[i, 2]) * z + float(t[i, 3]) for i in range(3)]


def _project_elementwise(pts, t, k):
    """As pipeline.camera.project_elementwise: float64, one elementwise operation at a time."""
    c = _transform_elementwise(pts, t)
    ok = torch.isfinite(c[2]) & (c[2] > 1e-6)
    zs = torch.where(ok, c[2], torch.ones_like(c[2]))
    u = k.fx * torch.where(ok, c[0], torch.zeros_like(zs)) / zs + k.cx
    v = k.fy * torch.where(ok, c[1], torch.zeros_like(zs)) / zs + k.cy
    return u, v, ok


def _pixel_keys(pts, world_to_ref, k):
    u, v, ok = _project_elementwise(pts, world_to_ref, k)
    u = torch.clamp(torch.round(u), -1e6, 1e6).long()
    v = torch.clamp(torch.round(v), -1e6, 1e6).long()
    keys = (v + _OFF) * _BIG + (u + _OFF)
    uniq = -1 - torch.arange(keys.numel(), device=pts.device).reshape(keys.shape)
    return torch.where(ok, keys, uniq)


def select_top_k(corr, keys, k=TOP_K, sort=True):
    """The numpy ``select_top_k``'s twin; ``sort=False`` returns the same K in storage order."""
    p, m = corr.shape
    if keys.dim() == 1:
        keys = keys.expand(p, m)
    if m < k:
        corr = torch.cat([corr, torch.full((p, k - m), -torch.inf, device=corr.device)], 1)
        pad = -10 ** 15 - torch.arange(k - m, device=corr.device)
        keys = torch.cat([keys, pad.expand(p, k - m)], 1)
        m = k
    t = min(m, _PRESELECT * k)
    c, idx = torch.topk(corr, t, dim=1, sorted=True)   # ties are measure-zero for real correlations
    kk = torch.gather(keys, 1, idx)
    earlier = torch.tril(torch.ones(t, t, dtype=torch.bool, device=corr.device), -1)
    dup = ((kk[:, :, None] == kk[:, None, :]) & earlier).any(2) | ~torch.isfinite(c)
    keep = torch.sort(dup.to(torch.uint8), dim=1, stable=True)[1][:, :k]
    sel, valid = torch.gather(idx, 1, keep), ~torch.gather(dup, 1, keep)
    if not sort:
        order = torch.sort(torch.where(valid, sel, torch.iinfo(torch.int64).max), dim=1, stable=True)[1]
        sel, valid = torch.gather(sel, 1, order), torch.gather(valid, 1, order)
    return sel, valid


def coarse_volume(query, views, world_to_ref, k=TOP_K, device="cpu", sort=True):
    """query (h, w, C) numpy/tensor; views: SceneViews (numpy). Returns (corr, coords, valid, norm)."""
    q = _t(query, device=device)
    h, w, c = q.shape
    w2r = _t(world_to_ref, torch.float64, device)
    feats = torch.cat([_t(v.feats[0], device=device).reshape(-1, c) for v in views])
    xyz = torch.cat([_t(v.xyz[0], device=device).reshape(-1, 3) for v in views])
    ok = torch.isfinite(xyz[:, 0])
    keys = _pixel_keys(xyz[ok], world_to_ref, level_intrinsics(views[0].intrinsics, 0))
    feats, xyz = feats[ok], _transform(xyz[ok], w2r)
    norm = normaliser(views, 0, world_to_ref)
    corr = q.reshape(-1, c) @ feats.T
    sel, valid = select_top_k(corr, keys, k, sort)
    sel = sel.clamp(max=max(len(feats) - 1, 0))
    cand = (xyz[sel] - _t(norm.mean, device=device)) / norm.scale
    cand = torch.where(valid[..., None], cand, torch.zeros_like(cand))
    corr_k = torch.where(valid, torch.gather(corr, 1, sel), torch.zeros_like(sel, dtype=torch.float32))
    return corr_k.reshape(h, w, k), cand.reshape(h, w, k, 3), valid.reshape(h, w, k), norm


def fine_volume(query, views, world_to_ref, level, prev_ref, window=7, k=TOP_K, device="cpu", sort=True):
    """Level >= 1; ``prev_ref`` (h/2, w/2, 3) estimate of the level above, reference frame."""
    q = _t(query, device=device)
    h, w, c = q.shape
    prev = _t(prev_ref, device=device)
    ph, pw = prev.shape[:2]
    r = window // 2
    rng = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(rng, rng, indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    w2r = _t(world_to_ref, torch.float64, device)
    prev_world = torch.stack(_transform_elementwise(prev.reshape(-1, 3), invert_pose(world_to_ref)), -1)
    hs, ws = views[0].xyz[level].shape[:2]
    flat, inside_all = [], []
    for n, v in enumerate(views):
        u, v_, front = _project_elementwise(prev_world, invert_pose(v.pose), level_intrinsics(v.intrinsics, level))
        cu, cv = torch.round(u), torch.round(v_)
        cu = torch.nan_to_num(cu, nan=-10.0 * ws).clamp(-10 * ws, 10 * ws).long()
        cv = torch.nan_to_num(cv, nan=-10.0 * hs).clamp(-10 * hs, 10 * hs).long()
        iy, ix = cv[:, None] + dy, cu[:, None] + dx
        inside = (iy >= 0) & (iy < hs) & (ix >= 0) & (ix < ws) & front[:, None]
        flat.append(n * hs * ws + torch.where(inside, iy * ws + ix, torch.zeros_like(iy)))
        inside_all.append(inside)
    flat = torch.cat(flat, 1)
    inside = torch.cat(inside_all, 1)
    feats = torch.cat([_t(v.feats[level], device=device).reshape(-1, c) for v in views])
    xyz = torch.cat([_t(v.xyz[level], device=device).reshape(-1, 3) for v in views])
    gx = xyz[flat]
    exists = inside & torch.isfinite(gx[..., 0])
    gx_ref = _transform(gx, w2r)
    gf = feats[flat]
    children = q.reshape(ph, 2, pw, 2, c).permute(0, 2, 1, 3, 4).reshape(ph * pw, 4, c)
    corr = torch.matmul(children, gf.transpose(1, 2))
    corr = torch.where(exists[:, None, :], corr, torch.full_like(corr, -torch.inf)).reshape(ph * pw * 4, -1)
    keys = _pixel_keys(gx, world_to_ref, level_intrinsics(views[0].intrinsics, level))
    uniq = -1 - torch.arange(keys.numel(), device=device).reshape(keys.shape)
    keys = torch.where(exists, keys, uniq).repeat_interleave(4, 0)
    sel, valid = select_top_k(corr, keys, k, sort)
    norm = normaliser(views, level, world_to_ref)
    parent = torch.arange(ph * pw, device=device).repeat_interleave(4)
    cand = gx_ref[parent[:, None], sel]
    prev_rep = prev.reshape(-1, 3)[parent]
    cand = torch.where(valid[..., None], (cand - prev_rep[:, None, :]) / norm.rel_scale, torch.zeros_like(cand))
    corr_k = torch.where(valid, torch.gather(corr, 1, sel), torch.zeros_like(sel, dtype=torch.float32))

    def raster(a):
        return a.reshape(ph, pw, 2, 2, *a.shape[1:]).transpose(1, 2).reshape(h, w, *a.shape[1:])

    return raster(corr_k), raster(cand), raster(valid), norm
