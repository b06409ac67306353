"""Per-frame, sub-cell correspondences (pipeline/refine.py): the geometry on constructed grids, and
the real fine matcher placing real ICL points inside their cells."""
import numpy as np
import pytest

from pipeline.camera import pose_errors
from pipeline.dense import DenseConfig, regress
from pipeline.localize import cell_centres
from pipeline.models import load_models
from pipeline.pnp import refine_pose, solve_pnp
from pipeline.refine import CELL, correspondences, interpolate, spread


def plane_grid(depth: np.ndarray) -> np.ndarray:
    """(60, 80, 3) camera-frame points of the cell centres of a 480x640 camera (fx 500) seeing
    ``depth`` (60, 80) metres along each centre's ray."""
    c = cell_centres(60, 80)
    return np.stack([(c[..., 0] - 319.5) / 500 * depth, (c[..., 1] - 239.5) / 500 * depth, depth], -1)


def test_spread_keeps_a_covering_subset_within_budget():
    cells = np.zeros((60, 80), bool)
    cells[10:50, 5:75] = True
    kept = spread(cells, 500)
    assert kept.sum() == 500 and not (kept & ~cells).any()
    rows = np.flatnonzero(kept.any(axis=1))
    assert rows.min() <= 11 and rows.max() >= 48                      # spans the mask, not its top rows
    assert np.array_equal(kept, spread(cells, 500))                   # deterministic
    assert np.array_equal(spread(cells, 10_000), cells)               # under budget: all of them


def test_fine_matcher_choice_falls_back_to_the_one_that_ships(tmp_path, models):
    """An export folder made before fine_int8.onnx existed still refines sub-cell (with its float32
    matcher, whatever the method asks), and one with both serves each as asked."""
    import shutil

    from model_export import ARTIFACTS

    for name in ("xfeat.onnx", "vlad_codebook.npy", "fine.onnx"):
        shutil.copyfile(ARTIFACTS / name, tmp_path / name)
    old = load_models(tmp_path, threads=1)
    assert old.fine is None and old.fine_float is not None
    assert old.fine_matcher(True) is old.fine_float and old.fine_matcher(False) is old.fine_float
    assert models.fine_matcher(True) is models.fine and models.fine_matcher(False) is models.fine_float
    assert models.fine is not models.fine_float


def test_interpolation_is_exact_on_a_plane_and_refuses_an_edge():
    xyz = plane_grid(np.full((60, 80), 2.0))
    rng = np.random.default_rng(0)
    px = rng.uniform([8, 8], [630, 470], (200, 2))
    pts, ok = interpolate(xyz, np.eye(4), px)
    assert ok.all()
    truth = np.stack([(px[:, 0] - 319.5) / 500 * 2.0, (px[:, 1] - 239.5) / 500 * 2.0, np.full(200, 2.0)], -1)
    np.testing.assert_allclose(pts, truth, atol=1e-9)
    step = np.full((60, 80), 2.0)
    step[:, 40:] = 3.0                                                 # a depth edge between columns 39 and 40
    pts, ok = interpolate(plane_grid(step), np.eye(4), np.array([[CELL * 39.5 + 3.5, 200.0], [100.0, 200.0]]))
    assert ok.tolist() == [False, True]
    hole = xyz.copy()
    hole[20, 20] = np.nan
    _, ok = interpolate(hole, np.eye(4), np.array([[CELL * 20 + 1, CELL * 20 + 1]]))
    assert not ok[0]


def _true_centres(frame) -> np.ndarray:
    """World points of the query's cell-centre pixels from its own depth (the four pixels around each
    centre, where they agree); NaN elsewhere."""
    c = cell_centres(60, 80)
    k, d = frame.intrinsics, frame.depth_m
    corners = []
    for dy in (0, 1):
        for dx in (0, 1):
            u = np.floor(c[..., 0]).astype(int) + dx
            v = np.floor(c[..., 1]).astype(int) + dy
            z = np.where(d[v, u] > 0, d[v, u], np.nan)
            corners.append(np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], -1))
    corners = np.stack(corners)
    z = corners[..., 2]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z).all(0) & (z.max(0) < 1.05 * z.min(0))
    pts = corners.mean(0) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
    return np.where(ok[..., None], pts, np.nan)


