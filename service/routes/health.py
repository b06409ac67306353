from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import Runtime, runtime
from ..schemas import Health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process serves HTTP")
def healthz():
    return Health(status="ok")


@router.get("/readyz", response_model=Health, summary="Readiness: models loaded and the store readable")
def readyz(rt: Runtime = Depends(runtime)):
    try:
        rt.store.list_scenes()
    except Exception as e:  # the store is unreadable: not ready, but still answering
        return JSONResponse({"status": f"store unreadable: {type(e).__name__}"}, status_code=503)
    return Health(status="ready" if rt.models.backbone is not None else "loading")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(rt: Runtime = Depends(runtime)):
    return Response(generate_latest(rt.metrics.exposition), media_type=CONTENT_TYPE_LATEST)
