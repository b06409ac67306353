"""Localize a photo: in a named scene, or wherever retrieval finds it."""
from __future__ import annotations

import base64
import math
from collections.abc import Callable
from functools import partial

import anyio
import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, UploadFile

from pipeline import lens
from pipeline.camera import Intrinsics, invert_pose, quaternion_wxyz
from pipeline.frames import decode_image
from pipeline.errors import DamagedSceneError, InputError
from pipeline.features import INPUT_HW
from pipeline.localize import LocalizeResult, localize, localize_video
from pipeline.methods import METHODS

from ..auth import require_read
from ..deps import Runtime, runtime
from ..forms import intrinsics_field
from ..schemas import DenseMap, LocalizeResponse, Matches, Pose, RetrievedFrame

router = APIRouter(tags=["localize"])
MAX_MATCHES = 2000

_IMAGE = File(description="the query photo, PNG or JPEG")
_INTRINSICS = Form(description='JSON {"fx","fy","cx","cy"} of the photo, pixels, and optionally "distortion": '
                                 'OpenCV [k1, k2, p1, p2], [k1, k2, p1, p2, k3] or the 8-term rational form')
_RETURN = Form(False, description="also return the dense scene-coordinate map and its confidence (its finest "
                               "level and its matching again from the pose run for this after the pose: about "
                               "80 ms more on a 2-core CPU; the pose is the same)")
_MATCHES = Form(False, description="also return the PnP inliers: query pixels and their scene points (at most "
                                  f"{MAX_MATCHES}, evenly spaced)")
_METHOD = Form("dsm", description="dsm (learned heads, default), top1 (best-correlated candidate, no heads) "
                                  "or sparse (SIFT matching)")
_SEQUENCE = Form(None, description="a video stream's id: frames of one sequence are fused with the previous one")
_TIMESTAMP = Form(None, description="the frame's time in seconds; a gap longer than DSMLOC_SEQUENCE_MAX_GAP_S "
                                    "(default 2 s) resets the sequence")


def _matches(r: LocalizeResult, image_wh: tuple[int, int], k: Intrinsics) -> Matches | None:
    """The inliers in the uploaded image's pixels: the pipeline's are at the backbone's 640x480, and
    of the undistorted image when the photo came with a lens (``k``)."""
    px, xyz = r.extra.get("inliers_px"), r.extra.get("inliers_xyz")
    if px is None or xyz is None:
        return None
    keep = np.unique(np.linspace(0, len(px) - 1, min(len(px), MAX_MATCHES)).round().astype(int)) if len(px) else []
    sx, sy = image_wh[0] / INPUT_HW[1], image_wh[1] / INPUT_HW[0]
    uv = lens.distort_points((np.asarray(px, np.float64)[keep] + 0.5) * [sx, sy] - 0.5, k)
    return Matches(query_px=np.round(uv, 2).tolist(), scene_xyz=np.round(np.asarray(xyz, np.float64)[keep], 4).tolist(),
                   total=len(px))


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, "<f2").tobytes()).decode()


def response(r: LocalizeResult, with_coords: bool, image_wh: tuple[int, int] | None = None,
             k: Intrinsics | None = None) -> LocalizeResponse:
    """``image_wh``, ``k``: the uploaded image's size and intrinsics, to return the inlier matches in its
    pixels (None: no matches)."""
    pose = None
    if r.localized:
        c2w = r.pose_c2w
        pose = Pose(camera_to_world=c2w.tolist(), world_to_camera=invert_pose(c2w).tolist(),
                    quaternion_wxyz=quaternion_wxyz(c2w[:3, :3]), translation=c2w[:3, 3].tolist())
    coords = None
    if with_coords and r.dense is not None:
        coords = DenseMap(shape=list(r.dense.coords_world.shape), coordinates=_b64(r.dense.coords_world),
                          confidence=_b64(r.dense.confidence))
    return LocalizeResponse(
        localized=r.localized, scene_id=r.scene_id, method=r.method, pose=pose, inliers=r.inliers,
        confidence=round(r.confidence, 4),
        retrieved_frames=[RetrievedFrame(frame_id=f, score=round(s, 4)) for f, s in r.retrieved],
        retrieval=r.extra.get("retrieval", "appearance"),
        timings_ms={k: round(v, 2) for k, v in r.timings_ms.items()}, reason=r.reason or None, coordinates=coords,
        temporal=r.extra.get("temporal"), matches=None if image_wh is None else _matches(r, image_wh, k))


