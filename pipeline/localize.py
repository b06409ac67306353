"""The localization pipeline, one entry point: image + intrinsics + scene -> pose.

backbone pyramid -> retrieval (FAISS over VLAD, then the frames co-visible with a coarse first
estimate) -> coarse-to-fine correlation / top-K (numpy) -> heads (ONNX) -> PnP + RANSAC. Methods
are named configurations of the same stages (hloc style).
"""
from __future__ import annotations

import time
from concurrent.futures import Future
from dataclasses import dataclass, field, replace

import numpy as np

from scene_store.store import SceneStore

from . import lens, posed_map, refine, retrieval, sparse
from .camera import Intrinsics, invert_pose, transform
from .correlation import Temporal
from .dense import DenseConfig, DenseResult, regress
from .errors import ConflictError
from .features import INPUT_HW, STRIDES
from .models import Models
from .pnp import PnPResult, no_correspondences, refine_pose, reprojection_errors, solve_pnp
from .sequences import SequenceState, Sequences


@dataclass(frozen=True)
class MethodConfig:
    dense: DenseConfig
    retrieve: int = 5               # N retrieved scene frames
    pnp_threshold_px: float = 6.0   # at the backbone resolution (480x640)
    pnp_solver: str = "poselib"
    min_confidence: float = 0.0     # cells below this confidence are left out of PnP
    keep_best: float = 1.0          # then only this share of the cells, the most confident first
    min_inliers: int = 20
    # ... and for the dense map's PnP, over its 4800 cells: an image of nothing (grey, black, sensor
    # noise, blocks) still has a best candidate in every cell, and RANSAC found 12-44 cells that agree
    # by chance (a uniform grey image came back with a pose 6 m away); real queries of the tuning
    # scenes have 783 or more inliers (TUM cabinet), 3200 or more (ICL)
    min_cell_inliers: int = 100
    matcher: str = "dense"          # "dense" (coarse-to-fine correlation) or "sparse" (SIFT, mutual NN)
    covisible: bool = True          # retrieve again: the frames that see a first estimate's points
    covisible_soft: bool = True     # ... each point weighted by how alike the two views of it are
    # ... and chosen to cover the first estimate's points together rather than ranked by share: a
    # fuller coordinate map (kitchen cells within 10 cm 71.8 -> 75.0 %) but the pose worse there
    # (dsm (2 cm, 2°) 96.7 -> 93.9 %; better on TUM and ICL revisit), so an ablation, off
    covisible_cover: bool = False
    # ... and of the N frames, this many are kept from the appearance ranking (the best ones the co-visible
    # frames do not already hold). Why: ranked by how alike their views are, the co-visible frames are
    # near-twins of one another, and they all follow the first estimate wherever it went; appearance
    # frames bring other passes over the place and do not depend on that estimate (tuning sets, `dsm`,
    # 0 -> 2: ICL far split (5 cm, 5°) 87.5 -> 91.7 %, ICL revisit (1 cm, 1°) 60 -> 76 %, TUM cabinet
    # (2 cm, 2°) 82.8 -> 89.7 %; docs/history/accuracy.md). The kitchen, run once to accept it, lost 2 queries
    # within (1 cm, 1°) and 3 within (2 cm, 2°), all where objects moved between its passes: a trade
    # made for two-pass scenes, disclosed there. Not for `sparse`, whose whole-image matching has no
    # dense stage to outvote a wrong frame (ICL far split 66.7 -> 45.8 % with 1)
    covisible_keep: int = 0
    prior_levels: int = 1           # levels (coarse first) of that first estimate: 1/32 was as good
    prior_threshold_px: float = 32.0  # as 1/16 on generated rooms, and cheaper; PnP threshold one cell
    refine: bool = True             # PnP on per-frame, sub-cell correspondences (pipeline/refine.py)
    refine_window: int = 3          # ... matched in a d x d window around the map's projection
    refine_cells: int = 1000        # ... for at most this many of the RANSAC inlier cells
    refine_loss: str = "TRUNCATED"  # MSAC: on TUM 86 % within 2 cm / 2° vs 69 % with Cauchy
    # ... at this many times the median reprojection error of the map's RANSAC inliers, between
    # refine_min_px and pnp_threshold_px: the data's own noise (1.2-1.6 px on exact data, 3.1 px on
    # TUM), so exact data gets the tight threshold it prefers and a real camera the loose one
    refine_residual_scale: float = 2.5
    refine_min_px: float = 3.0
    refine_dense: bool = True       # the refinement uses the cells' sub-cell correspondences ...
    # ... placed inside their cells by the fine matcher in int8 (fine_int8.onnx; false: the float32
    # fine.onnx it was quantized from). Why: where the keypoints are too few to stand alone (TUM
    # cabinet, a tuning set) it runs on up to 1 000 cells x 5 frames, the largest part of the
    # refinement: 147 -> 86 ms, the query 473 -> 405 ms, every share the same or better
    # (model_export.backbone.quantize_fine; docs/history/speed.md)
    refine_int8: bool = True
    guided: bool = False            # ... and/or SIFT keypoints matched near where the map's pose puts
    guided_radius_px: float = 12.0  # the scene's keypoints (sparse.matches_by_projection), in this disc
    guided_ratio: float = 0.9       # ... each query keypoint's best match clearly better than its second
    # (0.8 and 0.95 measured with the aliked layer: each loses on a tuning set; docs/history/accuracy.md)
    # With at least this many keypoints matched near the map's pose, they alone refine it (the cells'
    # sub-cell matches are not even computed), then once more matched from the refined pose in a disc
    # of guided_last_radius_px; 0 = never. Why: the sub-cell matches sit on points interpolated from
    # one depth map, and where the depth disagrees with the registered poses (kitchen-revisit-sfm:
    # Kinect depth, SfM poses) that is a bias no weighting by residuals can see (weights from the two
    # sets' residual ratio came out 1-3 and moved nothing), while keypoints sit on points triangulated
    # from the poses (pipeline/triangulate.py). A few hundred sub-pixel keypoints fix a pose to well
    # under a centimetre; fewer (compressed images: TUM cabinet has a median of 64 per query, p90
    # 131) leave it to both sets together.
    keypoints_alone_from: int = 0
    guided_last_radius_px: float = 4.0
    # Where the keypoints may stand alone, the dense stage first stops after this many levels (coarse
    # first; 0 = never): its pose has only to put the scene's keypoints within guided_radius_px of the
    # query's. When that finds keypoints_alone_from of them, they make the pose and the finer levels run
    # only for a requested coordinate map, after the pose; otherwise the finer levels run and the pose
    # is made as without. Why: where the keypoints decide (every kitchen-revisit-sfm query), the finest
    # level's correlation, heads and PnP (a median 80 ms of a 210 ms query) only guided the matching
    early_levels: int = 0
    # ... and the PnP at that stop runs on at most this many of its cells, spread over the image
    # (refine.spread; 0 = all): measured, not kept (400: PnP 12.7 -> 4.0 ms, but top1 lost an ICL
    # revisit query within (1 cm, 1°); docs/history/accuracy.md)
    stop_cells: int = 0
    # ... and where that PnP keeps fewer inliers than this (of the stop's 1 200 cells; 0 = never), its
    # pose is checked against the keypoints matched over the whole image, as `sparse` matches them: the
    # keypoints go on from the dense pose and from theirs, and the final pose that more of those matches
    # and of the stop's cells agree with is kept (_whole_image_check, _verified). Why: keypoints matched
    # in discs around a pose tens of centimetres off still find hundreds of lone candidates and settle
    # near it (ICL far split, a tuning set: `dsm` 23-103 cm off on 12 of 24 queries, whose stop kept
    # 35-156 cells; the others kept 74-312). Where the first pose is right the check costs a
    # whole-image matching and a second run of the keypoints' rounds: it ran on 14 kitchen queries, and
    # one of them took the whole-image start (docs/history/accuracy.md, "A first pose far off" and "The
    # whole-image check judged after the keypoints")
    whole_image_check_below: int = 0
    # ... and that stop is made from the top-1 candidates; Net_coords runs where the dense stage goes on
    # and for the map (on the stop's coarsest volume, which no estimate shapes, where it runs on the
    # coarse levels; from the stop itself where it runs on the finest only, dsm's heads_from=2). Why:
    # where the keypoints stand alone the stop's pose only places their discs, and on a viewpoint gap of a metre Net_coords' coarse levels
    # misplaced it where top-1 did not (ICL far split: `dsm` 70.8 % within (5 cm, 5°), `top1` 83.3,
    # `dsm` with this 83.3); the heads still make the map and the pose where the keypoints are too few
    # (TUM cabinet (1 cm, 1°): 51.7 % either way, `top1` 44.8)
    stop_top1: bool = False
    # ... and that stop's PnP runs on the cells that the first estimate's pose (_retrieve_covisible's)
    # puts within one of the stop level's cells of their own centre, its inliers then counted over all
    # the cells; where it keeps fewer than whole_image_check_below of them, the RANSAC over all the
    # cells runs as without. Why: top-1's stop cells are about 28 % inliers on the kitchen, so RANSAC
    # over all 1 200 of them needs some 400 hypotheses (34 ms, the largest PnP of a query), and the first
    # pose already says which cells can be right: about 700 of them, half inliers (14 ms). Tuning sets:
    # every share the same; ICL revisit p50 159 -> 143 ms (within 10 px instead of a cell: a query lost)
    stop_from_first: bool = False
    # ... and those keypoints get their own RANSAC first, so that the final pose does not depend on
    # which first estimate found them: refined from the dense pose alone, `dsm` and `top1` ended
    # 1.5 cm apart on the same 670 keypoints (kitchen queries 632-640, 716-728)
    keypoints_ransac: bool = False
    # ... with a threshold scaled to their own residuals at the map's pose rather than to the cells':
    # Net_coords' smoother map has smaller residuals (kitchen 2.3-3.0 px against top-1's 3.1-3.6), which
    # tightened dsm's keypoint RANSAC below top1's; ICL revisit dsm 52 -> 60 % within (1 cm, 1°)
    keypoints_own_noise: bool = True
    # ... and, from the second of these rounds on, are matched again (guided_radius_px) from the pose of
    # the round before, their threshold scaled to their residuals there, and get a RANSAC again: the
    # keypoints' pose then depends less on which first pose found them
    keypoints_rounds: int = 1
    # ... each RANSAC stopping after this many hypotheses at the least, where its own rule allows. The
    # keypoints matched near a pose are mostly inliers (74 % at the kitchen's median, 900 of them), where
    # that rule asks for about 50; the dense cells' floor (pnp.MIN_ITERATIONS, 100) only repeated the
    # search there: 6.0 -> 4.7 ms a call, both on the calling thread after SIFT's. Tuning sets: every
    # share the same, 3 of 227 queries moved (closer, by up to 0.9 mm); the kitchen, run once to accept
    # it: every share the same (docs/benchmarks.md, "Speed")
    keypoints_min_iterations: int = 20
    # ... and drawing this many times the hypotheses that RANSAC's stopping rule asks for (poselib's
    # dyn_num_trials_mult, 3 by default: a margin over a rule that already aims at a 0.9999 chance of
    # one all-inlier sample). At the keypoints' 74 % inliers the rule asks for about 18, and the margin
    # tripled it; most of a call's time is the local optimisation run on each new best of those
    # samples. 2 on 110 recorded kitchen calls: 54 -> 36 hypotheses, 4.6 -> 4.0 ms a call; the kitchen
    # query -1.9 ms paired (106 queries, 3 poses moved by up to 1.3 mm; no truth read). Tuning sets:
    # every share the same, 3 poses moved (by up to 0.9 mm). 1 (21 hypotheses, -2.5 ms) cost ICL revisit
    # a query within (1 cm, 1°) (0.94 -> 1.05 cm), so 2 (docs/history/speed.md)
    keypoints_trials_mult: float = 2.0
    # ... and each of their matchings from a pose filters the candidate pairs of the one before where
    # that holds all of its own (sparse.ProjectionMatcher: the last 4 px disc after the 12 px one,
    # whose projections moved a median 0.2 px on the kitchen): the same matches to the bit, without
    # the pair search and the descriptor distances; false matches afresh every time (the previous
    # release's work, for measuring)
    keypoints_reuse: bool = True
    # The cells' RANSACs that follow a pose score it as their first model (pnp.solve_pnp's initial_pose):
    # the stop's the first estimate's pose, which chose its cells (stop_from_first), and the finest
    # level's, where the dense stage goes on, the stop's. The hypotheses are about the same; poselib's local
    # optimisation, run on each new best model, mostly no longer runs for samples that only come near
    # that pose: on 53 recorded kitchen calls the stop's 7.6 -> 4.1 ms; TUM cabinet's PnP stage `dsm`
    # 30.1 -> 24.7 ms, `top1` 96.1 -> 86.3. Tuning sets: every share the same (docs/benchmarks.md). The
    # keypoints' RANSACs seeded likewise with the pose their matches were found near (4.8 -> 2.6 ms a
    # call) made the keypoints' pose depend on where it started: ICL revisit (1 cm, 1°) 76 -> 68 %, and
    # with the second round alone seeded an ICL far query's whole-image check chose a start 3.6 m off
    cells_ransac_seeded: bool = True
    # The coordinate map matched again from the final pose (pipeline/posed_map.py): each cell's point
    # chosen among the retrieved frames' points that the pose puts in the cell, by correlation
    # ("corr") or nearest the camera ("nearest", an ablation)
    pose_map: bool = True
    pose_map_score: str = "corr"
    # ... where the pose does not already accept the cell's own estimate: its reprojection at the pose
    # more than this far from the cell's centre (one finest cell); ICL sparse map 97.2 -> 98.1 % within
    # 10 cm with it, other tuning sets the same
    pose_map_keep_px: float = 8.0
    # ... from the N retrieved frames and this many more, chosen to cover the query's view from the pose
    # (retrieval.covisible, cover=True): the frames the pose was solved from stay those of the ranking,
    # only the map gets more (cells within 10 cm: ICL revisit 91.9 -> 94.4 %, generated room 84.3 ->
    # 87.8 %, TUM 91.1 -> 91.2 %; 10 frames no better than 5)
    pose_map_frames: int = 5


