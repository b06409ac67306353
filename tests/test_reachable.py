"""The coordinate map's ceiling: which query cells the retrieved frames hold a point for."""
import numpy as np
import pytest

from evaluation.metrics import REACHABLE_KEY, summarize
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
    assert np.all(np.isinf(err[x < edge - 0.05])) and np.all(err[x > edge + 0.05] < 0.05)
    holes = np.full(INPUT_HW, 2.0, np.float32)
    holes[:, :320] = np.nan                      # the same place without depth on its left half
    blind, _ = wall_view(0.0, holes)
    both = reachable_errors(truth, [shifted, blind])
    assert np.all(np.isfinite(both[x > 0.0])) and np.isinf(both).mean() > 0.2
    assert summarize([(0.0, 0.0)], [], [np.zeros(1)], [both])[REACHABLE_KEY] == pytest.approx(100 * np.mean(both < 0.1))


def test_unknown_truth_is_not_counted():
    view, truth = wall_view(0.0)
    truth = truth.copy()
    truth[:10] = np.nan
    assert reachable_errors(truth, [view]).size == (truth.shape[0] - 10) * truth.shape[1]
