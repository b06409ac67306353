"""Registration: validated RGB-D frames -> what the store keeps (computed once, never per query)."""
from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing

import numpy as np

from scene_store.layouts import SceneLayout
from scene_store.store import FrameRecord, JobInfo, SceneStore

from . import sparse, triangulate
from .camera import Intrinsics
from .errors import ConflictError, DsmlocError, NotFoundError
from .features import Backbone
from .frames import RGBDFrame, make_frame
from .scene_coords import coordinate_pyramid


def _keypoints(frame: RGBDFrame, kind: str):
    kp, k_model = sparse.extract(frame.rgb, frame.intrinsics, kind)
    return sparse.lift(kp, frame.depth_m, k_model, frame.pose)


def frame_record(frame: RGBDFrame, backbone: Backbone, keypoints: str = sparse.DEFAULT_KEYPOINTS) -> FrameRecord:
    """The frame's keypoints of the layer ``keypoints`` (its scene's: :meth:`SceneStore.keypoints_of`),
    two thirds of a frame's CPU time with SIFT, are extracted in a worker thread beside the backbone
    and the coordinate pyramid (OpenCV and onnxruntime release the GIL)."""
    lifted = sparse.in_background(_keypoints, frame, keypoints)
    pyr = backbone(frame.rgb, frame.intrinsics)
    xyz = coordinate_pyramid(frame.depth_m, frame.intrinsics, frame.pose)
    kp_xyz, kp_desc, kp_uv = lifted.result()
    h, w = frame.rgb.shape[:2]
    return FrameRecord(pyr.feats, xyz, pyr.descriptor, frame.pose, pyr.intrinsics, w, h, frame.name,
                       kp_xyz, kp_desc, kp_uv, kp_lifted=kp_xyz)


def place_keypoints(store: SceneStore, scene_id: str, rec: FrameRecord) -> int:
    """Triangulate the record's keypoints against the scene's registered frames that see the same
    place (:mod:`pipeline.triangulate`), in place; how many were triangulated."""
    if rec.kp_xyz is None or not len(rec.kp_xyz):
        return 0
    ids, poses, _ = store.cameras(scene_id)
    rec.kp_xyz, n = _against_neighbours(rec, rec.kp_xyz, ids, poses,
                                        lambda near: store.load_views(scene_id, near, keypoints_only=True))
    return n


def _against_neighbours(frame, start, ids, poses, load) -> tuple[np.ndarray, int]:
    """``frame``'s keypoints (a FrameRecord or a stored view), from the points ``start``, triangulated
    against its neighbours among the cameras ``ids``/``poses``, whose keypoints ``load(ids)`` reads."""
    near = triangulate.neighbours(frame.pose, ids, poses)
    if not near:
        return np.asarray(start, np.float32), 0
    return triangulate.triangulate(frame.kp_uv, start, frame.kp_desc, frame.pose, frame.intrinsics, load(near))


IMPORT_WORKERS = max(1, min(4, os.cpu_count() or 1))
"""Threads for an import's final triangulation: its frames are independent (see :func:`retriangulate`)."""


def retriangulate(store: SceneStore, scene_id: str, frame_ids, stop=None, workers: int = 1,
                  done=None) -> int:
    """The given frames' keypoints triangulated against the registered frames on both sides of them:
    what an import ends with, once all its frames are stored, and what the refiner runs on frames
    uploaded one by one, which were triangulated against the frames before them alone, leaving the
    first frames of a walk mostly depth-lifted (kitchen map frames 0-49: 7 % triangulated against 44 %
    overall, with the neighbours of that release). Each frame starts again from its depth-lifted
    points (``kp_lifted``; frames stored before they were kept: from the points they have), and a
    keypoint this pass cannot triangulate gets that point back, so the map is the same whichever way
    its frames came (tests/test_triangulate.py). Each frame's points are replaced whole
    (``SceneStore.replace_keypoints``), so a query meanwhile, or a crash, sees old or new points,
    both valid. Neighbours only lend their pixels and descriptors, so neither the order nor the
    ``workers`` threads the frames are spread over change a point (numpy and the store's files
    release the GIL; the writes take the store's writer lock one at a time). ``frame_ids`` is read
    lazily, at most ``workers`` frames ahead. ``stop()`` true ends the pass between two frames (a
    server shutting down); ``done(frame_id)`` is called after each frame, its points replaced where
    they changed (the refiner then takes it off the queue, for the queries waiting on it). A frame
    deleted meanwhile is passed over, as a neighbour too: before, it ended the pass, and the refiner
    dropped the batch's other frames from its queue unrefined. Returns how many keypoints are
    triangulated now."""
    ids, poses, _ = store.cameras(scene_id)
    known = {int(i) for i in ids}

    def load(fids):                     # the store keeps the frames it opened lately
        try:
            return store.load_views(scene_id, fids, keypoints_only=True)
        except ConflictError:           # one deleted since the pass read the cameras: the others
            return [] if len(fids) == 1 else [v for f in fids for v in load([f])]

    def placed(fid: int):
        view = next(iter(load([fid])), None)
        if view is None or view.kp_xyz is None or view.kp_uv is None or not len(view.kp_xyz):
            return fid, None, 0, False
        start = view.kp_lifted if view.kp_lifted is not None else view.kp_xyz
        xyz, n = _against_neighbours(view, start, ids, poses, load)
        return fid, xyz, n, not np.array_equal(xyz, view.kp_xyz)

    def write(job) -> int:
        fid, xyz, n, changed = job.result()
        if changed:
            try:
                store.replace_keypoints(scene_id, fid, xyz)
            except NotFoundError:       # deleted meanwhile (with its scene: the next read says so)
                n = 0
        if done is not None:
            done(fid)
        return n

    total, ahead = 0, deque()
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="retriangulate") as pool:
        for fid in frame_ids:
            if stop is not None and stop():
                break
            if int(fid) not in known:       # deleted since it was registered
                continue
            ahead.append(pool.submit(placed, int(fid)))
            if len(ahead) >= workers:
                total += write(ahead.popleft())
        while ahead:
            total += write(ahead.popleft())
    return total


