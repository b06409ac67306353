"""Registration: one validated RGB-D frame -> what the store keeps (computed once, never per query)."""
from __future__ import annotations

from scene_store.store import FrameRecord

from .features import Backbone
from .frames import RGBDFrame
from .scene_coords import coordinate_pyramid


def frame_record(frame: RGBDFrame, backbone: Backbone) -> FrameRecord:
    pyr = backbone(frame.rgb, frame.intrinsics)
    xyz = coordinate_pyramid(frame.depth_m, frame.intrinsics, frame.pose)
    h, w = frame.rgb.shape[:2]
    return FrameRecord(pyr.feats, xyz, pyr.descriptor, frame.pose, pyr.intrinsics, w, h, frame.name)
