"""The whole-image check of a weak first pose (``MethodConfig.whole_image_check_below``): keypoints
matched in discs around a pose tens of centimetres off still find hundreds of candidates and settle
near it, so where the dense stage's stop keeps few inlier cells the keypoints also go on from the pose
of the keypoints matched over the whole image, and the final pose that explains more of those matches
is kept. On the real ICL scene and the real ONNX models."""
from dataclasses import replace

import cv2
import numpy as np
import pytest

from pipeline import sparse
from pipeline.camera import Intrinsics, pose_errors
from pipeline.dense import regress
from pipeline.frames import decode_image
from pipeline.localize import (_cells_pnp, _early_levels, _guided, _refined_pose, _regress, _stop_config, _verified,
                                _whole_image_check, estimate, prepare)
from pipeline.methods import method_config
from tests.conftest import metric_sample


@pytest.fixture(scope="module")
def query(api, icl):
    """ICL frame 99 prepared for ``dsm`` against the session's ICL scene: (runtime, conf, prepared)."""
    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    return rt, conf, prepare(decode_image(icl.image(99)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)


def _moved(pose: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """``pose`` with its centre moved sideways and turned about the camera's y axis."""
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ cv2.Rodrigues(np.array([0.0, np.radians(degrees), 0.0]))[0]
    out[:3, 3] += metres * pose[:3, 0]
    return out


def _from_each(rt, conf, p, pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, str]:
    """The query's dense stop, as the pipeline makes it (its pose replaced by ``pose`` where given),
    then the check and the keypoints from each start: (the final pose from the dense start, the one
    from the whole-image pose or None, which of the two the check kept)."""
    dense = _regress(p, _stop_config(conf), rt.models, None, {}, levels=_early_levels(conf))
    pix, pts, use, pnp = _cells_pnp(p, conf, dense, {})
    guided = _guided(p, conf, pnp, {})
    if pose is not None:
        pnp = replace(pnp, pose_c2w=pose)
        guided = sparse.matches_by_projection(p.query_keypoints(), p.views, pose, p.pyr.intrinsics,
                                              conf.guided_radius_px)
    extra = {}
    rivals = _whole_image_check(p, conf, pnp, {}, extra)
    ours = _refined_pose(p, conf, rt.models, dense, use, pix, pts, pnp, guided)
    if rivals is None:
        return ours[0], None, extra["whole_image_check"]
    (rival,) = rivals
    theirs = _refined_pose(p, conf, rt.models, dense, use, pix, pts, rival.start, rival.guided)
    kept = _verified(p, conf, rt.models, dense, use, pix, pts, ours, rivals, extra)
    assert kept is ours or kept[0].tobytes() == theirs[0].tobytes()
    return ours[0], theirs[0], extra["whole_image_check"]


def _checked(rt, conf, p, pose: np.ndarray) -> tuple[np.ndarray, str]:
    """:func:`_from_each` on a first pose ``pose``: (the final pose the check kept, which start it came from)."""
    ours, theirs, won = _from_each(rt, conf, p, pose)
    return (theirs if won == "whole_image" else ours), won


def test_a_first_pose_far_off_gives_way_to_the_whole_image_pose(query, icl):
    rt, conf, p = query
    truth = icl.pose(99)
    off = _moved(truth, 0.3, 4.0)
    near_off = sparse.matches_by_projection(p.query_keypoints(), p.views, off, p.pyr.intrinsics, conf.guided_radius_px)
    assert len(near_off[0]) >= 100           # discs around a wrong pose still find candidates: the failure
    pose, won = _checked(rt, conf, p, off)
    assert won == "whole_image"
    t, deg = pose_errors(pose, truth)
    assert t < 0.03 and deg < 1.0, (t, deg)


def test_a_right_first_pose_is_kept(query, icl):
    rt, conf, p = query
    good = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
    assert good.extra.get("whole_image_check") is None     # frame 99 keeps hundreds of cells: no check
    first = _regress(p, _stop_config(conf), rt.models, None, {}, levels=_early_levels(conf))
    pose, won = _checked(rt, conf, p, _cells_pnp(p, conf, first, {})[3].pose_c2w)
    assert won == "dense"
    np.testing.assert_array_equal(pose, good.pose_c2w)
    # checked on every query (a threshold above any count), a right pose comes out the same
    always = estimate(p, replace(conf, whole_image_check_below=10 ** 6), rt.models, "dsm", coordinate_map=False)
    assert always.extra["whole_image_check"] == "dense"
    np.testing.assert_array_equal(always.pose_c2w, good.pose_c2w)


def test_far_queries_are_localized_over_http_and_counted(fresh, icl):
    """A scene of ICL frames 0-20 (every 2nd), queried with frames about a metre from the nearest of
    them and turned 25-30° (the far split's queries, evaluation/splits/icl_livingroom1_far.json).
    Frame 203: from the dense stop's pose the keypoints settle 21 cm off, from the whole-image pose
    1.0 cm off, and the check keeps the latter. Frame 200: from the whole-image pose they settle more
    than a metre off, from the dense stop's 0.6 cm off, and the check keeps the dense one. Judged at
    the two starts instead (the previous release's rule), a whole-image pose like 200's won on a
    sparser map, since it is the RANSAC optimum of the very matches it was judged on."""
    sid = fresh.icl_scene("icl-far-map", icl, range(0, 21, 2))
    kept = 'dsmloc_first_pose_checks_total{{kept="{}",method="dsm"}}'
    rt = fresh.app.state.runtime
    conf = method_config("dsm", rt.models)
    for frame, won, other_off in ((203, "whole_image", 0.15), (200, "dense", 0.5)):
        before = metric_sample(fresh.c.get("/metrics").text, kept.format(won), default=0.0)
        r = fresh.localize(sid, icl.image(frame), icl.K, method="dsm")
        assert r.status_code == 200 and r.json()["localized"], r.text
        t, deg = pose_errors(np.asarray(r.json()["pose"]["camera_to_world"]), icl.pose(frame))
        assert t < 0.05 and deg < 2.0, (frame, t, deg)
        assert metric_sample(fresh.c.get("/metrics").text, kept.format(won)) == before + 1, frame
        # the start the check turned down leads the keypoints far off: the choice is what mattered
        ours, theirs, chosen = _from_each(rt, conf, prepare(decode_image(icl.image(frame)), Intrinsics(**icl.K),
                                                            rt.store, sid, rt.models, conf))
        assert chosen == won and theirs is not None
        assert pose_errors(ours if won == "whole_image" else theirs, icl.pose(frame))[0] > other_off, frame


def test_a_weak_stop_gets_the_finest_maps_pose_as_a_third_start(fresh, icl):
    """``finest_start``: where the stop keeps few inlier cells, the finest map's pose (the dense stage gone
    on from the stop) is a third start, judged with the other two after the keypoints. On a sparse ICL
    map (frames 0-20, every 2nd) and the far queries a metre from it, frames 194 and 197 keep it and land
    within 2 cm, where the check without it kept poses 26 and 13 cm off (the whole-image start's and the
    stop's): from the two other starts frame 194's keypoints land further off (197's, since the sift
    layer's looser ratio test, within 2 cm from one of them too)."""
    sid = fresh.icl_scene("icl-far-map", icl, range(0, 21, 2))
    rt = fresh.app.state.runtime
    conf = method_config("dsm", rt.models)
    assert conf.finest_start
    for frame in (194, 197):
        p = prepare(decode_image(icl.image(frame)), Intrinsics(**icl.K), rt.store, sid, rt.models, conf)
        r = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
        assert r.extra["whole_image_check"] == "finest", frame
        t, deg = pose_errors(r.pose_c2w, icl.pose(frame))
        assert t < 0.02 and deg < 1.5, (frame, t, deg)
        # the two other starts, from the same query
        ours, theirs, _ = _from_each(rt, conf, prepare(decode_image(icl.image(frame)), Intrinsics(**icl.K),
                                                       rt.store, sid, rt.models, conf))
        assert theirs is not None
        if frame == 194:
            for other in (ours, theirs):
                assert pose_errors(other, icl.pose(frame))[0] > 0.05, frame
    # over HTTP, the same pose, counted by the start it kept
    kept = 'dsmloc_first_pose_checks_total{kept="finest",method="dsm"}'
    before = metric_sample(fresh.c.get("/metrics").text, kept, default=0.0)
    answer = fresh.localize(sid, icl.image(194), icl.K, method="dsm")
    assert answer.status_code == 200 and answer.json()["localized"], answer.text
    assert pose_errors(np.asarray(answer.json()["pose"]["camera_to_world"]), icl.pose(194))[0] < 0.02
    assert metric_sample(fresh.c.get("/metrics").text, kept) == before + 1
    # with the coordinate map asked for, the finest level the check made is the map's (not made again):
    # the same pose, and the network's map the finest level gone on from the stop, to the bit
    p = prepare(decode_image(icl.image(197)), Intrinsics(**icl.K), rt.store, sid, rt.models, conf)
    with_map = estimate(p, conf, rt.models, "dsm")
    np.testing.assert_array_equal(with_map.pose_c2w, r.pose_c2w)
    assert with_map.dense is p._finest[1]
    stop = _regress(p, _stop_config(conf), rt.models, None, {}, levels=_early_levels(conf))
    again = regress(p.pyr, p.views, conf.dense, rt.models.heads, None, start=stop)
    np.testing.assert_array_equal(with_map.dense.network_coords, again.coords_world)