def register(store: SceneStore, backbone: Backbone, scene_id: str, frame: RGBDFrame) -> tuple[int, dict]:
    """Persist one uploaded frame, its keypoints triangulated against the frames stored before it
    (the refiner later does both sides); returns its id and the time spent per step (ms)."""
    t0 = time.perf_counter()
    rec = frame_record(frame, backbone, store.keypoints_of(scene_id))
    features_ms = 1e3 * (time.perf_counter() - t0)
    frame_id, ms = _persist(store, scene_id, rec, one_sided=True)
    return frame_id, {"features": features_ms, **ms}


def _persist(store: SceneStore, scene_id: str, rec: FrameRecord, one_sided: bool) -> tuple[int, dict]:
    """A frame stored, its keypoints first placed against the frames stored before it if ``one_sided``."""
    t0 = time.perf_counter()
    if one_sided:
        place_keypoints(store, scene_id, rec)
    t1 = time.perf_counter()
    frame_id = store.add_frame(scene_id, rec)
    return frame_id, {"triangulate": 1e3 * (t1 - t0), "store": 1e3 * (time.perf_counter() - t1)}


def register_frames(store: SceneStore, backbone: Backbone, scene_id: str, makers: list,
                    one_sided: bool = False) -> Iterator[tuple[int | DsmlocError, dict]]:
    """Register many frames in order (an import, the benchmark, the demo scene), each stored with its
    depth-lifted points, for :func:`retriangulate` to triangulate once all are in: ``makers`` are
    callables that read and validate each frame (``make_frame``; a DsmlocError refuses it). The next
    frame is read, validated and its features computed in a worker thread while this one is written
    (fsynced). Keypoints are the scene's layer. ``one_sided``: each frame is also triangulated
    against the frames before it as it is stored, as imports did before the one-pass release (the
    benchmark's ``--map-points both-passes``); the last pass redoes that work, and without it an import
    registers 1.07-1.12x faster (docs/history/speed.md). Yields, per frame in order, its id or the
    DsmlocError that refused it (a scene deleted meanwhile: NotFoundError), and the time of each step
    (ms: make_frame, features, triangulate, store)."""
    def features(make):
        t0 = time.perf_counter()
        try:
            frame = make()
            t1 = time.perf_counter()
            rec = frame_record(frame, backbone, store.keypoints_of(scene_id))
        except DsmlocError as e:
            return e, {}
        return rec, {"make_frame": 1e3 * (t1 - t0), "features": 1e3 * (time.perf_counter() - t1)}

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="register-ahead") as ahead:
        upcoming = ahead.submit(features, makers[0]) if makers else None
        for n in range(len(makers)):
            rec, ms = upcoming.result()
            upcoming = ahead.submit(features, makers[n + 1]) if n + 1 < len(makers) else None
            if isinstance(rec, DsmlocError):
                yield rec, ms
                continue
            try:
                frame_id, stored = _persist(store, scene_id, rec, one_sided)
            except DsmlocError as e:
                yield e, ms
                continue
            yield frame_id, {**ms, **stored}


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
    names = layout.frames.names
    todo = [i for i, name in enumerate(names) if name not in skip]
    job.done += len(names) - len(todo)          # already registered (a resumed job)

    def maker(i: int):
        def make():
            raw = layout.frames[i]
            return make_frame(raw.image, raw.depth, raw.pose, intrinsics or raw.intrinsics or k, dk, scale,
                              names[i], max_pixels)
        return make

    with closing(register_frames(store, backbone, job.scene_id, [maker(i) for i in todo])) as results:
        for i, (result, _) in zip(todo, results):
            if isinstance(result, NotFoundError):     # the scene was deleted while importing: nothing left to do
                job.status = "failed"
                job.errors.append({"frame": names[i], "error": "scene was deleted during the import"})
                store.update_job(job)
                return job
            if isinstance(result, DsmlocError):
                job.errors.append({"frame": names[i], "error": str(result)})
            else:
                job.frame_ids.append(result)
            job.done += 1
            store.update_job(job)
    try:
        retriangulate(store, job.scene_id, job.frame_ids, workers=IMPORT_WORKERS)
    except NotFoundError:
        job.status = "failed"
        job.errors.append({"frame": None, "error": "scene was deleted during the import"})
        store.update_job(job)
        return job
    job.status = "done" if job.frame_ids or not job.total else "failed"
    store.update_job(job)
    return job
