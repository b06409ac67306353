"""The coordinate map's ceiling: which query cells the retrieved frames hold a point for."""
import numpy as np
import pytest

from evaluation.metrics import CONFIDENT_KEY, CONFIDENT_SHARE_KEY, REACHABLE_KEY, summarize
from evaluation.reachable import reachable_errors
from pipeline.camera import Intrinsics
from pipeline.correlation import SceneView
from pipeline.features import INPUT_HW
from pipeline.scene_coords import coordinate_pyramid

K = Intrinsics(500.0, 500.0, 319.5, 239.5)


def wall_view(x_m: float, depth=None) -> tuple[SceneView, np.ndarray]:
    """A frame at (x_m, 0, 0) facing a flat wall 2 m ahead, and its finest true coordinates."""
    pose = np.eye(4)
    pose[0, 3] = x_m
    depth = np.full(INPUT_HW, 2.0, np.float32) if depth is None else depth
    xyz = coordinate_pyramid(depth, K, pose)
    return SceneView([None] * 3, xyz, pose, K), xyz[-1]


def test_the_same_view_reaches_every_cell():
    view, truth = wall_view(0.0)
    err = reachable_errors(truth, [view])
    assert err.shape == (truth.shape[0] * truth.shape[1],)
    assert np.all(err < 1e-4)


def test_cells_beyond_the_frames_or_their_depth_are_out_of_reach():
    _, truth = wall_view(0.0)
    shifted, _ = wall_view(1.0)                  # sees the wall 1 m to the right: the left part is outside
    err = reachable_errors(truth, [shifted])
    x, edge = truth[..., 0].reshape(-1), 1.0 - 2.0 * 320 / 500   # the shifted frame's left border on the wall
    np.testing.assert_allclose(err[x < edge - 0.05], edge - x[x < edge - 0.05], atol=0.02)   # to its nearest cell
    assert np.all(err[x > edge + 0.05] < 0.01)
    holes = np.full(INPUT_HW, 2.0, np.float32)
    holes[:, :320] = np.nan                      # the same place without depth on its left half
    blind, _ = wall_view(0.0, holes)
    both = reachable_errors(truth, [shifted, blind])
    assert np.all(both[x > 0.0] < 0.01) and np.mean(both > 0.1) > 0.2
    assert summarize([(0.0, 0.0)], [], [np.zeros(1)], [both])[REACHABLE_KEY] == pytest.approx(100 * np.mean(both < 0.1))
    nothing, _ = wall_view(0.0, np.full(INPUT_HW, np.nan, np.float32))
    assert np.all(np.isinf(reachable_errors(truth, [nothing])))


def test_unknown_truth_is_not_counted():
    view, truth = wall_view(0.0)
    truth = truth.copy()
    truth[:10] = np.nan
    assert reachable_errors(truth, [view]).size == (truth.shape[0] - 10) * truth.shape[1]


def test_the_confident_part_of_the_map_is_scored_on_its_own():
    errors = [np.array([0.01, 0.5, 0.02, 0.3]), np.array([0.04, np.inf])]
    confident = [np.array([0.01, 0.02]), np.array([0.04, np.inf])]    # the cells the method trusted
    s = summarize([(0.0, 0.0), (0.0, 0.0)], [], errors, None, confident)
    assert s[CONFIDENT_SHARE_KEY] == pytest.approx(100 * 4 / 6)
    assert s[CONFIDENT_KEY] == pytest.approx(75.0) and s["coord_pct_10cm"] == pytest.approx(50.0)
    assert CONFIDENT_KEY not in summarize([(0.0, 0.0)], [], None, None, None)
