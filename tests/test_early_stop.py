"""The dense stage's first stop (``MethodConfig.early_levels``): where the keypoints matched near a
coarse pose are enough to make the pose alone, the finer levels run only for a requested coordinate
map. On the real ICL scene and the real ONNX models."""
from concurrent.futures import Future
from dataclasses import replace

import numpy as np
import pytest

from pipeline.camera import Intrinsics, pose_errors
from pipeline.dense import regress
from pipeline.frames import decode_image
from pipeline.localize import (_cells_pnp, _dense_pose, _early_levels, _keypoints_may_stand_alone, _pnp_from_first,
                               estimate, prepare)
from pipeline.methods import method_config
from pipeline.pnp import reprojection_errors, solve_pnp


@pytest.fixture(scope="module")
def query(api, icl):
    """ICL frame 45 prepared for ``dsm`` against the session's ICL scene: (runtime, conf, prepared)."""
    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    return rt, conf, prepare(decode_image(icl.image(45)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)


def test_going_on_from_a_stop_is_the_single_call(query):
    rt, conf, p = query
    first = regress(p.pyr, p.views, conf.dense, rt.models.heads, levels=2)
    on = regress(p.pyr, p.views, conf.dense, rt.models.heads, start=first)
    once = regress(p.pyr, p.views, conf.dense, rt.models.heads)
    assert not first.finest and first.coords_world.shape[:2] == (30, 40)
    assert on.finest and on.levels == once.levels == 3
    np.testing.assert_array_equal(on.coords_world, once.coords_world)
    np.testing.assert_array_equal(on.confidence, once.confidence)      # Net_conf, at the finest level only


def test_a_top1_stop_is_gone_on_from_where_net_coords_runs_on_the_finest_level_only(query):
    """``dsm`` (``heads_from=2``) goes on from its top-1 stop (``stop_top1``) without correlating the
    coarse levels again; with Net_coords on every level (the paper's, ``heads_from=0``) the levels are
    made again, since the stop's volumes keep the two candidates a top-1 level reads and Net_coords
    reads sixteen; a top-1 stop's coarsest volume is kept by a top-1 continuation that does not stop."""
    rt, conf, p = query
    heads = rt.models.heads
    assert conf.dense.heads_from == 2 and conf.stop_top1
    stop = regress(p.pyr, p.views, replace(conf.dense, learned=False), heads, levels=2)
    on = regress(p.pyr, p.views, conf.dense, heads, start=stop)
    once = regress(p.pyr, p.views, conf.dense, heads)
    assert all(a is b for a, b in zip(on.volumes[:2], stop.volumes, strict=True))   # nothing correlated again
    np.testing.assert_array_equal(on.coords_world, once.coords_world)
    np.testing.assert_array_equal(on.confidence, once.confidence)
    paper = replace(conf.dense, heads_from=0)
    again = regress(p.pyr, p.views, paper, heads, start=stop)
    assert stop.volumes[0].corr.shape[-1] == 2 and again.volumes[0].corr.shape[-1] == conf.dense.top_k
    np.testing.assert_array_equal(again.coords_world, regress(p.pyr, p.views, paper, heads).coords_world)
    top1 = replace(conf.dense, learned=False, top_k=8)        # not made alike (K), yet level 0 reads two
    kept = regress(p.pyr, p.views, top1, heads, start=stop)
    assert kept.volumes[0] is stop.volumes[0] and kept.volumes[1] is not stop.volumes[1]
    np.testing.assert_array_equal(kept.coords_world, regress(p.pyr, p.views, top1, heads).coords_world)
    # the finest level's estimate is Net_coords' (not its top-1 candidate) in both
    assert not np.array_equal(on.coords_world, regress(p.pyr, p.views, replace(conf.dense, learned=False),
                                                       heads).coords_world)


def test_keypoints_from_the_coarse_pose_make_the_pose_and_the_map_comes_after_it(query, icl):
    rt, conf, p = query
    pose_only = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
    with_map = estimate(p, conf, rt.models, "dsm", coordinate_map=True)
    full = estimate(p, replace(conf, early_levels=0), rt.models, "dsm", coordinate_map=False)
    assert pose_only.extra["refine_matches"]["keypoints_alone"]
    assert not pose_only.dense.finest and "map_levels" not in pose_only.timings_ms
    assert with_map.dense.finest and with_map.timings_ms["map_levels"] > 0
    assert with_map.dense.coords_world.shape[:2] == (60, 80)
    np.testing.assert_array_equal(pose_only.pose_c2w, with_map.pose_c2w)   # asking for the map moves no pose
    for r in (pose_only, full):
        t, deg = pose_errors(r.pose_c2w, icl.pose(45))
        assert t < 0.02 and deg < 1.0, (t, deg)
    t, deg = pose_errors(pose_only.pose_c2w, full.pose_c2w)
    assert t < 0.005 and deg < 0.2, (t, deg)       # the same keypoints, found from a coarser first pose


def test_a_stop_whose_keypoints_fall_short_goes_on_to_the_full_path(query):
    rt, conf, p = query
    stop = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
    short = replace(conf, keypoints_alone_from=stop.extra["refine_matches"]["guided"] + 1)
    on = estimate(p, short, rt.models, "dsm", coordinate_map=False)
    unseeded = estimate(p, replace(short, cells_ransac_seeded=False), rt.models, "dsm", coordinate_map=False)
    direct = estimate(p, replace(short, early_levels=0), rt.models, "dsm", coordinate_map=False)
    assert on.dense.finest
    np.testing.assert_array_equal(unseeded.pose_c2w, direct.pose_c2w)
    assert unseeded.inliers == direct.inliers
    t, deg = pose_errors(on.pose_c2w, direct.pose_c2w)       # its RANSAC scored the stop's pose first
    assert t < 1e-3 and deg < 0.05, (t, deg)
    # a query that could not match that many even in every frame goes on before any PnP at the stop
    never = replace(conf, keypoints_alone_from=len(p.query_keypoints().xy) * len(p.views) + 1)
    assert _keypoints_may_stand_alone(p, conf) and not _keypoints_may_stand_alone(p, never)
    np.testing.assert_array_equal(estimate(p, never, rt.models, "dsm", coordinate_map=False).pose_c2w,
                                  estimate(p, replace(never, early_levels=0), rt.models, "dsm").pose_c2w)
    assert _early_levels(conf) == 2 and _early_levels(replace(conf, guided=False)) == 0
    assert stop.extra["pose_levels"] == 2 and on.extra["pose_levels"] == direct.extra["pose_levels"] == 3
    few = estimate(p, replace(conf, stop_cells=300), rt.models, "dsm", coordinate_map=False)   # the ablation
    assert few.extra["pose_levels"] == 2 and 25 <= few.inliers <= 300 < stop.inliers


class _StillRunning(Future):
    """SIFT's future as the stop finds it while SIFT's thread is still at work: not done, yet its
    result is there when asked for (so that the test does not depend on the threads' timing)."""

    def __init__(self, done: Future):
        super().__init__()
        self._keypoints = done

    def done(self) -> bool:
        return False

    def result(self, timeout=None):
        return self._keypoints.result(timeout)


def test_the_stops_pnp_made_before_or_after_the_keypoints_gives_the_same_pose(query):
    """``_dense_pose`` makes the stop's PnP first while SIFT's thread is still at work, after the wait
    where it has ended: the two orders give the same cells, PnP and keypoint matches, to the bit."""
    rt, conf, p = query
    assert p.keypoints is not None and p.keypoints.result() is not None     # SIFT done: the PnP after
    after = _dense_pose(p, conf, rt.models, None, {}, {})
    before = _dense_pose(replace(p, keypoints=_StillRunning(p.keypoints)), conf, rt.models, None, {}, {})
    assert not after[0].finest and after[4].ok and len(after[5][0]) >= conf.keypoints_alone_from   # a stop
    for a, b in zip(after[1:6], before[1:6], strict=True):
        if hasattr(a, "pose_c2w"):
            np.testing.assert_array_equal(a.pose_c2w, b.pose_c2w)
            np.testing.assert_array_equal(a.inliers, b.inliers)
        else:
            for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,), strict=True):
                np.testing.assert_array_equal(x, y)


