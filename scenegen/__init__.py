"""Deterministic procedural RGB-D scenes (pure numpy + OpenCV).

Used for the built-in demo scene users can localise against and to make training data for the
learned heads. Entry points: :func:`generate_scene` (room + smooth trajectory + rendered frames),
:class:`Room` (render any pose of a built room), :func:`write_7scenes_layout` (export).
Conventions: metres; poses camera-to-world 4x4 with OpenCV axes (x right, y down, z forward);
intrinsics ``(fx, fy, cx, cy)`` with the top-left pixel centre at (0, 0); world z up.
"""
from .render import Room, default_intrinsics
from .scene import SyntheticFrame, SyntheticScene, generate_scene, write_7scenes_layout
from .trajectory import look_pose, sample_trajectory

__all__ = ["generate_scene", "SyntheticScene", "SyntheticFrame", "write_7scenes_layout", "Room",
           "default_intrinsics", "sample_trajectory", "look_pose"]