METHODS: dict[str, MethodConfig] = {
    # dense methods refine on their cells' sub-cell matches and on keypoints matched near the map's
    # pose; chosen on TUM fr3 cabinet (tuning scene): (1 cm, 1°) 51.7 -> 58.6 % (docs/history/accuracy.md);
    # on the keypoints alone, with their own RANSAC, where 200 or more match: chosen on a generated
    # room with an unregistered depth camera (dsm median 0.16 -> 0.11 cm); unchanged on TUM, where
    # no query has that many; ICL median 0.33 -> 0.23 cm (docs/history/accuracy.md, tuning sets)
    # Net_coords on the finest level only, top-1 on the two coarse ones (heads_from=2; the paper: every
    # level): where the keypoints are too few the finest level then goes on from the top-1 stop instead
    # of correlating 1/16 again (TUM cabinet p50 213 -> 202 ms, (1 cm, 1°) 51.7 -> 55.2 %, as a video
    # (2 cm, 2°) 82.8 -> 89.7 %); with the finest path forced on five other tuning sets the poses are
    # the same within noise (paired: 13/11, 8/17, 11/10, 34/27, 27/27 queries better/worse), and a
    # coordinate map after a stop costs the 1/8 level alone (docs/history/accuracy.md, section "Net_coords on
    # the finest level only")
    "dsm": MethodConfig(DenseConfig(learned=True, heads_from=2), min_confidence=0.3, guided=True,
                        keypoints_alone_from=200, keypoints_ransac=True, keypoints_rounds=2, early_levels=2,
                        whole_image_check_below=150, stop_top1=True, covisible_keep=2, stop_from_first=True),
    "top1": MethodConfig(DenseConfig(learned=False), guided=True, keypoints_alone_from=200, keypoints_ransac=True,
                         keypoints_rounds=2, early_levels=2, whole_image_check_below=150, covisible_keep=2,
                         stop_from_first=True),
    "sparse": MethodConfig(DenseConfig(learned=False), matcher="sparse", pnp_threshold_px=8.0),
}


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


