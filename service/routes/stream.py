"""A video stream over one WebSocket: the same localize call per frame, with temporal fusion.

Protocol (``/v1/scenes/{scene_id}/stream``): for each frame the client sends one text message, JSON
``{"intrinsics": {"fx","fy","cx","cy"}, "timestamp": seconds (optional), "method": "dsm" (optional)}``,
then one binary message with the PNG/JPEG bytes. The server answers each frame with one text message:
the ``LocalizeResponse`` JSON of ``POST .../localize``, or ``{"error": ..., "field": ..., "status": 4xx}``
for a bad frame (the stream goes on). The connection is one sequence; closing it ends the sequence.
"""
from __future__ import annotations

import json
import uuid

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from pipeline.errors import DsmlocError, InputError, NotFoundError

from ..errors import Busy
from .localize import localize_request

router = APIRouter(tags=["localize"])


class _Upload:
    """The bits of UploadFile that ``localize_request`` reads."""

    def __init__(self, data: bytes):
        import io

        self.file = io.BytesIO(data)


@router.websocket("/v1/scenes/{scene_id}/stream")
async def stream(ws: WebSocket, scene_id: str):
    rt = ws.app.state.runtime
    if rt.settings.read_key_list() or rt.settings.admin_key_list():
        from ..auth import key_matches

        scheme, _, token = ws.headers.get("authorization", "").partition(" ")
        token = token.strip() if scheme.lower() == "bearer" else ""
        if not token or not (key_matches(token, rt.settings.read_key_list()) or key_matches(token, rt.settings.admin_key_list())):
            await ws.close(code=1008, reason="missing or invalid API key")
            return
    try:
        rt.store.get_scene(scene_id)
    except NotFoundError as e:
        await ws.close(code=1008, reason=str(e)[:120])
        return
    await ws.accept()
    sequence_id = f"ws-{uuid.uuid4().hex}"
    try:
        while True:
            header = await _receive(ws, "text")
            image = await _receive(ws, "bytes")
            answer = await run_in_threadpool(_one_frame, rt, scene_id, header, image, sequence_id)
            await ws.send_text(answer)
    except WebSocketDisconnect:
        pass
    finally:
        rt.sequences.update(sequence_id, None)


async def _receive(ws: WebSocket, kind: str):
    """The next message's text or bytes; a message of the other kind is answered, then skipped."""
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(msg.get("code", 1000))
        if msg.get(kind) is not None:
            return msg[kind]
        await ws.send_text(json.dumps({"error": f"expected a {kind} message", "field": "message", "status": 422}))


def _one_frame(rt, scene_id: str, header: str, image: bytes, sequence_id: str) -> str:
    """One frame's answer as JSON text: the LocalizeResponse, or a 4xx/503-style error object."""
    if len(image) > rt.settings.max_upload_bytes:
        return json.dumps({"error": "image too large", "field": "image", "status": 413})
    try:
        meta = json.loads(header)
        if not isinstance(meta, dict):
            raise InputError("header", "must be a JSON object")
        answer = localize_request(rt, scene_id, _Upload(image), json.dumps(meta.get("intrinsics")),
                                  meta.get("method", "dsm"), bool(meta.get("return_coordinates", False)),
                                  sequence_id, meta.get("timestamp"))
        return answer.model_dump_json(exclude_none=True)
    except json.JSONDecodeError:
        return json.dumps({"error": "header: not valid JSON", "field": "header", "status": 422})
    except InputError as e:
        return json.dumps({"error": str(e), "field": e.field, "status": 422})
    except Busy:
        return json.dumps({"error": "server busy, retry shortly", "status": 503})
    except NotFoundError as e:
        return json.dumps({"error": str(e), "status": 404})
    except DsmlocError as e:
        return json.dumps({"error": str(e), "status": 409})
