"""Optional API keys (bearer tokens) with two roles.

* ``read``: localize, list and inspect scenes, frames and jobs.
* ``admin``: everything ``read`` can, plus create, upload, import and delete.

With no keys configured (``DSMLOC_READ_KEYS`` and ``DSMLOC_ADMIN_KEYS`` empty) the API is open, which is
right for a service on a private network or behind a gateway that authenticates. With keys, a
request without a valid ``Authorization: Bearer <key>`` gets 401 and one with a read key on an admin
route gets 403, before anything is read or written. Keys are compared in constant time.
"""
from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request

from .deps import Runtime, runtime


def key_matches(token: str, keys: list[str]) -> bool:
    return any(hmac.compare_digest(token.encode(), k.encode()) for k in keys)


def _role(request: Request, rt: Runtime) -> str:
    s = rt.settings
    read, admin = s.read_key_list(), s.admin_key_list()
    if not read and not admin:
        return "admin"
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "missing API key: send 'Authorization: Bearer <key>'",
                            headers={"WWW-Authenticate": "Bearer"})
    if key_matches(token.strip(), admin):
        return "admin"
    if key_matches(token.strip(), read):
        return "read"
    raise HTTPException(401, "invalid API key", headers={"WWW-Authenticate": "Bearer"})


def require_read(request: Request, rt: Runtime = Depends(runtime)) -> str:
    return _role(request, rt)


def require_admin(request: Request, rt: Runtime = Depends(runtime)) -> str:
    role = _role(request, rt)
    if role != "admin":
        raise HTTPException(403, "this API key may only read and localize; creating, uploading, importing "
                                 "and deleting need an admin key")
    return role