def parse_method(spec: str) -> MethodConfig:
    """A method name with optional overrides, e.g. ``top1+pnp_solver=opencv+retrieve=3`` or
    ``dsm+sort=false``: variants for benchmarks and ablations, as data rather than code paths.
    Keys are fields of :class:`MethodConfig` or :class:`DenseConfig`."""
    name, *overrides = spec.split("+")
    if name not in METHODS:
        raise ConflictError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    conf = METHODS[name]
    dense = {}
    top = {}
    for item in overrides:
        key, _, text = item.partition("=")
        target = top if key in MethodConfig.__dataclass_fields__ else dense
        fields = MethodConfig.__dataclass_fields__ if target is top else DenseConfig.__dataclass_fields__
        if key not in fields or key == "dense":
            raise ConflictError(f"unknown method option {key!r} in {spec!r}")
        default = getattr(conf if target is top else conf.dense, key)
        if isinstance(default, bool):
            value = text.lower() in ("1", "true", "yes")
        else:
            try:
                value = type(default)(text)
            except ValueError:
                raise ConflictError(f"method option {key}={text!r} is not a {type(default).__name__}") from None
        target[key] = value
    return replace(conf, dense=replace(conf.dense, **dense), **top)


def method_config(method: str, models: Models) -> MethodConfig:
    conf = parse_method(method)
    if conf.dense.learned and models.heads is None:
        raise ConflictError("method 'dsm' needs the trained heads, which this installation lacks; use 'top1'")
    return conf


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

    def query_keypoints(self) -> sparse.Keypoints:
        if self.keypoints is None:
            return sparse.extract(self.rgb, self.intrinsics, self.keypoint_kind)[0]
        if self.keypoints_at is None:
            t = time.perf_counter()
            self.keypoints.result()
            self.keypoints_at = time.perf_counter()
            self.keypoints_wait_ms = 1e3 * (self.keypoints_at - t)
        return self.keypoints.result()[0]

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
            conf: MethodConfig) -> Prepared:
    """Backbone and retrieval. With ``conf.covisible`` the appearance-retrieved frames only serve a
    first, coarse estimate, and the frames matched in the end are the ones that see its points. A lens's
    distortion is undone first, as it was for the scene's frames (:mod:`pipeline.lens`). The query's
    keypoints are its scene's layer; without ``scene_id`` they start as the default layer's, and are
    extracted again where the scene retrieval finds is of another."""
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
        dense = use = guided = rival = None
        pix, pts = sparse_correspondences(p.query_keypoints(), p.views)
        timings["matching"] = 1e3 * (time.perf_counter() - t2)
        t3 = time.perf_counter()
        pnp = solve_pnp(pix, pts, p.pyr.intrinsics, conf.pnp_threshold_px, conf.pnp_solver,
                        min_inliers=conf.min_inliers)
        timings["pnp"] = 1e3 * (time.perf_counter() - t3)
    else:
        dense, pix, pts, use, pnp, guided, rival = _dense_pose(p, conf, models, temporal, timings, extra)
    if dense is not None:
        extra["pose_levels"] = dense.levels     # of the dense stage, when the pose was made from it
    if dense is not None and conf.refine and pnp.ok:
        t4 = time.perf_counter()
        refined = _refined_pose(p, conf, models, dense, use, pix, pts, pnp, guided)
        if rival is not None:
            refined = _verified(p, conf, models, dense, use, pix, pts, refined, rival, extra)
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
        dense = regress(p.pyr, p.views, conf.dense, models.heads, temporal, start=dense)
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
    """The dense stage and the PnP on its cells: ``(dense, pix, pts, use, pnp, guided, rival)``. It first
    stops at ``_early_levels``; it goes on to the finest level where the keypoints cannot stand alone (too
    few to reach ``keypoints_alone_from``, or too few matched near the stop's pose), and the PnP is then
    the finest map's. ``rival``: a second start for the keypoints where the stop is kept and its pose
    was weak (:func:`_whole_image_check`), or None."""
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
                rival = (_whole_image_check(p, conf, pnp, timings, extra)
                         if int(pnp.inliers.sum()) < conf.whole_image_check_below else None)
                return (dense, *stop, guided, rival)
        dense = _regress(p, conf, models, temporal, timings, start=dense)
    seed = stop[3].pose_c2w if conf.cells_ransac_seeded and stop is not None and stop[3].ok else None
    cells = _cells_pnp(p, conf, dense, timings, seed)
    return (dense, *cells, _guided(p, conf, cells[3], timings), None)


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
    guided = p.keypoint_matcher(conf.keypoints_reuse).match(pnp.pose_c2w, conf.guided_radius_px, conf.guided_ratio)
    timings["refine"] = timings.get("refine", 0.0) + 1e3 * (time.perf_counter() - t4)
    return guided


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
    """The pose of the query's keypoints matched over the whole image, as a second start for the
    keypoints (:func:`_whole_image_check`), and those matches, on which the two final poses are judged."""

    start: PnPResult
    guided: tuple           # the keypoints matched near ``start`` (pixels, world points)
    matches: tuple          # the whole-image matches (pixels, world points)


