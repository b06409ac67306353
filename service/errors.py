"""Domain errors -> HTTP, in one place. Every error body is ``{"detail": "...", "field": ...}``."""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from pipeline.errors import ConflictError, DamagedSceneError, InputError, NotFoundError


class Busy(Exception):
    """The localize queue is full: shed load instead of piling up memory."""


def install(app: FastAPI) -> None:
    @app.exception_handler(InputError)
    async def _input(_: Request, e: InputError):
        return JSONResponse({"detail": str(e), "field": e.field}, status_code=422)

    @app.exception_handler(NotFoundError)
    async def _not_found(_: Request, e: NotFoundError):
        return JSONResponse({"detail": str(e)}, status_code=404)

    @app.exception_handler(ConflictError)
    async def _conflict(_: Request, e: ConflictError):
        return JSONResponse({"detail": str(e)}, status_code=409)

    @app.exception_handler(DamagedSceneError)
    async def _damaged(_: Request, e: DamagedSceneError):
        return JSONResponse({"detail": f"scene is damaged: {e}"}, status_code=409)

    @app.exception_handler(Busy)
    async def _busy(_: Request, e: Busy):
        return JSONResponse({"detail": "server busy: too many localize requests queued, retry shortly"},
                            status_code=503, headers={"Retry-After": "1"})