def test_a_query_whose_keypoints_cannot_stand_alone_gets_one_pose_whichever_thread_ends_first(query, monkeypatch):
    """Where the keypoints are too few to stand alone, the stop's PnP that ran while SIFT's thread was
    at work is dropped: the finest level's RANSAC is seeded by nothing, as when SIFT ended first, and
    gives the same pose to the bit (seeded by that PnP, it moved a TUM query's pose by 0.4 mm, run to
    run)."""
    import pipeline.localize as localize_module

    rt, conf, p = query
    seeds = []
    real = localize_module.solve_pnp

    def observed(*args, **kwargs):
        seeds.append(kwargs.get("initial_pose"))
        return real(*args, **kwargs)

    monkeypatch.setattr(localize_module, "solve_pnp", observed)
    never = replace(conf, keypoints_alone_from=len(p.query_keypoints().xy) * len(p.views) + 1)
    ended = _dense_pose(p, never, rt.models, None, {}, {})
    assert len(seeds) == 1 and seeds[-1] is None          # no stop's PnP: the finest RANSAC alone
    running = _dense_pose(replace(p, keypoints=_StillRunning(p.keypoints)), never, rt.models, None, {}, {})
    assert len(seeds) == 3 and seeds[-1] is None          # the stop's (made beside SIFT), then the finest, unseeded
    assert ended[0].finest and running[0].finest and ended[4].ok
    np.testing.assert_array_equal(ended[4].pose_c2w, running[4].pose_c2w)
    np.testing.assert_array_equal(ended[4].inliers, running[4].inliers)


