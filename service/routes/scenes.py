"""Scenes, their frames, and archive imports."""
from __future__ import annotations

import shutil

from fastapi import APIRouter, Depends, File, Form, Response, UploadFile

from pipeline.errors import InputError
from pipeline.frames import make_frame
from pipeline.register import register
from scene_store.store import FrameInfo, JobInfo, SceneInfo

from ..auth import require_admin, require_read
from ..deps import Runtime, runtime
from ..forms import intrinsics_field, json_field
from ..schemas import Frame, FrameCreated, Job, Scene, SceneCreate

router = APIRouter(prefix="/v1", tags=["scenes"])


def scene_out(s: SceneInfo, refining: bool = False) -> Scene:
    return Scene(id=s.id, name=s.name, frames=s.frames, keypoints=s.keypoints, created_at=s.created_at,
                 damaged=s.damaged, refining=refining)


def frame_out(f: FrameInfo) -> Frame:
    return Frame(id=f.id, scene_id=f.scene_id, name=f.name, created_at=f.created_at, camera_to_world=f.pose,
                 intrinsics=f.intrinsics, width=f.width, height=f.height)


def job_out(j: JobInfo) -> Job:
    return Job(id=j.id, scene_id=j.scene_id, status=j.status, done=j.done, total=j.total,
               registered=len(j.frame_ids), frame_ids=j.frame_ids, errors=j.errors)


@router.post("/scenes", response_model=Scene, status_code=201, summary="Create an empty scene",
             dependencies=[Depends(require_admin)])
def create_scene(body: SceneCreate, rt: Runtime = Depends(runtime)):
    keypoints = body.keypoints if "keypoints" in body.model_fields_set else rt.settings.default_keypoints
    return scene_out(rt.store.create_scene(body.name, keypoints))


@router.get("/scenes", response_model=list[Scene], summary="List scenes", dependencies=[Depends(require_read)])
def list_scenes(rt: Runtime = Depends(runtime)):
    refining = rt.refiner.refining()
    return [scene_out(s, s.id in refining) for s in rt.store.list_scenes()]


@router.get("/scenes/{scene_id}", response_model=Scene, summary="Inspect a scene",
            dependencies=[Depends(require_read)])
def get_scene(scene_id: str, rt: Runtime = Depends(runtime)):
    return scene_out(rt.store.get_scene(scene_id), scene_id in rt.refiner.refining())


@router.delete("/scenes/{scene_id}", status_code=204, summary="Delete a scene and all its frames",
               dependencies=[Depends(require_admin)])
def delete_scene(scene_id: str, rt: Runtime = Depends(runtime)):
    rt.store.delete_scene(scene_id)
    rt.sequences.forget_scene(scene_id)
    return Response(status_code=204)


@router.post("/scenes/{scene_id}/frames", response_model=FrameCreated, status_code=201,
             summary="Register one posed RGB-D frame", dependencies=[Depends(require_admin)])
def add_frame(scene_id: str,
              image: UploadFile = File(description="PNG or JPEG"),
              depth: UploadFile = File(description="16-bit single-channel PNG"),
              pose: str = Form(description="JSON 4x4 camera-to-world, row-major nested lists, metres, OpenCV axes"),
              intrinsics: str = Form(description='JSON {"fx","fy","cx","cy"} of the image, pixels, and '
                                                'optionally "distortion" (OpenCV k1, k2, p1, p2[, k3[, k4, k5, k6]])'),
              depth_intrinsics: str | None = Form(None, description="JSON intrinsics of the depth camera when "
                                                                     "depth is not registered to the image"),
              depth_scale: float = Form(1000.0, description="depth units per metre (1000 = mm, 5000 = TUM)"),
              name: str | None = Form(None, max_length=200),
              rt: Runtime = Depends(runtime)):
    rt.store.get_scene(scene_id)  # 404 before any decoding
    frame = make_frame(image.file.read(), depth.file.read(), json_field(pose, "pose"),
                       intrinsics_field(intrinsics), intrinsics_field(depth_intrinsics, "depth_intrinsics", False),
                       depth_scale, name, rt.settings.max_image_pixels)
    frame_id, timings = register(rt.store, rt.models.register_backbone, scene_id, frame)
    rt.refiner.touch(scene_id, frame_id)
    return FrameCreated(id=frame_id, scene_id=scene_id, timings_ms=timings)


@router.get("/scenes/{scene_id}/frames", response_model=list[Frame], summary="List a scene's frames",
            dependencies=[Depends(require_read)])
def list_frames(scene_id: str, rt: Runtime = Depends(runtime)):
    return [frame_out(f) for f in rt.store.list_frames(scene_id)]


@router.get("/scenes/{scene_id}/frames/{frame_id}", response_model=Frame, summary="Inspect one frame",
            dependencies=[Depends(require_read)])
def get_frame(scene_id: str, frame_id: int, rt: Runtime = Depends(runtime)):
    return frame_out(rt.store.get_frame(scene_id, frame_id))


@router.delete("/scenes/{scene_id}/frames/{frame_id}", status_code=204, summary="Remove one frame",
               dependencies=[Depends(require_admin)])
def delete_frame(scene_id: str, frame_id: int, rt: Runtime = Depends(runtime)):
    rt.store.delete_frame(scene_id, frame_id)
    return Response(status_code=204)


@router.post("/scenes/{scene_id}/import", response_model=Job, status_code=202,
             summary="Import an archive (zip/tar) in 7-Scenes or TUM layout, in the background",
             dependencies=[Depends(require_admin)])
def import_archive(scene_id: str,
                   archive: UploadFile = File(description="zip or tar(.gz/.bz2/.xz)"),
                   intrinsics: str | None = Form(None, description="JSON image intrinsics; overrides the archive's"),
                   depth_intrinsics: str | None = Form(None, description="JSON depth-camera intrinsics when depth "
                                                                          "is not registered"),
                   depth_scale: float | None = Form(None, description="depth units per metre; default: the "
                                                                      "layout's (TUM 5000) or 1000"),
                   rt: Runtime = Depends(runtime)):
    rt.store.get_scene(scene_id)
    k = intrinsics_field(intrinsics, "intrinsics", required=False)
    dk = intrinsics_field(depth_intrinsics, "depth_intrinsics", required=False)
    if depth_scale is not None and not (depth_scale > 0 and depth_scale < float("inf")):
        raise InputError("depth_scale", f"must be a positive number, got {depth_scale}")
    with rt.store.writer():
        work = rt.jobs.tmp_dir()
        return job_out(_receive_and_submit(rt, scene_id, archive, work, k, dk, depth_scale))


def _receive_and_submit(rt: Runtime, scene_id, archive, work, k, dk, depth_scale):
    try:
        path = work / "upload"
        with open(path, "wb") as f:
            shutil.copyfileobj(archive.file, f, 1 << 20)
        if path.stat().st_size == 0:
            raise InputError("archive", "is empty")
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return rt.jobs.submit(scene_id, path, work, k, dk, depth_scale)


@router.get("/jobs/{job_id}", response_model=Job, summary="Progress and per-frame errors of an import",
            dependencies=[Depends(require_read)])
def get_job(job_id: str, rt: Runtime = Depends(runtime)):
    return job_out(rt.store.get_job(job_id))
