"""Request and response models: the API's documentation (see /docs)."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

KeypointLayer = Literal["sift", "aliked"]
"""The keypoint layers a scene may be created with: pipeline.sparse.KEYPOINT_KINDS' names (a test keeps
the two in step), spelt out here so that the client needs no pipeline."""

KEYPOINTS_FIELD = ("the scene's keypoint layer, fixed when it is created: its frames and its queries are "
                   "extracted with it (their descriptors match only each other's). 'sift' (default): "
                   "RootSIFT, the fast one. 'aliked': learned ALIKED-t16 keypoints, more precise across "
                   "viewpoint gaps and on exact data, at about twice the CPU per registered frame and per query")


class SceneCreate(BaseModel):
    # an unknown key is a 422, as in intrinsics: a misspelt field ("keypoint") silently ignored would
    # create a SIFT scene its owner cannot change afterwards
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=200, examples=["office-2nd-floor"])
    keypoints: KeypointLayer = Field("sift", description=KEYPOINTS_FIELD + ". Left out: the server's "
                                                 "DSMLOC_DEFAULT_KEYPOINTS (sift unless set)")


class Scene(BaseModel):
    id: str
    name: str
    frames: int
    keypoints: str = Field("sift", description=KEYPOINTS_FIELD)   # a str: a client reads a later layer too
    created_at: float = Field(description="Unix time, seconds")
    damaged: str | None = Field(None, description="why the scene cannot serve, when its files are damaged")
    refining: bool = Field(False, description="frames uploaded one by one are being triangulated against "
                                              "their neighbours on both sides (from the first query, or 2 s "
                                              "after the last upload; the frames queries use first); queries "
                                              "meanwhile are answered, a little less precisely")


class Frame(BaseModel):
    id: int
    scene_id: str
    name: str | None
    created_at: float
    camera_to_world: list[list[float]]
    intrinsics: dict = Field(description="fx, fy, cx, cy of the frame at the backbone resolution (640x480)")
    width: int
    height: int


class FrameCreated(BaseModel):
    id: int
    scene_id: str
    timings_ms: dict[str, float]


class Job(BaseModel):
    id: str
    scene_id: str
    status: Literal["queued", "running", "done", "failed", "interrupted"]
    done: int = Field(description="frames processed so far (registered or failed)")
    total: int
    registered: int
    frame_ids: list[int]
    errors: list[dict] = Field(description='per-frame problems: [{"frame": name, "error": message}]')


class Pose(BaseModel):
    camera_to_world: list[list[float]] = Field(description="4x4, row-major, metres, OpenCV camera axes")
    world_to_camera: list[list[float]]
    quaternion_wxyz: list[float] = Field(description="rotation of camera_to_world, (w, x, y, z), w >= 0")
    translation: list[float] = Field(description="camera centre in world coordinates, metres")


class RetrievedFrame(BaseModel):
    frame_id: int
    score: float = Field(description="with retrieval 'covisible': the share of the first estimate's points "
                                     "this frame sees, each weighted by how alike its view of the point is "
                                     "to the query's (ray angle, distance ratio); 0 for a frame kept from "
                                     "appearance retrieval to fill up N; with 'appearance': cosine "
                                     "similarity of the global descriptors")


class DenseMap(BaseModel):
    """Finest-level scene coordinates: ``shape`` = (rows, cols, 3), little-endian float16, base64.

    Cell (r, c) covers the 8x8 block of the image resized to 640x480 whose centre is pixel
    (8c + 3.5, 8r + 3.5) there, i.e. ((8c + 4) * W / 640 - 0.5, (8r + 4) * H / 480 - 0.5) in the uploaded
    W x H image. NaN marks cells without an estimate."""

    encoding: Literal["base64-float16-le"] = "base64-float16-le"
    shape: list[int]
    coordinates: str = Field(description="world x, y, z in metres per cell, matched again from the final pose "
                                         "where the pose rejects the dense stage's estimate")
    confidence: str = Field(description="(rows, cols) in [0, 1], same encoding: Net_conf's, of the dense "
                                        "stage's estimate")


class Matches(BaseModel):
    """The PnP inliers of a localization: query pixel <-> scene point."""

    query_px: list[list[float]] = Field(description="(u, v) in the uploaded image's pixels, top-left pixel "
                                                    "centre (0, 0)")
    scene_xyz: list[list[float]] = Field(description="world x, y, z in metres")
    total: int = Field(description="inliers in all (the lists hold an evenly spaced subset of at most 2000)")

class LocalizeResponse(BaseModel):
    localized: bool
    scene_id: str
    method: str
    pose: Pose | None = Field(None, description="absent when localized is false")
    inliers: int = Field(description="PnP inliers: for method sparse, keypoint matches; for the dense methods, "
                                     "cells of the dense stage that agree with its pose, at the level that pose "
                                     "came from: 1/16 (1 200 cells) where the keypoints matched near it were "
                                     "enough to make the final pose alone, else 1/8 (4 800 cells)")
    confidence: float = Field(description="share of PnP inliers among the cells (keypoint matches) used")
    retrieved_frames: list[RetrievedFrame]
    retrieval: Literal["covisible", "appearance"] = Field(
        description="how retrieved_frames were chosen: 'covisible' = the frames that see a first, coarse "
                    "estimate's points (every frame of a sequence makes its own); 'appearance' = global "
                    "descriptor similarity alone (when no first estimate could be made)")
    timings_ms: dict[str, float] = Field(
        description="milliseconds per pipeline stage (backbone, retrieval, covisible_retrieval, correlation, "
                    "heads, pnp, refine, matching, map_levels, pose_map, as the method runs them) and 'total'; "
                    "'keypoints_wait' is the time this request waited for its SIFT keypoints and "
                    "'after_keypoints' the time from having them to the pose")
    reason: str | None = Field(None, description="why no pose was found, when localized is false")
    coordinates: DenseMap | None = None
    temporal: Literal["none", "fused", "single"] | None = Field(
        None, description="with sequence_id: none (first frame or reset), fused, or single (the single-frame "
                          "estimate had more inliers)")
    matches: Matches | None = Field(None, description="with return_matches=true: the PnP inliers")


class Health(BaseModel):
    status: str


class MapCamera(BaseModel):
    frame_id: int
    name: str | None
    camera_to_world: list[list[float]]
    intrinsics: dict = Field(description="fx, fy, cx, cy at the map's width x height (the backbone resolution)")


class SceneMap(BaseModel):
    """A scene at a glance: cameras and a subsampled point cloud, bounded by max_cameras / max_points."""

    scene_id: str
    frames: int = Field(description="registered frames in all (cameras holds an evenly spaced subset)")
    width: int
    height: int
    cameras: list[MapCamera]
    points: list[list[float]] = Field(description="world x, y, z in metres (mm precision): each sampled frame's "
                                                  "scene coordinates, one per 8x8 cell")

