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
from pipeline.frames import decode_image
from pipeline.localize import (_cells_pose, _early_levels, _refined_pose, _regress, _stop_config, _verified,
                                _whole_image_check, estimate, method_config, prepare)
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


def _checked(rt, conf, p, pose: np.ndarray) -> tuple[np.ndarray, str]:
    """The query's dense stop, as the pipeline makes it, with its pose replaced by ``pose``, then the
    check and the keypoints from each start: (the final pose, which start it came from)."""
    dense = _regress(p, _stop_config(conf), rt.models, None, {}, levels=_early_levels(conf))
    pix, pts, use, pnp, _ = _cells_pose(p, conf, dense, {})
    pnp = replace(pnp, pose_c2w=pose)
    guided = sparse.matches_by_projection(p.query_keypoints(), p.views, pose, p.pyr.intrinsics, conf.guided_radius_px)
    extra = {}
    rival = _whole_image_check(p, conf, pnp, {}, extra)
    refined = _refined_pose(p, conf, rt.models, dense, use, pix, pts, pnp, guided)
    if rival is not None:
        refined = _verified(p, conf, rt.models, dense, use, pix, pts, pnp, refined, rival, extra)
    return refined[0], extra["whole_image_check"]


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
    pose, won = _checked(rt, conf, p, _cells_pose(p, conf, first, {})[3].pose_c2w)
    assert won == "dense"
    np.testing.assert_array_equal(pose, good.pose_c2w)
    # checked on every query (a threshold above any count), a right pose comes out the same
    always = estimate(p, replace(conf, whole_image_check_below=10 ** 6), rt.models, "dsm", coordinate_map=False)
    assert always.extra["whole_image_check"] == "dense"
    np.testing.assert_array_equal(always.pose_c2w, good.pose_c2w)


def test_a_query_a_metre_from_the_map_is_localized_over_http_and_counted(fresh, icl):
    """A scene of ICL frames 0-96 (every 6th) and frame 203, 1.0 m from the nearest of them and turned
    26°: without the check the keypoints settle near the stop's pose, 96 cm off (1.2 cm with it). And
    frame 188, as far, whose dense pose is right and whose whole-image pose is 1.4 m off: judged at the
    two starts the whole-image pose won (the RANSAC optimum of the very matches it was judged on), and
    the query ended 1.4 m off; judged after the keypoints, the dense pose is kept (2.4 cm)."""
    sid = fresh.icl_scene("icl-first-part", icl, range(0, 97, 6))
    kept = 'dsmloc_first_pose_checks_total{{kept="{}",method="dsm"}}'
    text = fresh.c.get("/metrics").text
    before = {won: metric_sample(text, kept.format(won), default=0.0) for won in ("whole_image", "dense")}
    for frame, won in ((203, "whole_image"), (188, "dense")):
        r = fresh.localize(sid, icl.image(frame), icl.K, method="dsm")
        assert r.status_code == 200 and r.json()["localized"], r.text
        t, deg = pose_errors(np.asarray(r.json()["pose"]["camera_to_world"]), icl.pose(frame))
        assert t < 0.05 and deg < 2.0, (frame, t, deg)
        assert metric_sample(fresh.c.get("/metrics").text, kept.format(won)) == before[won] + 1, frame
    rt = fresh.app.state.runtime
    unchecked = replace(method_config("dsm", rt.models), whole_image_check_below=0)
    off = estimate(prepare(decode_image(icl.image(203)), Intrinsics(**icl.K), rt.store, sid, rt.models, unchecked),
                   unchecked, rt.models, "dsm", coordinate_map=False)
    assert pose_errors(off.pose_c2w, icl.pose(203))[0] > 0.15
