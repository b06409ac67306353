"""Domain errors -> HTTP, in one place. Every error body is ``{"detail": "...", "field": ...}``."""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from pipeline.errors import ConflictError, DamagedSceneError, InputError, NotFoundError
from scene_store.backends import StoreUnavailable


class Busy(Exception):
    """The localize queue is full: shed load instead of piling up memory."""


class ClientGone(Exception):
    """The client hung up before its localize request got its turn: nothing was computed."""


CLIENT_CLOSED_REQUEST = 499   # nginx's status for it: nobody reads the answer, the access log and metrics do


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

    @app.exception_handler(ClientGone)
    async def _gone(_: Request, e: ClientGone):
        return JSONResponse({"detail": "the client closed the connection before the request was computed"},
                            status_code=CLIENT_CLOSED_REQUEST)

    @app.exception_handler(Busy)
    async def _busy(_: Request, e: Busy):
        return JSONResponse({"detail": "server busy: too many localize requests queued, retry shortly"},
                            status_code=503, headers={"Retry-After": "1"})

    @app.exception_handler(StoreUnavailable)
    async def _unavailable(_: Request, e: StoreUnavailable):
        # the database or object store is down (cluster store): nothing was half-written, retry
        return JSONResponse({"detail": f"service unavailable: {e}"}, status_code=503, headers={"Retry-After": "2"})
