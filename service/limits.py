"""Request-size limit and localize back-pressure."""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from contextlib import contextmanager

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from .errors import Busy, ClientGone

POLL_S = 0.05   # how often a waiting localize request checks that its client is still there


class BodyLimit:
    """ASGI middleware: refuse bodies over ``limit`` bytes with 413, by header or while streaming,
    before anything is parsed or written. Import uploads get their own, larger limit."""

    def __init__(self, app: ASGIApp, limit: int, archive_limit: int):
        self.app, self.limit, self.archive_limit = app, limit, archive_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.archive_limit if scope["path"].endswith("/import") else self.limit
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > limit:
                return await _too_large(send, limit)
        seen = 0
        started = False

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _TooLarge(limit)
            return msg

        async def tracking_send(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            if not started:
                await _too_large(send, limit)


class _TooLarge(HTTPException):
    """An HTTPException so that FastAPI's body parsing re-raises it as a 413 (it turns any other
    exception raised while reading the form into a 400)."""

    def __init__(self, limit: int = 0):
        super().__init__(413, f"request body too large: the limit is {limit} bytes")


async def _too_large(send: Send, limit: int):
    body = ('{"detail":"request body too large: the limit is %d bytes"}' % limit).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class Gate:
    """At most ``concurrency`` localize computations at once and ``queue`` more waiting; beyond that,
    :class:`Busy` (503 + Retry-After) instead of an unbounded pile of decoded images in memory."""

    def __init__(self, concurrency: int, queue: int, wait_s: float = 30.0):
        self._run = threading.BoundedSemaphore(concurrency)
        self._slots = threading.BoundedSemaphore(concurrency + queue)
        self._count = threading.Lock()
        self._occupied = 0
        self.wait_s = wait_s

    @property
    def occupied(self) -> int:
        """Requests holding a place: computing or waiting for their turn."""
        return self._occupied

    @contextmanager
    def turn(self, gone: Callable[[], bool] | None = None):
        """A request's turn. It waits at most ``wait_s``; with the computation itself bounded (fixed
        pyramid, bounded RANSAC iterations) that bounds a localize request's time.

        ``gone`` (asked every ``POLL_S`` while waiting, and once when the turn comes) says whether the
        client has hung up: then :class:`ClientGone` frees the place at once. Under overload clients
        time out and retry, and computing the requests they abandoned would only deepen the queue."""
        if not self._slots.acquire(blocking=False):
            raise Busy()
        self._add(1)
        try:
            self._wait_for_run(gone)
        except BaseException:
            self._add(-1)
            self._slots.release()
            raise
        try:
            yield self
        finally:
            self._add(-1)
            self._run.release()
            self._slots.release()

    @contextmanager
    def aside(self):
        """Inside a turn: give the computation's place back while the request waits on work done
        elsewhere (its frames' refinement, by the refiner's thread or another replica), and take one
        again after. It keeps its place in the queue meanwhile, so the decoded images held stay
        bounded. Why: a request waiting on a refinement computes nothing, yet held one of the few
        places (two by default) from the requests behind it."""
        self._run.release()
        try:
            yield
        finally:
            self._run.acquire()

    def _wait_for_run(self, gone: Callable[[], bool] | None) -> None:
        deadline = time.monotonic() + self.wait_s
        step = self.wait_s if gone is None else POLL_S
        while not self._run.acquire(timeout=max(0.0, min(step, deadline - time.monotonic()))):
            if gone is not None and gone():
                raise ClientGone()
            if time.monotonic() >= deadline:
                raise Busy()
        if gone is not None and gone():
            self._run.release()
            raise ClientGone()

    def _add(self, n: int) -> None:
        with self._count:
            self._occupied += n