@pytest.fixture(scope="module")
def models():
    return load_models(threads=1)


@pytest.fixture(scope="module")
def fine(models):
    assert models.fine is not None, "fine_int8.onnx must ship in model_export/artifacts"
    return models.fine


@pytest.mark.parametrize("int8", [True, False], ids=["int8", "float32"])
def test_fine_matcher_places_real_points_inside_their_cells(icl_frames, icl_views, models, int8):
    """Given the true coordinate map of ICL frame 30, every retrieved frame's correspondence to a cell
    centre is a third closer to the truth with the fine matcher than the matched cell's own point
    (measured: median 1.27 vs 1.87 cm, 1.28 with the served int8 matcher; the five frames are 10-30
    frames from the query)."""
    fine = models.fine_matcher(int8)
    assert fine is (models.fine if int8 else models.fine_float) and fine is not None
    query, views = icl_views
    truth = _true_centres(icl_frames[30])
    use = np.isfinite(truth[..., 0])
    centres = cell_centres(60, 80)
    errors = {}
    for name, matcher in (("fine", fine), ("cell", None)):
        pix, pts = correspondences(np.nan_to_num(truth), query.feats[-1], views, matcher, use, centres)
        cell = ((pix[:, 1] - 3.5) / CELL).round().astype(int) * 80 + ((pix[:, 0] - 3.5) / CELL).round().astype(int)
        errors[name] = np.linalg.norm(pts - truth.reshape(-1, 3)[cell], axis=1)
        assert len(pts) > 3 * use.sum()                                # most cells, in most of the 5 frames
    print({k: float(np.median(v)) for k, v in errors.items()})
    assert np.median(errors["fine"]) < 0.8 * np.median(errors["cell"])


def test_refined_pose_stays_on_the_truth(icl_frames, icl_views, models, fine):
    """The map's RANSAC pose, refined on all frames' correspondences, stays within a centimetre of the
    truth on exact data (where the map's pose is already that close)."""
    query, views = icl_views
    dense = regress(query, views, DenseConfig(learned=True), models.heads)
    use = dense.support & (dense.confidence >= 0.3)
    centres = cell_centres(60, 80)
    pnp = solve_pnp(centres[use], dense.coords_world[use], query.intrinsics, 6.0)
    assert pnp.ok
    cells = np.zeros(use.shape, bool)
    cells[use] = pnp.inliers
    pix, pts = correspondences(dense.coords_world, query.feats[-1], views, fine, spread(cells, 1000), centres)
    pose = refine_pose(pnp.pose_c2w, pix, pts, query.intrinsics, 6.0, "TRUNCATED")
    t, r = pose_errors(pose, icl_frames[30].pose)
    assert t < 0.01 and r < 0.5, (t, r)
    # the refinement moves the pose (it is not a no-op) but not far
    t_move, _ = pose_errors(pose, pnp.pose_c2w)
    assert 0 < t_move < 0.01


def test_reprojection_errors_measure_pixels_and_refuse_points_behind():
    from pipeline.camera import Intrinsics
    from pipeline.pnp import reprojection_errors

    k = Intrinsics(500.0, 500.0, 319.5, 239.5)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.0, 0.0]                                      # camera 10 cm along x
    pts3d = np.array([[0.1, 0.0, 2.0], [0.3, 0.2, 4.0], [0.1, 0.0, -1.0]])
    pix = np.array([[319.5, 239.5], [319.5 + 25.0 + 3.0, 239.5 + 25.0 - 4.0], [319.5, 239.5]])
    np.testing.assert_allclose(reprojection_errors(pose, pix, pts3d, k), [0.0, 5.0, np.inf])