def localize_request(rt: Runtime, scene_id, image, intrinsics, method, return_coordinates, sequence_id=None,
                     timestamp=None, gone: Callable[[], bool] | None = None,
                     return_matches: bool = False) -> LocalizeResponse:
    """``gone``: whether the client has hung up (see :meth:`service.limits.Gate.turn`)."""
    if not isinstance(method, str) or method not in METHODS:  # plain names only; variants are for benchmarks
        raise InputError("method", f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if sequence_id is not None and not (isinstance(sequence_id, str) and 0 < len(sequence_id) <= 128):
        raise InputError("sequence_id", "must be 1 to 128 characters")
    if timestamp is not None and (not isinstance(timestamp, (int, float)) or not math.isfinite(timestamp)):
        raise InputError("timestamp", "must be a finite number of seconds")
    k = intrinsics_field(intrinsics)
    if scene_id is not None:
        damaged = rt.store.get_scene(scene_id).damaged
        if damaged:  # fenced off as a whole, whether or not retrieval would touch the damaged frame
            raise DamagedSceneError(f"scene {scene_id}: {damaged}")
    elif sequence_id is not None:
        raise InputError("sequence_id", "a sequence needs a scene_id (retrieval over all scenes is per photo)")
    with rt.gate.turn(gone):  # before decoding: the queue bounds the decoded images held in memory too
        rgb = decode_image(image.file.read(), "image", rt.settings.max_image_pixels)
        k.check_plausible(rgb.shape[1], rgb.shape[0])
        # a map still being refined: the frames the query chose are refined first, and waited for
        # (its place given back meanwhile)
        settle = partial(rt.refiner.settle, timeout_s=rt.settings.refine_wait_s, aside=rt.gate.aside)
        if sequence_id is None:
            result = localize(rgb, k, rt.store, scene_id, rt.models, method, coordinate_map=return_coordinates,
                              settle=settle)
        else:
            result = localize_video(rgb, k, rt.store, scene_id, rt.models, rt.sequences, sequence_id, timestamp,
                                    method, coordinate_map=return_coordinates, settle=settle)
    rt.metrics.observe_localize(method, result.localized, result.reason, result.timings_ms,
                                result.extra.get("whole_image_check"))
    return response(result, return_coordinates, (rgb.shape[1], rgb.shape[0]) if return_matches else None, k)


def hung_up(request: Request) -> Callable[[], bool]:
    """For a route running in the thread pool: asks the event loop whether the client disconnected."""
    return lambda: anyio.from_thread.run(request.is_disconnected)


@router.post("/v1/scenes/{scene_id}/localize", response_model=LocalizeResponse, response_model_exclude_none=True,
             summary="Localize a photo in a scene", dependencies=[Depends(require_read)])
def localize_in_scene(request: Request, scene_id: str, image: UploadFile = _IMAGE, intrinsics: str = _INTRINSICS,
                      return_coordinates: bool = _RETURN, method: str = _METHOD,
                      sequence_id: str | None = _SEQUENCE, timestamp: float | None = _TIMESTAMP,
                      return_matches: bool = _MATCHES, rt: Runtime = Depends(runtime)):
    """A photo whose pose cannot be found is a 200 with ``localized: false`` and a ``reason``.
    With ``sequence_id`` the frame is fused with the previous well-localized frame of that sequence
    (DSM's temporal correlation); ``temporal`` in the answer says whether it was."""
    return localize_request(rt, scene_id, image, intrinsics, method, return_coordinates, sequence_id, timestamp,
                            hung_up(request), return_matches)


@router.post("/localize", response_model=LocalizeResponse, response_model_exclude_none=True,
             summary="Localize a photo; without scene_id, retrieval picks the scene",
             dependencies=[Depends(require_read)])
def localize_anywhere(request: Request, image: UploadFile = _IMAGE, intrinsics: str = _INTRINSICS,
                      scene_id: str | None = Form(None, description="omit to search every scene"),
                      return_coordinates: bool = _RETURN, method: str = _METHOD,
                      sequence_id: str | None = _SEQUENCE, timestamp: float | None = _TIMESTAMP,
                      return_matches: bool = _MATCHES, rt: Runtime = Depends(runtime)):
    return localize_request(rt, scene_id, image, intrinsics, method, return_coordinates, sequence_id, timestamp,
                            hung_up(request), return_matches)