def _whole_image_check(p: Prepared, conf: MethodConfig, pnp: PnPResult, timings: dict, extra: dict) -> Rival | None:
    """The keypoints matched over the whole image and solved as method ``sparse`` solves them: a rival
    start to the dense ``pnp`` pose, or None where no whole-image pose is found or too few keypoints
    match near it to stand alone (the rounds from a start are the keypoints-alone chain, as the dense
    start's are). Which of the two the query keeps is decided after the keypoints have gone from each
    (:func:`_verified`); ``extra["whole_image_check"]`` says "dense" until then."""
    t = time.perf_counter()
    k = p.pyr.intrinsics
    views = [v for v in p.views if v.kp_desc is not None]
    pix, pts = sparse_correspondences(p.query_keypoints(), views) if views else no_correspondences()
    other = solve_pnp(pix, pts, k, METHODS["sparse"].pnp_threshold_px, conf.pnp_solver, min_inliers=conf.min_inliers)
    extra["whole_image_check"] = "dense"
    rival = None
    if other.ok:
        guided = p.keypoint_matcher(conf.keypoints_reuse).match(other.pose_c2w, conf.guided_radius_px,
                                                                 conf.guided_ratio)
        if len(guided[0]) >= conf.keypoints_alone_from:
            rival = Rival(replace(pnp, pose_c2w=other.pose_c2w), guided, (pix, pts))
    timings["refine"] = timings.get("refine", 0.0) + 1e3 * (time.perf_counter() - t)
    return rival


