"""The browser viewer (``/viewer``: static files shipped in the package) and the read-only scene map it
draws (``GET /v1/scenes/{id}/map``). The page is a client of the public API only."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends, Query
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from scene_store.scene_map import scene_map

from ..auth import require_read
from ..deps import Runtime, runtime
from ..schemas import MapCamera, SceneMap

STATIC = Path(__file__).resolve().parents[1] / "viewer"
MAX_POINTS = 100_000
MAX_CAMERAS = 5_000

router = APIRouter()
static = StaticFiles(directory=STATIC)


@router.get("/viewer", include_in_schema=False)
def viewer_page():
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/viewer/", include_in_schema=False)
def viewer_slash():
    return RedirectResponse("/viewer")


@router.get("/v1/scenes/{scene_id}/map", response_model=SceneMap, tags=["scenes"],
            summary="A scene's cameras and a subsampled point cloud (bounded size), for viewers",
            dependencies=[Depends(require_read)])
def get_map(scene_id: str,
            max_points: int = Query(20_000, ge=0, le=MAX_POINTS, description="points at most"),
            max_cameras: int = Query(1_000, ge=0, le=MAX_CAMERAS, description="cameras at most (evenly spaced)"),
            rt: Runtime = Depends(runtime)):
    m = scene_map(rt.store, scene_id, max_points, max_cameras)
    return SceneMap(scene_id=m.scene_id, frames=m.frames, width=m.width, height=m.height,
                    cameras=[MapCamera(frame_id=c.frame_id, name=c.name, camera_to_world=c.pose,
                                       intrinsics=c.intrinsics) for c in m.cameras],
                    points=m.points.round(3).tolist())
