"""The coordinate map matched again from the pose (pipeline/posed_map.py): on constructed surfaces with
known answers, and on real ICL frames through the real backbone."""
import numpy as np

from pipeline.camera import Intrinsics
from pipeline.correlation import SceneView, level_intrinsics
from pipeline.features import STRIDES
from pipeline.posed_map import rematch
from pipeline.scene_coords import coordinate_pyramid

K = Intrinsics(520.0, 520.0, 319.5, 239.5)


def _plane_view(z: float, feats: np.ndarray, pose: np.ndarray = np.eye(4)) -> SceneView:
    """A frame at ``pose`` that sees a fronto-parallel plane ``z`` metres ahead, every cell with the
    features ``feats`` (h, w, C) at the finest level (coarser levels unused here)."""
    h, w = feats.shape[:2]
    kl = level_intrinsics(K, len(STRIDES) - 1)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    cam = np.stack([(u - kl.cx) / kl.fx * z, (v - kl.cy) / kl.fy * z, np.full((h, w), z)], -1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    levels = len(STRIDES)
    return SceneView([feats.astype(np.float16)] * levels, [world.astype(np.float32)] * levels, pose, K)


def _unit(rng, h, w, c=64):
    f = rng.normal(size=(h, w, c)).astype(np.float32)
    return f / np.linalg.norm(f, axis=-1, keepdims=True)


def test_each_cell_takes_the_surface_its_feature_matches_not_the_nearest():
    """Two frames at the query's pose, one seeing a plane at 2 m, one at 3 m (as a gap and a wall seen
    through it would): every query cell projects onto both, and the correlation decides."""
    rng = np.random.default_rng(0)
    h, w = 480 // STRIDES[-1], 640 // STRIDES[-1]
    near, far = _unit(rng, h, w), _unit(rng, h, w)
    views = [_plane_view(2.0, near), _plane_view(3.0, far)]
    query = np.where((np.arange(w) < w // 2)[None, :, None], near, far)     # left half near, right far
    wrong = np.full((h, w, 3), np.nan, np.float32)                          # a map the pose rejects
    out, posed = rematch(wrong, query, views, np.eye(4), K)
    assert posed.all()
    assert np.allclose(out[:, : w // 2, 2], 2.0, atol=1e-4)
    assert np.allclose(out[:, w // 2:, 2], 3.0, atol=1e-4)
    # the points lie on the rays through the cells' centres
    kl = level_intrinsics(K, len(STRIDES) - 1)
    u = kl.fx * out[..., 0] / out[..., 2] + kl.cx
    assert np.allclose(u, np.arange(w)[None, :], atol=1e-3)
    nearest, _ = rematch(wrong, query, views, np.eye(4), K, score="nearest")
    assert np.allclose(nearest[..., 2], 2.0, atol=1e-4)


def test_estimates_the_pose_accepts_are_kept_and_cells_no_point_reaches_are_left_alone():
    rng = np.random.default_rng(1)
    h, w = 480 // STRIDES[-1], 640 // STRIDES[-1]
    feats = _unit(rng, h, w)
    shifted = np.eye(4)
    shifted[0, 3] = 0.8       # the frame sits 0.8 m to the right: its column j is the query's j + 26
    view = _plane_view(2.0, feats, shifted)
    own = _plane_view(2.0, feats).xyz[-1] + np.float32(0.01)    # 1 cm off in x: the pose accepts it
    out, posed = rematch(own, feats, [view], np.eye(4), K, keep_px=8.0)
    assert not posed.any() and np.array_equal(out, own)
    far_off = own + np.array([0.5, 0, 0], np.float32)           # 50 cm off: rejected where a point lands
    out, posed = rematch(far_off, np.roll(feats, 26, axis=1), [view], np.eye(4), K, keep_px=8.0)
    # points land in columns 26 and up; column 25, next to them, is a hole they fill; the rest is left
    assert posed[:, 25:].all() and not posed[:, :25].any()
    assert np.array_equal(out[~posed], far_off[~posed])
    assert np.allclose(out[posed][:, 2], 2.0, atol=1e-4)


def test_a_real_frame_gets_its_own_geometry_back_from_its_neighbours(icl_views, icl_frames):
    """ICL frame 30 at its true pose, with a map that is wrong everywhere: the frames around it give
    nearly every cell a point, and those points are where the frame's own depth puts them."""
    pyr, views = icl_views
    q = icl_frames[30]
    truth = coordinate_pyramid(q.depth_m, q.intrinsics, q.pose)[-1]
    wrong = np.zeros_like(truth)
    out, posed = rematch(wrong, pyr.feats[-1], views, q.pose, pyr.intrinsics)
    known = np.isfinite(truth[..., 0])
    err = np.linalg.norm(out - truth, axis=-1)
    assert posed[known].mean() > 0.9
    assert np.mean(err[known & posed] < 0.10) > 0.95
    assert np.median(err[known & posed]) < 0.02


def test_a_query_map_gets_better_from_the_pose_and_from_more_frames(api, icl):
    """ICL query 45 through the real pipeline and store, matched to its last retrieved frame alone, which
    sees part of its view: the map matched again from the pose has more cells within 10 cm than the
    dense stage's (89 -> 91 %), and far more with frames chosen to cover the view (99 %); the pose is
    the same in all three (the map's frames are not the pose's)."""
    from dataclasses import replace

    from pipeline.camera import Intrinsics, pose_errors
    from pipeline.frames import decode_image
    from pipeline.localize import estimate, prepare
    from pipeline.methods import method_config

    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    assert conf.pose_map and conf.pose_map_frames == 5
    k = Intrinsics(**icl.K)
    p = prepare(decode_image(icl.image(45)), k, rt.store, api.icl_scene, rt.models, conf)
    p.views, p.retrieved = p.views[-1:], p.retrieved[-1:]   # one frame: it sees part of the query's view
    truth = coordinate_pyramid(icl.depth_m(45), k, icl.pose(45))[-1]
    known = np.isfinite(truth[..., 0])
    share = {}
    for name, c in (("none", replace(conf, pose_map=False)), ("retrieved", replace(conf, pose_map_frames=0)),
                    ("more", conf)):
        r = estimate(p, c, rt.models, "dsm")
        share[name] = np.mean(np.linalg.norm(r.dense.coords_world - truth, axis=-1)[known] < 0.10)
        share[name + " pose"] = pose_errors(r.pose_c2w, icl.pose(45))
    assert share["none"] < share["retrieved"] < share["more"] - 0.03, share
    assert share["none pose"] == share["retrieved pose"] == share["more pose"]