def test_a_second_round_of_keypoints_makes_the_pose_independent_of_the_first_pose(api, icl):
    """The keypoints matched again from their own RANSAC pose (``keypoints_rounds=2``) give the same
    pose from the coarse stop (top-1's, ``stop_top1``) as from the finest level (Net_coords'), to a
    tenth of a millimetre at most; one round leaves them up to a millimetre apart."""
    rt = api.app.state.runtime
    apart = {1: [], 2: []}
    for q in (45, 99, 141):
        conf = method_config("dsm", rt.models)
        p = prepare(decode_image(icl.image(q)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)
        for rounds in (1, 2):
            c = replace(conf, keypoints_rounds=rounds)
            stop = estimate(p, c, rt.models, "dsm", coordinate_map=False)
            full = estimate(p, replace(c, early_levels=0), rt.models, "dsm", coordinate_map=False)
            assert stop.extra["pose_levels"] == 2 and full.extra["pose_levels"] == 3
            apart[rounds].append(pose_errors(stop.pose_c2w, full.pose_c2w)[0])
    assert max(apart[2]) < 2e-4 and 5 * max(apart[2]) < max(apart[1]), apart   # metres: 0.11 mm against 0.82


def test_no_frame_of_a_sequence_stops(query, api, icl):
    """Every estimate of a video frame, the first one and the single-frame one beside the fused one
    too, runs the finest level: the sequence keeps its Net_conf, and the fused and single estimates
    are compared by inlier cells of the same level."""
    from pipeline.localize import localize_video
    from pipeline.sequences import Sequences

    rt, conf, _ = query
    seqs = Sequences()
    for i in (45, 46):
        r = localize_video(decode_image(icl.image(i)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models,
                           seqs, "s", float(i), policy="both", coordinate_map=False)
        assert r.localized and r.extra["pose_levels"] == 3, r.extra
        assert r.dense.finest


def test_the_stops_ransac_runs_on_the_cells_the_first_pose_agrees_with(query):
    """``stop_from_first``: RANSAC over the cells the co-visible retrieval's first pose puts within one
    1/16 cell of their own centre finds the stop's pose from fewer cells; its inliers are counted over
    all of them, and it lands within a few millimetres of the RANSAC over all cells. A first pose that
    agrees with too few cells leaves the stop to that full RANSAC, to the bit."""
    rt, conf, p = query
    assert conf.stop_from_first and p.first_pose is not None
    dense = regress(p.pyr, p.views, replace(conf.dense, learned=False), None, levels=2)
    timings = {}
    pix, pts, _, prior = _cells_pnp(p, conf, dense, timings)
    pix, pts, _, full = _cells_pnp(p, replace(conf, stop_from_first=False), dense, timings)
    near = reprojection_errors(p.first_pose, pix, pts, p.pyr.intrinsics) < 16
    assert 0.2 * len(pix) < near.sum() < len(pix)                      # fewer cells, not a handful
    assert prior.ok and len(prior.inliers) == len(pix)
    assert abs(int(prior.inliers.sum()) - int(full.inliers.sum())) < 0.1 * full.inliers.sum()
    t, deg = pose_errors(prior.pose_c2w, full.pose_c2w)
    assert t < 0.01 and deg < 0.5, (t, deg)
    shifted = p.first_pose.copy()
    shifted[:3, 3] += [0.5, 0.0, 0.0]                                  # half a metre aside: agrees with few
    assert _pnp_from_first(replace(p, first_pose=shifted), conf, pix, pts, 16, conf.min_inliers) is None
    p_off = replace(p, first_pose=shifted)
    fallback = _cells_pnp(p_off, conf, dense, timings)[3]
    np.testing.assert_array_equal(fallback.pose_c2w, full.pose_c2w)
    np.testing.assert_array_equal(fallback.inliers, full.inliers)


def test_the_keypoints_ransacs_take_their_own_floor_and_margin_of_hypotheses(query, monkeypatch):
    """``keypoints_min_iterations`` and ``keypoints_trials_mult`` reach the keypoints' RANSACs, and only
    theirs (the cells' keep pnp.MIN_ITERATIONS and poselib's margin of 3); on keypoints that are mostly
    inliers both change the work, not the pose."""
    import pipeline.localize as localize_module

    rt, conf, p = query
    options = []
    real = localize_module.solve_pnp

    def observed(*args, **kwargs):           # the real solver, its floor and margin noted
        options.append((kwargs.get("min_iterations"), kwargs.get("trials_mult")))
        return real(*args, **kwargs)

    monkeypatch.setattr(localize_module, "solve_pnp", observed)
    low = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
    assert low.extra["refine_matches"]["keypoints_alone"]
    assert (conf.keypoints_min_iterations, conf.keypoints_trials_mult) == (20, 2.0)
    assert options.count((20, 2.0)) >= conf.keypoints_rounds and set(options) == {(None, None), (20, 2.0)}, options
    options.clear()
    high = estimate(p, replace(conf, keypoints_min_iterations=100, keypoints_trials_mult=3.0), rt.models, "dsm",
                    coordinate_map=False)
    assert options.count((100, 3.0)) >= conf.keypoints_rounds and set(options) == {(None, None), (100, 3.0)}, options
    t, deg = pose_errors(low.pose_c2w, high.pose_c2w)
    assert t < 1e-3 and deg < 0.05, (t, deg)


def test_the_cells_ransacs_score_the_pose_before_them_and_the_keypoints_do_not(query, monkeypatch):
    """``cells_ransac_seeded``: the stop's RANSAC is given the first estimate's pose as its first model,
    the finest level's (where the stop's keypoints fall short) the stop's pose, and the keypoints'
    rounds none (they stay independent of where they started); each pose is the unseeded one's within
    a millimetre."""
    import pipeline.localize as localize_module

    rt, conf, p = query
    calls = []
    real = localize_module.solve_pnp

    def observed(*args, **kwargs):           # the real solver, its initial pose and result noted
        result = real(*args, **kwargs)
        calls.append((kwargs.get("initial_pose"), result.pose_c2w))
        return result

    monkeypatch.setattr(localize_module, "solve_pnp", observed)
    alone = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
    assert conf.cells_ransac_seeded and alone.extra["refine_matches"]["keypoints_alone"]
    seeded = [initial for initial, _ in calls if initial is not None]
    assert len(calls) >= 1 + conf.keypoints_rounds and len(seeded) == 1, [c[0] is not None for c in calls]
    np.testing.assert_array_equal(seeded[0], p.first_pose)
    calls.clear()
    short = replace(conf, keypoints_alone_from=alone.extra["refine_matches"]["guided"] + 1)
    on = estimate(p, short, rt.models, "dsm", coordinate_map=False)
    assert on.dense.finest and len(calls) >= 2
    (stop_seed, stop_pose), (finest_seed, _), *keypoints = calls    # the keypoints' RANSACs, where the
    np.testing.assert_array_equal(stop_seed, p.first_pose)          # finest pose matches enough of them
    np.testing.assert_array_equal(finest_seed, stop_pose)
    assert all(initial is None for initial, _ in keypoints)
    for seeded_result, config in ((alone, conf), (on, short)):
        calls.clear()
        plain = estimate(p, replace(config, cells_ransac_seeded=False), rt.models, "dsm", coordinate_map=False)
        assert calls and all(initial is None for initial, _ in calls)
        t, deg = pose_errors(seeded_result.pose_c2w, plain.pose_c2w)
        assert t < 1e-3 and deg < 0.05, (t, deg)


def test_a_wrong_initial_pose_does_not_hold_the_ransac(query):
    """The initial pose is only RANSAC's first model: half a metre off, it agrees with few of the stop's
    cells, and the pose found is the one found without it."""
    rt, conf, p = query
    dense = regress(p.pyr, p.views, replace(conf.dense, learned=False), None, levels=2)
    pix, pts, _, plain = _cells_pnp(p, replace(conf, stop_from_first=False), dense, {})
    off = plain.pose_c2w.copy()
    off[:3, 3] += [0.5, 0.0, 0.0]
    seeded = solve_pnp(pix, pts, p.pyr.intrinsics, conf.pnp_threshold_px, conf.pnp_solver,
                       min_inliers=conf.min_inliers, initial_pose=off)
    agree = reprojection_errors(off, pix, pts, p.pyr.intrinsics) < conf.pnp_threshold_px
    assert seeded.ok and agree.sum() < 0.2 * plain.inliers.sum()
    t, deg = pose_errors(seeded.pose_c2w, plain.pose_c2w)
    assert t < 2e-3 and deg < 0.1, (t, deg)
    assert abs(int(seeded.inliers.sum()) - int(plain.inliers.sum())) <= 0.02 * plain.inliers.sum()


def test_a_smaller_margin_of_hypotheses_draws_fewer_and_finds_the_same_pose(monkeypatch):
    """``solve_pnp(trials_mult=)`` is poselib's margin over its stopping rule: on 600 correspondences,
    a quarter of them wrong, a margin of 1 draws fewer hypotheses than poselib's 3 and the pose is the
    same within a tenth of a millimetre."""
    import poselib

    rng = np.random.default_rng(0)
    k = Intrinsics(525.0, 525.0, 320.0, 240.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, -0.05, 0.2]
    cam = np.column_stack([rng.uniform(-1.5, 1.5, 600), rng.uniform(-1.0, 1.0, 600), rng.uniform(1.5, 4.0, 600)])
    pix = np.column_stack([k.fx * cam[:, 0] / cam[:, 2] + k.cx, k.fy * cam[:, 1] / cam[:, 2] + k.cy])
    pix += rng.normal(0, 0.5, pix.shape)
    wrong = rng.random(600) < 0.25
    pix[wrong] = rng.uniform([0, 0], [640, 480], (int(wrong.sum()), 2))
    world = cam + pose[:3, 3]                 # camera-to-world: no rotation, this translation
    drawn = []
    real = poselib.estimate_absolute_pose

    def counted(*args, **kwargs):
        result = real(*args, **kwargs)
        drawn.append(result[1]["iterations"])
        return result

    monkeypatch.setattr(poselib, "estimate_absolute_pose", counted)
    default, small = (solve_pnp(pix, world, k, 3.0, min_iterations=20, trials_mult=m) for m in (3.0, 1.0))
    assert default.ok and small.ok and drawn[1] < drawn[0], drawn
    for result in (default, small):
        t, deg = pose_errors(result.pose_c2w, pose)
        assert t < 2e-3 and deg < 0.1, (t, deg)
    t, deg = pose_errors(small.pose_c2w, default.pose_c2w)
    assert t < 1e-4 and deg < 0.01, (t, deg)


def test_the_keypoints_last_matching_reuses_the_candidates_before_it_and_matches_the_same(query):
    """``keypoints_reuse``: the last 4 px matching filters the 12 px one's candidates (the pose moved
    them little), and the pose is the one of every matching made afresh, to the bit."""
    rt, conf, p = query
    assert conf.keypoints_reuse
    kept = replace(p)                        # a copy with a matcher of its own
    reused = estimate(kept, conf, rt.models, "dsm", coordinate_map=False)
    assert reused.extra["refine_matches"]["keypoints_alone"] and kept._matcher.reused >= 1
    fresh = replace(p)
    afresh = estimate(fresh, replace(conf, keypoints_reuse=False), rt.models, "dsm", coordinate_map=False)
    assert fresh._matcher is None             # a new matcher for every matching
    np.testing.assert_array_equal(reused.pose_c2w, afresh.pose_c2w)
    assert reused.extra["refine_matches"] == afresh.extra["refine_matches"]


def test_the_query_says_how_long_it_waited_on_sifts_thread_and_what_came_after(query):
    """``keypoints_wait`` is the calling thread's wait for the keypoints, ``after_keypoints`` the time
    from having them to the pose: with SIFT's result 0.3 s late the wait shows it, and a second
    estimate of a query that has its keypoints waits for nothing."""
    import time

    class _Late(_StillRunning):
        def result(self, timeout=None):
            if not getattr(self, "waited", False):
                time.sleep(0.3)
                self.waited = True
            return super().result(timeout)

    rt, conf, p = query
    slow = replace(p, keypoints=_Late(p.keypoints), keypoints_at=None)
    t = time.perf_counter()
    r = estimate(slow, conf, rt.models, "dsm", coordinate_map=False)
    wall = 1e3 * (time.perf_counter() - t)
    assert r.localized
    assert 300 <= r.timings_ms["keypoints_wait"] <= wall
    assert 0 < r.timings_ms["after_keypoints"] < wall - r.timings_ms["keypoints_wait"]
    again = estimate(slow, conf, rt.models, "dsm", coordinate_map=False)
    assert again.timings_ms["keypoints_wait"] == 0.0 and again.timings_ms["after_keypoints"] > 0
    np.testing.assert_array_equal(again.pose_c2w, r.pose_c2w)
