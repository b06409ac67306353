"""The map's cell coordinates (pipeline/scene_coords.py) against every pixel back-projected, on a real
kitchen frame."""
from __future__ import annotations

import numpy as np

from pipeline.camera import Intrinsics, backproject, transform
from pipeline.features import INPUT_HW, STRIDES
from pipeline.frames import make_frame
from pipeline.scene_coords import MIN_VALID, coordinate_pyramid


def test_each_cell_is_the_mean_of_its_pixels_points(shared_data):
    d = shared_data / "7scenes_redkitchen"
    f = make_frame((d / "frame-000040.color.jpg").read_bytes(), (d / "frame-000040.depth.png").read_bytes(),
                   np.loadtxt(d / "frame-000040.pose.txt"), Intrinsics(525, 525, 320, 240),
                   Intrinsics(585, 585, 320, 240))
    levels = coordinate_pyramid(f.depth_m, f.intrinsics, f.pose)
    pts = transform(backproject(f.depth_m, f.intrinsics).astype(np.float64), f.pose)     # (480, 640, 3)
    for level, stride in zip(levels, STRIDES):
        h, w = INPUT_HW[0] // stride, INPUT_HW[1] // stride
        blocks = pts.reshape(h, stride, w, stride, 3)
        n = np.isfinite(blocks[..., 0]).sum(axis=(1, 3))
        with np.errstate(invalid="ignore"):
            want = np.nansum(blocks, axis=(1, 3)) / n[..., None]
        want[n < MIN_VALID * stride ** 2] = np.nan
        assert level.shape == (h, w, 3) and level.dtype == np.float32
        assert np.array_equal(np.isnan(level), np.isnan(want)) and np.isnan(level).any()
        assert np.nanmax(np.abs(level - want)) < 1e-5          # metres
