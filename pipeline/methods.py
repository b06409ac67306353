"""Methods: named configurations of the same localization stages (hloc style), and the variants
benchmarks and ablations ask for by name (``dsm+retrieve=3``). One home for every setting a query runs
with and for the measurement each default was chosen by; :mod:`pipeline.localize` runs them."""
from __future__ import annotations

from dataclasses import dataclass, replace

from .dense import DenseConfig
from .errors import ConflictError
from .models import Models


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
    # ... and on a scene of the sift layer this ratio instead (0 = guided_ratio; disc_ratio). Why 0.93:
    # where right pairs are scarce (a viewpoint a metre off, a blurred query) 0.9 also drops right ones;
    # the pairs 0.93 adds are right about as often as those 0.9 keeps on the far splits (8 % against
    # 8-10 % within 3 px of the true pose, over every disc), half as often on ICL revisit (26 against
    # 64 %). Tuning sets, `dsm`: icl-far (2 cm, 2°) 70.8 -> 79.2 %, icl-far-sparse 58.3 -> 75.0,
    # icl-revisit-blur 92 -> 96 and (1 cm, 1°) 76 -> 80, every other share the same (ICL revisit's median
    # 0.57 -> 0.61 cm); 0.95 lost an ICL revisit query within (1 cm, 1°), 0.92 one on icl-far within
    # (2 cm, 2°). The kitchen, run once to accept it: (1 cm, 1°) 84.4 -> 86.3 %, (2 cm, 2°) 96.2 -> 96.7
    # (docs/history/accuracy.md, "The discs' ratio test")
    guided_ratio_sift: float = 0.0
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
    # ... and of that last disc's pairs only those whose RootSIFT distance is under this multiple of
    # their median (sparse.ProjectionMatcher.match's distance_gate; 0 = all). Why: a lone candidate in a
    # small disc passes the ratio test whatever it looks like, and the last refinement's threshold (3-6 px)
    # takes every pair of a 4 px disc. On ICL revisit (a tuning set) the pairs within 2 px of the true
    # pose alone would give a median 0.31 cm against 0.70; 1.25 (about a third of the pairs dropped):
    # ICL revisit 0.70 -> 0.57 cm, (1 cm, 1°) 80 -> 92 %; ICL sparse map 0.32 -> 0.28 cm; changed room
    # 0.15 -> 0.13; ICL far sparse map a query lost within (2 cm, 2°) (1.9 mm); the other sets'
    # shares the same (docs/results/tuning/compare-distance-gate.md). 1.1 lost on ICL far and sparse map. The
    # kitchen, run once to accept it: no change (106 queries closer, 106 further; docs/history/accuracy.md).
    # The sift layer's only: on the aliked layer's tuning protocol 92 poses closer, 115 further
    # (docs/results/tuning-aliked/distance-gate-not-kept.md)
    guided_last_distance: float = 0.0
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
    # ... and the finest map's PnP (the dense stage gone on to the finest level from the stop) as a third
    # start beside those two, judged with them after the keypoints (_finest_start). Why: on the far ICL
    # splits (tuning sets) every query 17-56 cm off was a weak stop whose keypoints settled near a wrong
    # start, the stop's or the whole-image one's, while the finest map's pose, from the same frames, was
    # right. `dsm`: icl-far (2 cm, 2°) 66.7 -> 70.8 %, (5 cm, 5°) 87.5 -> 100; icl-far-sparse 50.0 -> 58.3
    # and 91.7 -> 100; no query lost within any threshold; the other sets have no weak stop. The finest
    # map's pose in place of the two (measured, not kept) lost two icl-far queries within (2 cm, 2°) and a
    # kitchen query within (1 cm, 1°) that the whole-image start had right (docs/history/accuracy.md,
    # "A weak stop's third start"). A weak stop then costs the finest level and a third keypoint chain
    finest_start: bool = False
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

    def disc_ratio(self, keypoint_kind: str) -> float:
        """The guided discs' ratio test for a scene of the keypoint layer ``keypoint_kind``:
        ``guided_ratio_sift`` on the sift layer where set, else ``guided_ratio`` (the aliked layer's was
        measured at 0.8, 0.93 and 0.95 and kept at 0.9: 0.93 lost TUM queries there)."""
        return self.guided_ratio_sift if keypoint_kind == "sift" and self.guided_ratio_sift > 0 else self.guided_ratio

    def last_disc_gate(self, keypoint_kind: str) -> float:
        """``guided_last_distance`` for a scene of the keypoint layer ``keypoint_kind``: RootSIFT's only
        (on the aliked layer's tuning protocol the gate moved more poses further than closer)."""
        return self.guided_last_distance if keypoint_kind == "sift" else 0.0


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
                        whole_image_check_below=150, stop_top1=True, covisible_keep=2, stop_from_first=True,
                        guided_last_distance=1.25, finest_start=True, guided_ratio_sift=0.93),
    "top1": MethodConfig(DenseConfig(learned=False), guided=True, keypoints_alone_from=200, keypoints_ransac=True,
                         keypoints_rounds=2, early_levels=2, whole_image_check_below=150, covisible_keep=2,
                         stop_from_first=True, guided_last_distance=1.25, finest_start=True,
                         guided_ratio_sift=0.93),
    "sparse": MethodConfig(DenseConfig(learned=False), matcher="sparse", pnp_threshold_px=8.0),
}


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
