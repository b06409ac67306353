"""The localization pipeline, one entry point: image + intrinsics + scene -> pose.

backbone pyramid -> retrieval (FAISS over VLAD, then the frames co-visible with a coarse first
estimate) -> coarse-to-fine correlation / top-K (numpy) -> heads (ONNX) -> PnP + RANSAC. Methods
are named configurations of the same stages (hloc style), defined in :mod:`pipeline.methods`.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace

import numpy as np

from scene_store.store import SceneStore

from . import lens, posed_map, refine, retrieval, sparse
from .camera import Intrinsics, invert_pose, transform
from .correlation import Temporal
from .dense import DenseResult, regress
from .errors import ConflictError
from .features import INPUT_HW, STRIDES
from .methods import METHODS, MethodConfig, method_config
from .models import Models
from .pnp import PnPResult, no_correspondences, refine_pose, reprojection_errors, solve_pnp
from .sequences import SequenceState, Sequences

Settle = Callable[[str, list[int]], bool]
"""``(scene_id, frame_ids) -> whether it waited``: waits while the frames a query chose are being made what
their map will keep (their keypoints may have changed meanwhile; :func:`prepare`)."""


@dataclass
class LocalizeResult:
    localized: bool
    pose_c2w: np.ndarray | None
    inliers: int
    confidence: float                       # share of PnP inliers among the cells used
    retrieved: list[tuple[int, float]]      # (frame id, retrieval score), best first
    timings_ms: dict
    reason: str = ""
    dense: DenseResult | None = None
    scene_id: str | None = None
    method: str = "dsm"
    extra: dict = field(default_factory=dict)


def cell_centres(h: int, w: int) -> np.ndarray:
    """(h, w, 2) pixel coordinates (x, y) of the centres of an (h, w) grid of cells at the backbone
    resolution."""
    s = INPUT_HW[0] // h
    u, v = np.meshgrid(np.arange(w) * s + (s - 1) / 2, np.arange(h) * s + (s - 1) / 2)
    return np.stack([u, v], axis=-1).astype(np.float64)


@dataclass
class Prepared:
    """What every estimate of one query shares: its pyramid and the retrieved scene frames."""

    rgb: np.ndarray
    intrinsics: Intrinsics
    pyr: object
    scene_id: str
    retrieved: list
    views: list
    timings: dict
    t0: float
    extra: dict = field(default_factory=dict)
    keypoints: Future | None = None         # the query's keypoints, extracted beside the backbone
    keypoint_kind: str = sparse.DEFAULT_KEYPOINTS   # their layer: the scene's (SceneStore.keypoints_of)
    cpu0: float = 0.0                       # time.process_time() when the query began
    thread_cpu0: float = 0.0                # time.thread_time() then, of the calling thread
    store: SceneStore | None = None         # where more of the scene's frames can be opened
    first_pose: np.ndarray | None = None    # the co-visible retrieval's first estimate, where it made one
    # when the calling thread first had the keypoints (time.perf_counter()) and how long it waited on
    # SIFT's thread for them (ms): which of the two threads holds the query (estimate's timings)
    keypoints_at: float | None = None
    keypoints_wait_ms: float = 0.0
    _matcher: sparse.ProjectionMatcher | None = field(default=None, init=False, repr=False, compare=False)
    # the finest level a weak stop's check went on to (_finest_start), with the stop it went on from: the
    # coordinate map after the pose, gone on from that same stop, is that very result, not made again
    _finest: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def query_keypoints(self) -> sparse.Keypoints:
        if self.keypoints is None:
            return sparse.extract(self.rgb, self.intrinsics, self.keypoint_kind)[0]
        if self.keypoints_at is None:           # the first call: time the wait on SIFT's thread
            t = time.perf_counter()
            self.keypoints.result()
            self.keypoints_at = time.perf_counter()
            self.keypoints_wait_ms = 1e3 * (self.keypoints_at - t)
        return self.keypoints.result()[0]       # done by now: no wait

    def keypoint_matcher(self, reuse: bool = True) -> sparse.ProjectionMatcher:
        """The query's keypoints matched to its frames' from one pose after another: one matcher for the
        query, so that each matching may reuse the candidates of the one before (a copy of ``self`` made
        with ``dataclasses.replace`` gets its own); ``reuse=False``: a new one each time, every matching
        afresh (``MethodConfig.keypoints_reuse``)."""
        if reuse and self._matcher is not None:
            return self._matcher
        matcher = sparse.ProjectionMatcher(self.query_keypoints(), self.views, self.pyr.intrinsics)
        if reuse:
            self._matcher = matcher
        return matcher


def prepare(rgb: np.ndarray, intrinsics: Intrinsics, store: SceneStore, scene_id: str | None, models: Models,
            conf: MethodConfig, settle: Settle | None = None) -> Prepared:
    """Backbone and retrieval. With ``conf.covisible`` the appearance-retrieved frames only serve a
    first, coarse estimate, and the frames matched in the end are the ones that see its points. A lens's
    distortion is undone first, as it was for the scene's frames (:mod:`pipeline.lens`). The query's
    keypoints are its scene's layer; without ``scene_id`` they start as the default layer's, and are
    extracted again where the scene retrieval finds is of another. ``settle(scene_id, frame_ids)``
    is called with the frames chosen, before their keypoints are used (a map still being refined:
    ``service.refiner.MapRefiner.settle``); where it waited, their views are opened again
    (``timings["settle"]``: the wait and the reopening)."""
    t0, cpu0, thread_cpu0 = time.perf_counter(), time.process_time(), time.thread_time()
    rgb, intrinsics = lens.undistort(rgb, intrinsics), intrinsics.pinhole()
    wanted = conf.matcher == "sparse" or conf.guided
    start = lambda kind: sparse.in_background(sparse.extract, rgb, intrinsics, kind) if wanted else None
    kind = sparse.DEFAULT_KEYPOINTS if scene_id is None else store.keypoints_of(scene_id)
    keypoints = start(kind)                     # beside the backbone
    pyr = models.backbone(rgb, intrinsics)
    t1 = time.perf_counter()
    if scene_id is None:
        scene_id, retrieved = retrieval.best_scene(store, pyr.descriptor, conf.retrieve)
        found = store.keypoints_of(scene_id)
        if found != kind:                            # another layer's keypoints match none of the scene's
            kind, keypoints = found, start(found)
    else:
        retrieved = store.search(scene_id, pyr.descriptor, conf.retrieve)   # appearance: FAISS over VLAD
    views = store.load_views(scene_id, [fid for fid, _ in retrieved])
    timings = {"backbone": 1e3 * (t1 - t0), "retrieval": 1e3 * (time.perf_counter() - t1)}
    p = Prepared(rgb, intrinsics, pyr, scene_id, retrieved, views, timings, t0, keypoints=keypoints,
                 keypoint_kind=kind, store=store, cpu0=cpu0, thread_cpu0=thread_cpu0)
    if conf.covisible:
        t2 = time.perf_counter()
        _retrieve_covisible(p, store, conf)
        timings["covisible_retrieval"] = 1e3 * (time.perf_counter() - t2)
    if settle is not None:
        t3, ids = time.perf_counter(), [fid for fid, _ in p.retrieved]
        if settle(p.scene_id, ids):
            p.views = store.load_views(p.scene_id, ids)
            timings["settle"] = 1e3 * (time.perf_counter() - t3)
    return p


def _retrieve_covisible(p: Prepared, store: SceneStore, conf: MethodConfig) -> None:
    """Swap ``p``'s frames for the co-visible ones; keep them when no first estimate can be made.

    Every frame, of a video too, makes its own first estimate, so that a video frame differs from a
    single one by the paper's temporal fusion alone. (Seeding it with the previous frame's points
    saves that first estimate, a median 28 ms per kitchen query, but makes a stream stick to the frames it started with.)"""
    first = regress(p.pyr, p.views, replace(conf.dense, learned=False), None, levels=conf.prior_levels)
    h, w = first.coords_world.shape[:2]
    use = first.support & np.isfinite(first.coords_world[..., 0])
    pts = first.coords_world[use]
    pnp = solve_pnp(cell_centres(h, w)[use], pts, p.pyr.intrinsics, conf.prior_threshold_px,
                    conf.pnp_solver, min_inliers=conf.min_inliers)
    if not pnp.ok:
        p.extra["retrieval"] = "appearance"
        return
    p.first_pose = pnp.pose_c2w
    centre, points = pnp.pose_c2w[:3, 3], pts[pnp.inliers]
    ids, poses, ks = store.cameras(p.scene_id)
    hits = retrieval.covisible(ids, poses, ks, points, centre, conf.retrieve, conf.covisible_soft,
                                conf.covisible_cover)
    if not hits:
        p.extra["retrieval"] = "appearance"
        return
    hits = hits[:conf.retrieve - conf.covisible_keep]
    seen = {fid for fid, _ in hits}
    hits += [(fid, 0.0) for fid, _ in p.retrieved if fid not in seen][:conf.retrieve - len(hits)]
    p.retrieved = hits
    have = {v.frame_id: v for v in p.views}        # frames both sets share are not opened again
    missing = [fid for fid, _ in hits if fid not in have]
    if missing:
        have.update((v.frame_id, v) for v in store.load_views(p.scene_id, missing))
    p.views = [have[fid] for fid, _ in hits]
    p.extra["retrieval"] = "covisible"


def estimate(p: Prepared, conf: MethodConfig, models: Models, method: str,
             temporal: Temporal | None = None, coordinate_map: bool = True) -> LocalizeResult:
    """Correspondences (dense or sparse) -> PnP, for a prepared query. ``coordinate_map=False``: the
    caller wants the pose alone, so the dense stage stays where the pose was made (``conf.early_levels``)
    and its map is not matched again from the pose (``conf.pose_map``); neither changes the pose."""
    timings, extra = dict(p.timings), dict(p.extra)
    t_estimate = time.perf_counter()
    if conf.matcher == "sparse":
        t2 = time.perf_counter()
        dense = use = guided = rivals = None
        pix, pts = sparse_correspondences(p.query_keypoints(), p.views)
        timings["matching"] = 1e3 * (time.perf_counter() - t2)
        t3 = time.perf_counter()
        pnp = solve_pnp(pix, pts, p.pyr.intrinsics, conf.pnp_threshold_px, conf.pnp_solver,
                        min_inliers=conf.min_inliers)
        timings["pnp"] = 1e3 * (time.perf_counter() - t3)
    else:
        dense, pix, pts, use, pnp, guided, rivals = _dense_pose(p, conf, models, temporal, timings, extra)
    if dense is not None:
        extra["pose_levels"] = dense.levels     # of the dense stage, when the pose was made from it
    if dense is not None and conf.refine and pnp.ok:
        t4 = time.perf_counter()
        refined = _refined_pose(p, conf, models, dense, use, pix, pts, pnp, guided)
        if rivals is not None:
            refined = _verified(p, conf, models, dense, use, pix, pts, refined, rivals, extra)
        pnp.pose_c2w, extra["refine_noise_px"], extra["refine_matches"] = refined
        timings["refine"] = timings.get("refine", 0.0) + 1e3 * (time.perf_counter() - t4)
    _keypoint_timings(p, t_estimate, timings)
    # the process's CPU (every thread's) until the pose: with one query at a time, as in the benchmark,
    # the query's own, and half of it the floor of its latency on two cores; and the calling thread's,
    # the sequential part no second core can take
    extra["pose_cpu_ms"] = 1e3 * (time.process_time() - p.cpu0)
    extra["pose_thread_cpu_ms"] = 1e3 * (time.thread_time() - p.thread_cpu0)
    if dense is not None and coordinate_map and not dense.finest:   # the finer levels, for the map alone
        t5 = time.perf_counter()
        made = p._finest is not None and p._finest[0] is dense
        dense = p._finest[1] if made else regress(p.pyr, p.views, conf.dense, models.heads, temporal, start=dense)
        timings["map_levels"] = 1e3 * (time.perf_counter() - t5)
    if dense is not None and conf.pose_map and coordinate_map and pnp.ok:
        t5 = time.perf_counter()
        dense.network_coords = dense.coords_world
        dense.coords_world, _ = posed_map.rematch(dense.coords_world, p.pyr.feats[-1],
                                                  _map_views(p, conf, dense, pnp.pose_c2w), pnp.pose_c2w,
                                                  p.pyr.intrinsics, conf.pose_map_score, conf.pose_map_keep_px)
        timings["pose_map"] = 1e3 * (time.perf_counter() - t5)
    timings["total"] = 1e3 * (time.perf_counter() - p.t0)
    n_in = int(pnp.inliers.sum())
    extra["inliers_px"], extra["inliers_xyz"] = pix[pnp.inliers], pts[pnp.inliers]   # backbone pixels (viewer)
    return LocalizeResult(pnp.ok, pnp.pose_c2w, n_in, n_in / max(len(pix), 1), p.retrieved, timings,
                          pnp.reason, dense, p.scene_id, method, extra)


def _keypoint_timings(p: Prepared, since: float, timings: dict) -> None:
    """``keypoints_wait``: how long the calling thread waited on SIFT's thread for the query's keypoints
    (0 where they were ready); ``after_keypoints``: from having them to the pose, the steps that each
    need the one before, during which the second core has no work of this query. Together they say
    which thread a query's latency waits on (docs/benchmarks.md, "What holds the three that are
    missed"). Only where this estimate used keypoints extracted beside the backbone; a second estimate
    of the same query (a video frame's single-frame one) counts from its own start."""
    if p.keypoints_at is None:
        return
    first = p.keypoints_at >= since
    timings["keypoints_wait"] = p.keypoints_wait_ms if first else 0.0
    timings["after_keypoints"] = 1e3 * (time.perf_counter() - max(p.keypoints_at, since))


MAP_STAGES = ("map_levels", "pose_map")
"""The stages that run after the pose, only for a requested coordinate map: a pose alone does not wait for them."""


def _dense_pose(p: Prepared, conf: MethodConfig, models: Models, temporal: Temporal | None, timings: dict,
                extra: dict):
    """The dense stage and the PnP on its cells: ``(dense, pix, pts, use, pnp, guided, rivals)``. It first
    stops at ``_early_levels``; it goes on to the finest level where the keypoints cannot stand alone (too
    few to reach ``keypoints_alone_from``, or too few matched near the stop's pose), and the PnP is then
    the finest map's. ``rivals``: the other starts for the keypoints where the stop is kept and its
    pose was weak (:func:`_whole_image_check`), or None."""
    dense = _regress(p, _stop_config(conf), models, temporal, timings, levels=_early_levels(conf) or None)
    stop = None
    if not dense.finest:
        # the stop's PnP needs no keypoints: while SIFT's thread is still at work it runs first, overlapping
        # it, instead of after the wait (a query whose keypoints turn out too few then made it for nothing)
        sifting = p.keypoints is not None and not p.keypoints.done()
        stop = _cells_pnp(p, conf, dense, timings) if sifting else None
        if not _keypoints_may_stand_alone(p, conf):
            # made for nothing, and dropped: the finest level's RANSAC is seeded by no stop here, as when
            # SIFT's thread ended first (seeded by it only when SIFT was slower, a query's pose depended on
            # which thread finished first: TUM cabinet's 14-keypoint query, 0.36 mm between two runs)
            stop = None
        else:
            if stop is None:
                stop = _cells_pnp(p, conf, dense, timings)
            pnp, guided = stop[3], _guided(p, conf, stop[3], timings)
            if pnp.ok and len(guided[0]) >= conf.keypoints_alone_from:
                rivals = None
                if int(pnp.inliers.sum()) < conf.whole_image_check_below:
                    finest = _finest_start(p, conf, models, temporal, timings, dense, pnp) if conf.finest_start else None
                    rivals = _whole_image_check(p, conf, pnp, timings, extra, finest)
                return (dense, *stop, guided, rivals)
        dense = _regress(p, conf, models, temporal, timings, start=dense)
    cells = _seeded_cells_pnp(p, conf, dense, timings, stop[3] if stop is not None else None)
    return (dense, *cells, _guided(p, conf, cells[3], timings), None)


def _seeded_cells_pnp(p: Prepared, conf: MethodConfig, dense: DenseResult, timings: dict,
                      stop_pnp: PnPResult | None):
    """:func:`_cells_pnp` on a level past the stop, its RANSAC seeded by the stop's pose where there is
    one (``conf.cells_ransac_seeded``)."""
    seed = stop_pnp.pose_c2w if conf.cells_ransac_seeded and stop_pnp is not None and stop_pnp.ok else None
    return _cells_pnp(p, conf, dense, timings, seed)


def _finest_start(p: Prepared, conf: MethodConfig, models: Models, temporal: Temporal | None, timings: dict,
                  stop: DenseResult, stop_pnp: PnPResult) -> PnPResult:
    """The finest map's PnP, the dense stage gone on from its stop: a third start for the keypoints where
    the stop is weak (``conf.finest_start``)."""
    finest = _regress(p, conf, models, temporal, timings, start=stop)
    p._finest = (stop, finest)
    return _seeded_cells_pnp(p, conf, finest, timings, stop_pnp)[3]


def _stop_config(conf: MethodConfig) -> MethodConfig:
    """The configuration the dense stage's first stop is made with (``conf.stop_top1``); without a stop
    (``_early_levels`` 0: a video frame), ``conf`` itself."""
    if conf.stop_top1 and conf.dense.learned and _early_levels(conf):
        return replace(conf, dense=replace(conf.dense, learned=False))
    return conf


def _early_levels(conf: MethodConfig) -> int:
    """The levels the dense stage first stops at (``conf.early_levels``), or 0 to run them all at once
    where the keypoints may not stand alone (``localize_video`` sets 0: see there)."""
    if not (conf.early_levels and conf.guided and conf.keypoints_alone_from and conf.refine):
        return 0
    return conf.early_levels


def _keypoints_may_stand_alone(p: Prepared, conf: MethodConfig) -> bool:
    """Whether the query's keypoints could match ``keypoints_alone_from`` times, even each in every frame."""
    return len(p.query_keypoints().xy) * len(p.views) >= conf.keypoints_alone_from


def _regress(p: Prepared, conf: MethodConfig, models: Models, temporal: Temporal | None, timings: dict,
             levels: int | None = None, start: DenseResult | None = None) -> DenseResult:
    """:func:`pipeline.dense.regress`, its stage times added to ``timings`` (a query that went on from a
    first stop counts both parts)."""
    dense = regress(p.pyr, p.views, conf.dense, models.heads, temporal, levels, start)
    for stage, ms in dense.timings_ms.items():
        timings[stage] = timings.get(stage, 0.0) + ms
    return dense


def _cells_pnp(p: Prepared, conf: MethodConfig, dense: DenseResult, timings: dict,
               initial_pose: np.ndarray | None = None):
    """PnP + RANSAC on the dense stage's cells: ``(pix, pts, use, pnp)``; ``initial_pose``: a pose the
    RANSAC over all of them scores first (the stop's, for the finest level's)."""
    h, w = dense.coords_world.shape[:2]
    use = dense.support & np.isfinite(dense.coords_world[..., 0])
    if dense.finest:     # Net_conf's confidence, which min_confidence and keep_best are thresholds of
        use &= dense.confidence >= conf.min_confidence
        if conf.keep_best < 1.0 and use.any():
            use &= dense.confidence >= np.quantile(dense.confidence[use], 1.0 - conf.keep_best)
    n_cells = h * w
    if not dense.finest and conf.stop_cells:
        use = refine.spread(use, conf.stop_cells)
        n_cells = min(n_cells, conf.stop_cells)
    pix, pts = cell_centres(h, w)[use], dense.coords_world[use]
    t3 = time.perf_counter()
    # min_cell_inliers is for the finest level's 4 800 cells; fewer cells, proportionally fewer
    min_cells = conf.min_cell_inliers * n_cells // (INPUT_HW[0] * INPUT_HW[1] // STRIDES[-1] ** 2)
    pnp = None
    if not dense.finest and conf.stop_from_first and p.first_pose is not None:
        pnp = _pnp_from_first(p, conf, pix, pts, INPUT_HW[1] // w, max(conf.min_inliers, min_cells))
    if pnp is None:
        pnp = solve_pnp(pix, pts, p.pyr.intrinsics, conf.pnp_threshold_px, conf.pnp_solver,
                        min_inliers=max(conf.min_inliers, min_cells), initial_pose=initial_pose)
    timings["pnp"] = timings.get("pnp", 0.0) + 1e3 * (time.perf_counter() - t3)
    return pix, pts, use, pnp


def _guided(p: Prepared, conf: MethodConfig, pnp: PnPResult, timings: dict) -> tuple[np.ndarray, np.ndarray]:
    """The query's keypoints matched near where the cells' pose puts the scene's (pixels, world points);
    none where the method guides no refinement or the PnP failed."""
    if not (conf.guided and conf.refine and pnp.ok):
        return no_correspondences()
    t4 = time.perf_counter()
    guided = _matched_near(p, conf, pnp.pose_c2w, conf.guided_radius_px)
    timings["refine"] = timings.get("refine", 0.0) + 1e3 * (time.perf_counter() - t4)
    return guided


def _matched_near(p: Prepared, conf: MethodConfig, pose: np.ndarray, radius_px: float,
                  distance_gate: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The query's keypoints matched within ``radius_px`` of where ``pose`` puts the scene's, with the
    ratio test of the scene's keypoint layer (``conf.disc_ratio``): every disc of the keypoints' rounds."""
    return p.keypoint_matcher(conf.keypoints_reuse).match(pose, radius_px, conf.disc_ratio(p.keypoint_kind),
                                                          distance_gate)


def _pnp_from_first(p: Prepared, conf: MethodConfig, pix: np.ndarray, pts: np.ndarray, cell_px: int,
                    min_inliers: int):
    """The stop's PnP on the cells (``cell_px`` wide) that the first estimate's pose puts within one cell
    of their centre (``conf.stop_from_first``), its inliers counted over all of ``pix``; None where it
    keeps fewer than ``conf.whole_image_check_below`` of them (or fails), so that a weak stop is the
    full RANSAC's, as without."""
    k = p.pyr.intrinsics
    near = reprojection_errors(p.first_pose, pix, pts, k) < cell_px
    pnp = solve_pnp(pix[near], pts[near], k, conf.pnp_threshold_px, conf.pnp_solver, min_inliers=min_inliers,
                    initial_pose=p.first_pose if conf.cells_ransac_seeded else None)
    if not pnp.ok:
        return None
    inliers = reprojection_errors(pnp.pose_c2w, pix, pts, k) < conf.pnp_threshold_px
    if inliers.sum() < max(conf.whole_image_check_below, min_inliers):
        return None
    return replace(pnp, inliers=inliers)


@dataclass
class Rival:
    """Another start for the keypoints than the dense stop's pose (:func:`_whole_image_check`): the pose of
    the query's keypoints matched over the whole image, or the finest map's (``name``), and the
    whole-image matches, on which the final poses are judged."""

    start: PnPResult
    guided: tuple           # the keypoints matched near ``start`` (pixels, world points)
    matches: tuple          # the whole-image matches (pixels, world points)
    name: str = "whole_image"      # which start: "whole_image" or "finest"


def _whole_image_check(p: Prepared, conf: MethodConfig, pnp: PnPResult, timings: dict, extra: dict,
                       finest: PnPResult | None = None) -> list[Rival] | None:
    """The keypoints matched over the whole image and solved as method ``sparse`` solves them: a rival
    start to the dense ``pnp`` pose, unless no whole-image pose is found or too few keypoints match
    near it to stand alone (the rounds from a start are the keypoints-alone chain, as the dense
    start's are); and ``finest``, the finest map's pose, where given and as many match near it. The
    rivals, or None. Which start the query keeps is decided after the keypoints have gone from each
    (:func:`_verified`); ``extra["whole_image_check"]`` says "dense" until then."""
    t = time.perf_counter()
    k = p.pyr.intrinsics
    views = [v for v in p.views if v.kp_desc is not None]
    pix, pts = sparse_correspondences(p.query_keypoints(), views) if views else no_correspondences()
    other = solve_pnp(pix, pts, k, METHODS["sparse"].pnp_threshold_px, conf.pnp_solver, min_inliers=conf.min_inliers)
    extra["whole_image_check"] = "dense"
    rivals = []
    for start, name in ((other, "whole_image"), (finest, "finest")):
        if start is None or not start.ok:
            continue
        guided = _matched_near(p, conf, start.pose_c2w, conf.guided_radius_px)
        if len(guided[0]) >= conf.keypoints_alone_from:
            rivals.append(Rival(replace(pnp, pose_c2w=start.pose_c2w), guided, (pix, pts), name))
    timings["refine"] = timings.get("refine", 0.0) + 1e3 * (time.perf_counter() - t)
    return rivals or None


def _verified(p: Prepared, conf: MethodConfig, models: Models, dense: DenseResult, use: np.ndarray,
              pix: np.ndarray, pts: np.ndarray, refined: tuple, rivals: list[Rival], extra: dict) -> tuple:
    """The keypoints' pose from the dense start (``refined``, :func:`_refined_pose`'s result) or from a
    rival's, whichever more of the query's other evidence agrees with: the whole-image matches and the
    stop's cells ``pix``, ``pts`` (a tie keeps the earlier start, the dense one first).

    Why after the keypoints and not at the two starts: each start is the RANSAC optimum of one of
    those sets, so judged there it wins on its own set even beside a right rival (ICL far splits, a
    tuning set: a dense start that led to 2.4 cm gave way to a whole-image pose that led to 1.4 m),
    while from either start the keypoints' rounds settle on a pose the two sets then judge on equal
    terms. Why both sets: where the retrieved frames include another part of the room, the
    whole-image matches alone can agree on a wrong place (far split query 179: 34 of them for a pose
    3.6 m off against 13 for one 9.6 cm off; 6 cells against 34). Why from every rival, not only one
    its dense pose would miss: starts a few centimetres apart still lead the rounds apart (far split
    query 203: 17 cm from the dense start, 0.9 cm from the rival's)."""
    k, sparse_px = p.pyr.intrinsics, METHODS["sparse"].pnp_threshold_px
    matches = rivals[0].matches

    def support(pose: np.ndarray) -> int:   # the whole-image matches within sparse's threshold, the cells within theirs
        return (int((reprojection_errors(pose, *matches, k) < sparse_px).sum())
                + int((reprojection_errors(pose, pix, pts, k) < conf.pnp_threshold_px).sum()))

    best, best_support = refined, support(refined[0])
    for rival in rivals:                    # a tie keeps the earlier start
        theirs = _refined_pose(p, conf, models, dense, use, pix, pts, rival.start, rival.guided)
        theirs_support = support(theirs[0])
        if theirs_support > best_support:
            best, best_support = theirs, theirs_support
            extra["whole_image_check"] = rival.name
    return best


def _map_views(p: Prepared, conf: MethodConfig, dense: DenseResult, pose: np.ndarray) -> list:
    """The frames the map is matched again from: the retrieved ones and ``conf.pose_map_frames`` more,
    chosen to cover what the query sees from ``pose``: the cells' points where the pose accepts them,
    elsewhere the cells' rays at their median depth (where the map is wrong its point says nothing of
    where the right one is)."""
    if conf.pose_map_frames <= 0 or p.store is None:
        return p.views
    h, w = dense.coords_world.shape[:2]
    k = p.pyr.intrinsics
    accepted = posed_map.accepted(dense.coords_world, pose, k, conf.pose_map_keep_px).reshape(-1)
    if not accepted.any():
        return p.views
    cam = transform(dense.coords_world.reshape(-1, 3)[accepted].astype(np.float64), invert_pose(pose))
    uv = cell_centres(h, w).reshape(-1, 2)[~accepted]
    rays = np.stack([(uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy, np.ones(len(uv))], axis=-1)
    guess = transform(rays * np.median(cam[:, 2]), pose)
    points = np.concatenate([dense.coords_world.reshape(-1, 3)[accepted], guess])
    ids, poses, ks = p.store.cameras(p.scene_id)
    have = {v.frame_id for v in p.views}
    hits = retrieval.covisible(ids, poses, ks, points, pose[:3, 3], len(have) + conf.pose_map_frames,
                               conf.covisible_soft, cover=True)
    more = [fid for fid, _ in hits if fid not in have][:conf.pose_map_frames]
    return p.views + (p.store.load_views(p.scene_id, more) if more else [])


def _refined_pose(p: Prepared, conf: MethodConfig, models: Models, dense: DenseResult, use: np.ndarray,
                  pix: np.ndarray, pts: np.ndarray, pnp, guided: tuple) -> tuple[np.ndarray, float, dict]:
    """The map's RANSAC pose refined on the keypoints matched near where that pose puts them and, unless
    there are enough of those to stand alone (``conf.keypoints_alone_from``), on every retrieved
    frame's sub-cell correspondences of (up to ``conf.refine_cells``) inlier cells; with a loss
    threshold scaled to the median residual at the map's pose of the map's RANSAC inliers, or of the
    keypoints where they stand alone (``conf.keypoints_own_noise``). Keypoints standing alone get
    their own RANSAC instead (``conf.keypoints_ransac``) and are matched once more from its pose, in a
    tighter disc. Returns the pose, that median residual (px) and the correspondences' counts, which
    the benchmark records per query."""
    k = p.pyr.intrinsics
    alone = bool(conf.guided and conf.keypoints_alone_from and len(guided[0]) >= conf.keypoints_alone_from)
    counts = {"guided": len(guided[0]), "keypoints_alone": alone}
    cells = no_correspondences()
    if conf.refine_dense and not alone:
        chosen = np.zeros(use.shape, bool)
        chosen[use] = pnp.inliers
        h, w = use.shape
        cells = refine.correspondences(dense.coords_world, p.pyr.feats[-1], p.views,
                                       models.fine_matcher(conf.refine_int8), refine.spread(chosen, conf.refine_cells),
                                       cell_centres(h, w), conf.refine_window)
        counts["dense"] = len(cells[0])
    scored = guided if alone and conf.keypoints_own_noise else (pix[pnp.inliers], pts[pnp.inliers])
    noise, threshold = _loss_threshold(conf, pnp.pose_c2w, scored, k)
    own = (solve_pnp(guided[0], guided[1], k, threshold, conf.pnp_solver, min_inliers=conf.min_inliers,
                     min_iterations=conf.keypoints_min_iterations, trials_mult=conf.keypoints_trials_mult)
           if alone and conf.keypoints_ransac else None)
    for _ in range(conf.keypoints_rounds - 1 if own is not None else 0):   # matched again from their own pose
        if not own.ok:
            break
        again = _matched_near(p, conf, own.pose_c2w, conf.guided_radius_px)
        noise, threshold = _loss_threshold(conf, own.pose_c2w, again, k)
        own = solve_pnp(again[0], again[1], k, threshold, conf.pnp_solver, min_inliers=conf.min_inliers,
                        min_iterations=conf.keypoints_min_iterations, trials_mult=conf.keypoints_trials_mult)
    if own is not None and own.ok:
        pose = own.pose_c2w
    else:
        pose = refine_pose(pnp.pose_c2w, np.concatenate([cells[0], guided[0]]),
                           np.concatenate([cells[1], guided[1]]), k, threshold, conf.refine_loss)
    if alone:
        again = _matched_near(p, conf, pose, conf.guided_last_radius_px, conf.last_disc_gate(p.keypoint_kind))
        pose = refine_pose(pose, again[0], again[1], k, threshold, conf.refine_loss)
        counts["guided_last"] = len(again[0])
    return pose, noise, counts


def _loss_threshold(conf: MethodConfig, pose: np.ndarray, corr: tuple, k: Intrinsics) -> tuple[float, float]:
    """The median reprojection error (px) of the correspondences ``corr`` (pixels, world points) at
    ``pose``, and the refinement's threshold: ``refine_residual_scale`` times it, between
    ``refine_min_px`` and ``pnp_threshold_px`` (the data's own noise, not a fixed figure)."""
    noise = float(np.median(reprojection_errors(pose, corr[0], corr[1], k)))
    return noise, float(np.clip(conf.refine_residual_scale * noise, conf.refine_min_px, conf.pnp_threshold_px))


def localize(rgb: np.ndarray, intrinsics: Intrinsics, store: SceneStore, scene_id: str | None, models: Models,
             method: str = "dsm", conf: MethodConfig | None = None, coordinate_map: bool = True,
             settle: Settle | None = None) -> LocalizeResult:
    """Localize one RGB image (any size; intrinsics of that image) in ``scene_id``, or, when
    ``scene_id`` is None, in whichever scene retrieval finds best; ``coordinate_map``: see :func:`estimate`;
    ``settle``: see :func:`prepare`."""
    conf = conf or method_config(method, models)
    return estimate(prepare(rgb, intrinsics, store, scene_id, models, conf, settle), conf, models, method,
                    coordinate_map=coordinate_map)


def localize_video(rgb: np.ndarray, intrinsics: Intrinsics, store: SceneStore, scene_id: str, models: Models,
                   sequences: Sequences, sequence_id: str, timestamp: float | None = None,
                   method: str = "dsm", conf: MethodConfig | None = None, policy: str = "fallback",
                   coordinate_map: bool = True, settle: Settle | None = None) -> LocalizeResult:
    """One frame of a video stream: DSM's temporal fusion with the sequence's previous frame.

    ``policy="both"`` computes the single-frame and the fused estimate and keeps the one with more
    PnP inliers, as the reference test script does; ``"fallback"`` computes the single-frame estimate
    only when the fused one failed or kept a smaller inlier share than the previous frame had, which
    keeps a video frame's latency close to a single frame's (docs/history/accuracy.md measures both).
    """
    conf = conf or method_config(method, models)
    if conf.matcher != "dense":
        raise ConflictError(f"method {method!r} has no temporal fusion; use a dense method for sequences")
    # no first stop for any estimate of a sequence, fused or single: the sequence keeps the finest level's
    # Net_conf (the next frame's alpha), and the two estimates are compared by their cells' inliers, which
    # must be of the same level
    conf = replace(conf, early_levels=0)
    prev = sequences.previous(sequence_id, scene_id, timestamp)
    p = prepare(rgb, intrinsics, store, scene_id, models, conf, settle)
    if prev is None:
        result = estimate(p, conf, models, method, coordinate_map=coordinate_map)
        result.extra["temporal"] = "none"
    else:
        result = estimate(p, conf, models, method, prev.temporal(), coordinate_map)
        result.extra["temporal"] = "fused"
        if policy == "both" or not result.localized or result.confidence < 0.8 * prev.inlier_ratio:
            single = estimate(p, conf, models, method, coordinate_map=coordinate_map)
            if single.inliers > result.inliers:
                single.extra["temporal"] = "single"
                result = single
            result.timings_ms["total"] = 1e3 * (time.perf_counter() - p.t0)
    state = None
    if result.localized:
        state = SequenceState(scene_id, [f.astype(np.float16) for f in p.pyr.feats], result.pose_c2w,
                              p.pyr.intrinsics, float(np.mean(result.dense.confidence)), result.confidence,
                              timestamp, time.monotonic())
    sequences.update(sequence_id, state)
    return result


def sparse_correspondences(kp: sparse.Keypoints, views) -> tuple[np.ndarray, np.ndarray]:
    """Query keypoints matched mutually to each retrieved frame's keypoints -> (pixels, world points)."""
    pix, pts = [], []
    for v in views:
        if v.kp_desc is None:
            raise ConflictError("this scene was registered without sparse keypoints; re-register it for "
                                "method 'sparse'")
        m = sparse.mutual_matches(kp.desc, np.asarray(v.kp_desc))
        pix.append(kp.xy[m[:, 0]])
        pts.append(np.asarray(v.kp_xyz)[m[:, 1]])
    return np.concatenate(pix).astype(np.float64), np.concatenate(pts).astype(np.float64)