def _verified(p: Prepared, conf: MethodConfig, models: Models, dense: DenseResult, use: np.ndarray,
              pix: np.ndarray, pts: np.ndarray, refined: tuple, rival: Rival, extra: dict) -> tuple:
    """The keypoints' pose from the dense start (``refined``, :func:`_refined_pose`'s result) or from the
    rival's, whichever more of the query's other evidence agrees with: the whole-image matches and the
    stop's cells ``pix``, ``pts`` (a tie keeps the dense one).

    Why after the keypoints and not at the two starts: each start is the RANSAC optimum of one of
    those sets, so judged there it wins on its own set even beside a right rival (ICL far splits, a
    tuning set: a dense start that led to 2.4 cm gave way to a whole-image pose that led to 1.4 m),
    while from either start the keypoints' rounds settle on a pose the two sets then judge on equal
    terms. Why both sets: where the retrieved frames include another part of the room, the
    whole-image matches alone can agree on a wrong place (far split query 179: 34 of them for a pose
    3.6 m off against 13 for one 9.6 cm off; 6 cells against 34). Why from every rival, not only one
    its dense pose would miss: starts a few centimetres apart still lead the rounds apart (far split
    query 203: 17 cm from the dense start, 0.9 cm from the rival's)."""
    theirs = _refined_pose(p, conf, models, dense, use, pix, pts, rival.start, rival.guided)
    k, sparse_px = p.pyr.intrinsics, METHODS["sparse"].pnp_threshold_px

    def support(pose: np.ndarray) -> int:   # the whole-image matches within sparse's threshold, the cells within theirs
        return (int((reprojection_errors(pose, *rival.matches, k) < sparse_px).sum())
                + int((reprojection_errors(pose, pix, pts, k) < conf.pnp_threshold_px).sum()))

    if support(theirs[0]) > support(refined[0]):
        extra["whole_image_check"] = "whole_image"
        return theirs
    return refined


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
        again = p.keypoint_matcher(conf.keypoints_reuse).match(own.pose_c2w, conf.guided_radius_px, conf.guided_ratio)
        noise, threshold = _loss_threshold(conf, own.pose_c2w, again, k)
        own = solve_pnp(again[0], again[1], k, threshold, conf.pnp_solver, min_inliers=conf.min_inliers,
                        min_iterations=conf.keypoints_min_iterations, trials_mult=conf.keypoints_trials_mult)
    if own is not None and own.ok:
        pose = own.pose_c2w
    else:
        pose = refine_pose(pnp.pose_c2w, np.concatenate([cells[0], guided[0]]),
                           np.concatenate([cells[1], guided[1]]), k, threshold, conf.refine_loss)
    if alone:
        again = p.keypoint_matcher(conf.keypoints_reuse).match(pose, conf.guided_last_radius_px, conf.guided_ratio)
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
             method: str = "dsm", conf: MethodConfig | None = None, coordinate_map: bool = True) -> LocalizeResult:
    """Localize one RGB image (any size; intrinsics of that image) in ``scene_id``, or, when
    ``scene_id`` is None, in whichever scene retrieval finds best; ``coordinate_map``: see :func:`estimate`."""
    conf = conf or method_config(method, models)
    return estimate(prepare(rgb, intrinsics, store, scene_id, models, conf), conf, models, method,
                    coordinate_map=coordinate_map)


def localize_video(rgb: np.ndarray, intrinsics: Intrinsics, store: SceneStore, scene_id: str, models: Models,
                   sequences: Sequences, sequence_id: str, timestamp: float | None = None,
                   method: str = "dsm", conf: MethodConfig | None = None, policy: str = "fallback",
                   coordinate_map: bool = True) -> LocalizeResult:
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
    p = prepare(rgb, intrinsics, store, scene_id, models, conf)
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