def test_keypoints_standing_alone_set_the_loss_threshold_from_their_own_residuals(api, icl):
    """Where enough keypoints match near the map's pose to refine it alone, the threshold of their
    RANSAC and refinement is scaled to their median residual at that pose, not to the cells' (which
    Net_coords' smoother map makes smaller: it tightened dsm's keypoint RANSAC below top1's)."""
    from dataclasses import replace

    from pipeline import sparse
    from pipeline.camera import Intrinsics
    from pipeline.frames import decode_image
    from pipeline.localize import estimate, prepare
    from pipeline.methods import method_config
    from pipeline.pnp import reprojection_errors

    rt = api.app.state.runtime
    conf = replace(method_config("dsm", rt.models), early_levels=0, keypoints_rounds=1)   # one round, from the finest map
    p = prepare(decode_image(icl.image(45)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)
    k = p.pyr.intrinsics
    own = estimate(p, conf, rt.models, "dsm")
    cells = estimate(p, replace(conf, keypoints_own_noise=False), rt.models, "dsm")
    at_map = estimate(p, replace(conf, refine=False), rt.models, "dsm")     # the same seeded RANSAC: the map's pose
    assert own.extra["refine_matches"]["keypoints_alone"]
    guided = sparse.matches_by_projection(p.query_keypoints(), p.views, at_map.pose_c2w, k, conf.guided_radius_px,
                                          conf.disc_ratio(p.keypoint_kind))
    assert own.extra["refine_noise_px"] == pytest.approx(
        float(np.median(reprojection_errors(at_map.pose_c2w, guided[0], guided[1], k))))
    assert cells.extra["refine_noise_px"] == pytest.approx(float(np.median(reprojection_errors(
        at_map.pose_c2w, at_map.extra["inliers_px"], at_map.extra["inliers_xyz"], k))))
    assert own.extra["refine_noise_px"] != pytest.approx(cells.extra["refine_noise_px"])
    for r in (own, cells):
        t, deg = pose_errors(r.pose_c2w, icl.pose(45))
        assert t < 0.02 and deg < 1.0, (t, deg)


def test_the_last_discs_distance_gate_drops_the_lone_candidates_that_look_unlike():
    """A query keypoint whose own point is missing from a frame still has a lone candidate in its disc,
    and a lone candidate passes the ratio test whatever it looks like: the gate drops exactly the pairs
    whose descriptor distance is over its multiple of the chosen pairs' median, and only them."""
    from types import SimpleNamespace

    from pipeline import sparse
    from pipeline.camera import Intrinsics

    rng = np.random.default_rng(3)
    k = Intrinsics(500.0, 500.0, 320.0, 240.0)
    q_xy = rng.uniform(40, 600, (200, 2)).astype(np.float32)
    q_desc = rng.integers(0, 60, (200, 128)).astype(np.uint8)
    s_desc = q_desc.copy()
    s_desc[:150] = np.clip(s_desc[:150].astype(int) + rng.integers(-4, 5, (150, 128)), 0, 255)   # their twins
    s_desc[150:] = rng.integers(0, 60, (50, 128))            # a neighbour's point in their place: unlike
    s_xy = q_xy + rng.normal(0, 0.5, q_xy.shape)
    z = rng.uniform(1.5, 3.0, 200)
    xyz = np.stack([(s_xy[:, 0] - k.cx) / k.fx * z, (s_xy[:, 1] - k.cy) / k.fy * z, z], axis=1)
    view = SimpleNamespace(kp_xyz=xyz, kp_desc=s_desc)
    kp = sparse.Keypoints(q_xy, q_desc)
    every = sparse.ProjectionMatcher(kp, [view], k).match(np.eye(4), 4.0, 0.9)
    gated = sparse.ProjectionMatcher(kp, [view], k).match(np.eye(4), 4.0, 0.9, distance_gate=1.25)
    assert len(every[0]) == 200                              # the unlike ones pass the ratio test, alone in their disc
    kept = {tuple(p) for p in gated[1].round(9).tolist()}
    assert kept == {tuple(p) for p in xyz[:150].round(9).tolist()}


def test_the_last_discs_distance_gate_keeps_fewer_pairs_that_are_off_at_the_truth(api, icl):
    """On a real ICL query through the real store: of the keypoints' last 4 px disc from the final pose,
    the gate keeps a smaller share of the pairs that the true pose puts more than 3 px off, and the pose
    it gives stays on the truth."""
    from dataclasses import replace

    from pipeline.camera import Intrinsics
    from pipeline.frames import decode_image
    from pipeline.localize import estimate, prepare
    from pipeline.methods import method_config
    from pipeline.pnp import reprojection_errors

    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    assert conf.guided_last_distance > 0                     # the default gates
    shares = []
    for i in (45, 99, 153):
        p = prepare(decode_image(icl.image(i)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)
        gated = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
        every = estimate(replace(p), replace(conf, guided_last_distance=0.0), rt.models, "dsm", coordinate_map=False)
        assert gated.extra["refine_matches"]["keypoints_alone"]
        assert gated.extra["refine_matches"]["guided_last"] < every.extra["refine_matches"]["guided_last"]
        t, deg = pose_errors(gated.pose_c2w, icl.pose(i))
        assert t < 0.02 and deg < 1.0, (i, t, deg)
        matcher = p.keypoint_matcher(False)
        for gate in (0.0, conf.guided_last_distance):
            pix, pts = matcher.match(every.pose_c2w, conf.guided_last_radius_px, conf.disc_ratio(p.keypoint_kind), gate)
            shares.append(float(np.mean(reprojection_errors(icl.pose(i), pix, pts, p.pyr.intrinsics) > 3.0)))
    every_share, gated_share = np.mean(shares[0::2]), np.mean(shares[1::2])
    assert gated_share < 0.8 * every_share, shares


def test_the_sift_layers_ratio_test_is_its_own_and_reaches_every_disc(api, icl):
    """``guided_ratio_sift`` (0.93 for `dsm` and `top1`) on a sift scene, ``guided_ratio`` (0.9) on any
    other layer. On real ICL queries through the real store: the looser test keeps every pair of the
    stricter one and more, and a query's discs use it (more pairs matched near the stop's pose than
    with ``guided_ratio_sift=0``), its pose still on the truth. Why 0.93 is the default is the tuning
    protocol's to say (docs/history/accuracy.md, "The discs' ratio test"), not this test's."""
    from dataclasses import replace

    from pipeline.camera import Intrinsics
    from pipeline.frames import decode_image
    from pipeline.localize import estimate, prepare
    from pipeline.methods import METHODS, method_config, parse_method

    assert METHODS["dsm"].disc_ratio("sift") == METHODS["top1"].disc_ratio("sift") == 0.93
    assert METHODS["dsm"].disc_ratio("aliked") == METHODS["dsm"].guided_ratio == 0.9
    assert parse_method("dsm+guided_ratio_sift=0").disc_ratio("sift") == 0.9
    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    rows = lambda m: {tuple(x) for x in np.round(np.hstack(m), 6).tolist()}
    for i in (45, 99, 153):
        p = prepare(decode_image(icl.image(i)), Intrinsics(**icl.K), rt.store, api.icl_scene, rt.models, conf)
        assert p.keypoint_kind == "sift"
        matcher = p.keypoint_matcher(False)
        strict = rows(matcher.match(icl.pose(i), conf.guided_radius_px, 0.9))
        loose = rows(matcher.match(icl.pose(i), conf.guided_radius_px, conf.disc_ratio(p.keypoint_kind)))
        assert strict < loose, i
        ours = estimate(p, conf, rt.models, "dsm", coordinate_map=False)
        before = estimate(replace(p), replace(conf, guided_ratio_sift=0.0), rt.models, "dsm", coordinate_map=False)
        assert ours.extra["refine_matches"]["guided"] > before.extra["refine_matches"]["guided"], i
        t, deg = pose_errors(ours.pose_c2w, icl.pose(i))
        assert t < 0.02 and deg < 1.0, (i, t, deg)
