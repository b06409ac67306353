"""Coarse-to-fine dense scene-coordinate regression: the correlation stage and the heads, alternating.

One function for every method; a method is a :class:`DenseConfig` (hloc-style named configuration),
not a separate code path: ``top1`` takes the best-correlated candidate at each level, ``dsm`` lets
Net_coords regress the coordinate from the whole sorted cost-coordinate volume.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .camera import invert_pose, transform
from .correlation import TOP_K, CostVolume, SceneView, Temporal, coarse_volume, fine_volume, temporal_fusion, upsample
from .features import Pyramid, as_float32
from .heads import Heads


@dataclass(frozen=True)
class DenseConfig:
    learned: bool = True        # Net_coords (True) or top-1 candidate (False)
    head_levels: int = 3        # with learned: Net_coords on the first (coarsest) this many levels, top-1 below
    heads_from: int = 0         # ... and top-1 above this level (the paper: 0, Net_coords on every level)
    top_k: int = TOP_K
    sort: bool = True           # sorted top-K (the paper) or unsorted first-K (ablation)
    window: int = 7             # d x d window at finer levels

    def uses_heads(self, level: int) -> bool:
        """Whether Net_coords makes this level's estimate (else its top-1 candidate)."""
        return self.learned and self.heads_from <= level < self.head_levels

    def candidates(self, level: int, last: int) -> int:
        """How many sorted candidates a cell keeps at ``level`` (of levels 0..``last``): ``top_k`` where
        a network reads the volume (Net_coords there, Net_conf at the last level), else the two that
        the top-1 estimate and its margin (:func:`_top1_confidence`) read. Why: at a top-1 level the
        other 14 were sorted and de-duplicated for nothing (`dsm`'s two coarse levels, every level of
        `top1`); the top-1 candidate is the same either way, so is every estimate and pose."""
        if self.uses_heads(level) or (self.learned and level == last):
            return self.top_k
        return min(2, self.top_k)


def _made_alike(a: DenseConfig | None, b: DenseConfig, levels: int) -> bool:
    """Whether the first ``levels`` levels come out the same under ``a`` as under ``b``, so that a result
    made with ``a`` can be gone on from with ``b`` (a top-1 stop, then Net_coords on the finest level)."""
    return (a is not None and (a.top_k, a.sort, a.window) == (b.top_k, b.sort, b.window)
            and all(a.uses_heads(lv) == b.uses_heads(lv) for lv in range(levels)))


@dataclass
class DenseResult:
    coords_world: np.ndarray            # (h, w, 3) world metres, at the last level run (the finest unless stopped early)
    confidence: np.ndarray              # (h, w) in [0, 1]
    support: np.ndarray                 # (h, w) bool: the cell had at least one real candidate
    volumes: list[CostVolume] = field(default_factory=list)
    timings_ms: dict = field(default_factory=dict)
    network_coords: np.ndarray | None = None   # the map before it was matched again from the pose
    estimate_ref: np.ndarray | None = None     # the last level's estimate, reference frame: where to go on from
    pyramid_levels: int = 0                    # levels of the query's pyramid (of which ``levels`` were run)
    config: DenseConfig | None = None          # how its estimates were made

    @property
    def finest(self) -> bool:
        """Whether this is the finest level's map, with Net_conf's confidence (for ``dsm``)."""
        return self.levels == self.pyramid_levels

    @property
    def levels(self) -> int:
        return len(self.volumes)


def _top1_confidence(vol: CostVolume) -> np.ndarray:
    """Without Net_conf: the margin of the best correlation, a cheap ratio-test-like score."""
    c = vol.corr
    return np.clip(c[..., 0], 0, 1) * np.clip(1 - c[..., 1] / np.maximum(c[..., 0], 1e-6) + 0.5, 0, 1)


def regress(pyr: Pyramid, views: list[SceneView], conf: DenseConfig, heads: Heads | None,
            temporal: Temporal | None = None, levels: int | None = None,
            start: DenseResult | None = None) -> DenseResult:
    """Finest-level scene coordinates of every query cell, from the retrieved ``views`` (and, for a
    video frame, fused with the previous frame of its sequence). ``levels`` stops after that many
    levels, coarse first: a cheap first estimate, scored by the top-1 margin instead of Net_conf
    (which is trained at the finest level only). ``start``, such an estimate of the same query and
    views, is gone on from rather than computed again (the same result as one call, to the bit);
    made with a ``conf`` whose levels so far differ from this one's (``_made_alike``), only its
    coarsest volume is taken, which no estimate shapes, where it holds the candidates this ``conf``
    reads there (:meth:`DenseConfig.candidates`), and the levels are run again from there."""
    levels = len(pyr.feats) if levels is None else levels
    last = len(pyr.feats) - 1
    coarse = None
    if start is not None and not _made_alike(start.config, conf, start.levels):
        same_volume = (start.config is not None and start.config.sort == conf.sort
                       and start.volumes[0].corr.shape[-1] == conf.candidates(0, last))
        coarse, start = (start.volumes[0] if same_volume else None), None
    first = 0 if start is None else start.levels
    # the views' features stay float16 (memory-mapped) here: each level's are converted to float32
    # once, as they are stacked (correlation.scene_level), far cheaper than converting gathered windows
    if temporal is not None:   # a video frame: the scene features, blended with the previous frame's
        views = [replace(v, feats=[temporal_fusion(as_float32(f), x, temporal, lv)
                                   if first <= lv < levels else f
                                   for lv, (f, x) in enumerate(zip(v.feats, v.xyz))]) for v in views]
    world_to_ref = invert_pose(views[0].pose)
    t_corr = t_head = 0.0
    est = None if start is None else start.estimate_ref
    vols = [] if start is None else list(start.volumes)
    for level, query in enumerate(pyr.feats[:levels]):
        if level < first:
            continue
        t0 = time.perf_counter()
        k = conf.candidates(level, last)
        if level == 0:
            vol = coarse if coarse is not None else coarse_volume(query, views, world_to_ref, k, conf.sort)
            prev_up = None
        else:
            vol = fine_volume(query, views, world_to_ref, level, est, conf.window, k, conf.sort)
            prev_up = upsample(est)
        t1 = time.perf_counter()
        t_corr += t1 - t0
        n = vol.norm
        if conf.uses_heads(level):
            prev_abs = np.zeros_like(query[..., :3]) if prev_up is None else (prev_up - n.mean) / n.scale
            pred = heads.coords(vol, query, prev_abs.astype(np.float32))
        else:
            pred = vol.coords[..., 0, :]
        est = (n.mean + n.scale * pred) if prev_up is None else (prev_up + n.rel_scale * pred)
        est = est.astype(np.float32)
        t_head += time.perf_counter() - t1
        vols.append(vol)
    t1 = time.perf_counter()
    if conf.learned and levels == len(pyr.feats):
        confidence = heads.confidence(((est - vol.norm.mean) / vol.norm.scale).astype(np.float32), vol.corr)
    else:
        confidence = _top1_confidence(vol)
    t_head += time.perf_counter() - t1
    support = vol.valid[..., 0]
    coords_world = transform(est, invert_pose(world_to_ref))
    return DenseResult(coords_world, confidence.astype(np.float32), support, vols,
                       {"correlation": 1e3 * t_corr, "heads": 1e3 * t_head}, estimate_ref=est,
                       pyramid_levels=len(pyr.feats), config=conf)
