"""Registration: validated RGB-D frames -> what the store keeps (computed once, never per query)."""
from __future__ import annotations

import time

from scene_store.layouts import SceneLayout
from scene_store.store import FrameRecord, JobInfo, SceneStore

from . import sparse
from .camera import Intrinsics
from .errors import DsmlocError, NotFoundError
from .features import Backbone
from .frames import RGBDFrame, make_frame
from .scene_coords import coordinate_pyramid


def frame_record(frame: RGBDFrame, backbone: Backbone) -> FrameRecord:
    pyr = backbone(frame.rgb, frame.intrinsics)
    xyz = coordinate_pyramid(frame.depth_m, frame.intrinsics, frame.pose)
    kp, k_model = sparse.extract(frame.rgb, frame.intrinsics)
    kp_xyz, kp_desc = sparse.lift(kp, frame.depth_m, k_model, frame.pose)
    h, w = frame.rgb.shape[:2]
    return FrameRecord(pyr.feats, xyz, pyr.descriptor, frame.pose, pyr.intrinsics, w, h, frame.name,
                       kp_xyz, kp_desc)


def register(store: SceneStore, backbone: Backbone, scene_id: str, frame: RGBDFrame) -> tuple[int, dict]:
    """Persist one frame; returns its id and the time spent per step (ms)."""
    t0 = time.perf_counter()
    rec = frame_record(frame, backbone)
    t1 = time.perf_counter()
    frame_id = store.add_frame(scene_id, rec)
    return frame_id, {"features": 1e3 * (t1 - t0), "store": 1e3 * (time.perf_counter() - t1)}


def import_layout(store: SceneStore, backbone: Backbone, job: JobInfo, layout: SceneLayout,
                  intrinsics: Intrinsics | None, depth_intrinsics: Intrinsics | None,
                  depth_scale: float | None, max_pixels: int, skip: frozenset = frozenset()) -> JobInfo:
    """Register every frame of a layout, recording progress and per-frame errors in ``job``.
    Frames named in ``skip`` are already registered (a resumed job) and count as done.

    Precedence: explicit ``intrinsics`` / ``depth_intrinsics`` / ``depth_scale`` (form fields) over
    what the data holds. With form intrinsics and no depth intrinsics the depth is taken as
    registered to the image. Without form intrinsics the layout's own (a 7-Scenes
    ``camera-intrinsics.txt``, a TUM yaml, a COLMAP frame's own camera) are used for the image, and
    the layout's depth intrinsics (ScanNet) for the depth unless the form gives them.
    """
    k = intrinsics or layout.intrinsics
    dk = depth_intrinsics or layout.depth_intrinsics   # ScanNet's intrinsic_depth.txt
    scale = depth_scale or layout.depth_scale or 1000.0
    job.errors = [{"frame": n, "error": m} for n, m in layout.errors]
    job.total = len(layout.frames) + len(layout.errors)
    job.done = len(layout.errors)
    job.status = "running"
    store.update_job(job)
    if k is None and not (layout.frames.own_intrinsics and len(layout.frames)):   # COLMAP: a camera per frame
        job.status = "failed"
        job.errors.append({"frame": None, "error": "intrinsics: the archive has none; give the intrinsics "
                                                   "form field"})
        store.update_job(job)
        return job
    for i, name in enumerate(layout.frames.names):
        if name in skip:
            job.done += 1
            continue
        try:
            raw = layout.frames[i]
            frame = make_frame(raw.image, raw.depth, raw.pose, intrinsics or raw.intrinsics or k, dk, scale, name,
                               max_pixels)
            frame_id, _ = register(store, backbone, job.scene_id, frame)
            job.frame_ids.append(frame_id)
        except NotFoundError:          # the scene was deleted while importing: nothing left to do
            job.status = "failed"
            job.errors.append({"frame": name, "error": "scene was deleted during the import"})
            store.update_job(job)
            return job
        except DsmlocError as e:
            job.errors.append({"frame": name, "error": str(e)})
        job.done += 1
        store.update_job(job)
    job.status = "done" if job.frame_ids or not job.total else "failed"
    store.update_job(job)
    return job
