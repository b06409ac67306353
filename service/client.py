"""A small typed client of the dsmloc HTTP API (httpx), for programs, the ``dsmloc`` CLI and the tests.

Answers are the API's own pydantic models (:mod:`service.schemas`), so the client cannot drift from the
server's documentation. Every non-2xx answer raises an :class:`ApiError` subclass carrying the status,
the server's ``detail`` and, for bad input, the ``field`` it named: the same errors as the API.

    with Client("http://127.0.0.1:8000", key="...") as c:
        scene = c.find_scene("demo")
        r = c.localize(scene.id, "q.png", {"fx": 554.26, "fy": 554.26, "cx": 319.5, "cy": 239.5})
        print(r.localized, r.pose.translation if r.pose else r.reason)
"""
from __future__ import annotations

import io
import json
import os
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import httpx

from .schemas import Job, LocalizeResponse, Scene

DEFAULT_URL = "http://127.0.0.1:8000"


class ApiError(Exception):
    """A non-2xx answer: ``status``, the server's ``detail`` and the ``field`` it blamed (if any)."""

    def __init__(self, status: int, detail: str, field: str | None = None):
        blamed = f"{field}: " if field and not detail.startswith(field) else ""
        super().__init__(f"{str(status) + ': ' if status else ''}{blamed}{detail}")
        self.status, self.detail, self.field = status, detail, field


class Unauthorized(ApiError):
    """401: no API key, or an unknown one."""


class Forbidden(ApiError):
    """403: a read key on a route that writes."""


class NotFound(ApiError):
    """404: no such scene, frame or job."""


class Conflict(ApiError):
    """409: e.g. the scene is damaged, or full."""


class TooLarge(ApiError):
    """413: the upload is over the server's limit."""


class InvalidInput(ApiError):
    """422: bad input; ``field`` names the form field or parameter."""


class Busy(ApiError):
    """503: the localize queue is full; ``retry_after`` seconds, as the server asks."""

    def __init__(self, status: int, detail: str, field: str | None = None, retry_after: float | None = None):
        super().__init__(status, detail, field)
        self.retry_after = retry_after


class Unreachable(ApiError):
    """No answer at all (connection refused, DNS, timeout): ``status`` is 0."""


_BY_STATUS = {401: Unauthorized, 403: Forbidden, 404: NotFound, 409: Conflict, 413: TooLarge, 422: InvalidInput,
              503: Busy}


def _error(r: httpx.Response) -> ApiError:
    try:
        body = r.json()
    except ValueError:
        body = {"detail": r.text[:500] or r.reason_phrase}
    detail, field = body.get("detail", ""), body.get("field")
    if isinstance(detail, list):   # FastAPI's own validation errors: [{"loc": [...], "msg": ...}]
        first = detail[0] if detail else {}
        field = field or ".".join(str(p) for p in first.get("loc", [])[1:]) or None
        detail = "; ".join(f"{'.'.join(str(p) for p in d.get('loc', [])[1:])}: {d.get('msg')}" for d in detail)
    cls = _BY_STATUS.get(r.status_code, ApiError)
    if cls is Busy:
        retry = r.headers.get("retry-after")
        return Busy(r.status_code, str(detail), field, float(retry) if retry and retry.isdigit() else None)
    return cls(r.status_code, str(detail), field)


def intrinsics_json(intrinsics, distortion: Sequence[float] | None = None) -> str:
    """The ``intrinsics`` form field: ``{"fx","fy","cx","cy"}`` (+ ``distortion``, OpenCV order
    ``[k1, k2, p1, p2(, k3, ...)]``) from a dict, an object with ``as_dict()`` or a 4-sequence."""
    if hasattr(intrinsics, "as_dict"):
        k = dict(intrinsics.as_dict())
    elif isinstance(intrinsics, dict):
        k = dict(intrinsics)
    else:
        k = dict(zip(("fx", "fy", "cx", "cy"), intrinsics))
    if distortion:
        k["distortion"] = [float(c) for c in distortion]
    return json.dumps(k)


def pack_folder(folder: Path, dest) -> None:
    """Write ``folder`` as a gzipped tar under its own name into the binary file ``dest`` (the import reads
    a single top folder as the layout). Images are already compressed: gzip level 1."""
    folder = Path(folder)
    with tarfile.open(fileobj=dest, mode="w:gz", compresslevel=1) as t:
        t.add(folder, arcname=folder.name or "scene")


class _Counting(io.RawIOBase):
    """A file that reports how many bytes httpx has read from it (the upload's progress)."""

    def __init__(self, f, on_read: Callable[[int], None]):
        self.f, self.on_read, self.sent = f, on_read, 0

    def readable(self) -> bool:
        return True

    def read(self, n: int = -1) -> bytes:
        b = self.f.read(n)
        self.sent += len(b)
        self.on_read(self.sent)
        return b

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:   # httpx sizes the body with seek/tell
        return self.f.seek(offset, whence)

    def tell(self) -> int:
        return self.f.tell()


class Client:
    """``url``: the service's root; ``key``: an API key (sent as ``Authorization: Bearer``); ``http``: an
    existing ``httpx.Client`` (e.g. FastAPI's ``TestClient``) to send through instead of opening one."""

    def __init__(self, url: str = DEFAULT_URL, key: str | None = None, timeout: float = 120.0,
                 http: httpx.Client | None = None):
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._own = http is None
        self.http = http if http is not None else httpx.Client(base_url=url.rstrip("/"), timeout=timeout)
        self.http.headers.update(headers)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._own:
            self.http.close()

    def _call(self, method: str, path: str, **kw) -> httpx.Response:
        try:
            r = self.http.request(method, path, **kw)
        except httpx.TransportError as e:
            raise Unreachable(0, f"{self.http.base_url}: {type(e).__name__}: {e}") from None
        if r.status_code >= 400:
            raise _error(r)
        return r

    # ---------------------------------------------------------------------------------- scenes
    def scenes(self) -> list[Scene]:
        return [Scene.model_validate(s) for s in self._call("GET", "/v1/scenes").json()]

    def scene(self, scene_id: str) -> Scene:
        return Scene.model_validate(self._call("GET", f"/v1/scenes/{scene_id}").json())

    def create_scene(self, name: str, keypoints: str | None = None) -> Scene:
        """A new scene; ``keypoints``: its keypoint layer, "sift" or "aliked", fixed for its life
        (``SceneCreate`` in ``/docs`` says what each costs); None: the server's default layer."""
        body = {"name": name} if keypoints is None else {"name": name, "keypoints": keypoints}
        return Scene.model_validate(self._call("POST", "/v1/scenes", json=body).json())

    def delete_scene(self, scene_id: str) -> None:
        self._call("DELETE", f"/v1/scenes/{scene_id}")

    def find_scene(self, id_or_name: str) -> Scene | None:
        """The scene with this id, else the one scene with this name; None if there is none. Two scenes
        of that name raise :class:`Conflict` (give the id)."""
        scenes = self.scenes()
        for s in scenes:
            if s.id == id_or_name:
                return s
        named = [s for s in scenes if s.name == id_or_name]
        if len(named) > 1:
            raise Conflict(409, f"{len(named)} scenes are named {id_or_name!r}: give the id "
                                f"({', '.join(s.id for s in named)})", "scene")
        return named[0] if named else None

    def map(self, scene_id: str, max_points: int | None = None) -> dict[str, Any]:
        """The scene's cameras and a subsampled point cloud (``GET /v1/scenes/{id}/map``)."""
        params = {} if max_points is None else {"max_points": max_points}
        return self._call("GET", f"/v1/scenes/{scene_id}/map", params=params).json()

    # ---------------------------------------------------------------------------------- import
    def import_archive(self, scene_id: str, archive, intrinsics=None, depth_intrinsics=None,
                       depth_scale: float | None = None, on_upload: Callable[[int, int], None] | None = None,
                       filename: str | None = None) -> Job:
        """Upload a zip/tar (a path, bytes or a binary file) for a background import; returns the
        accepted job (``wait_job`` follows it). ``on_upload(sent, total)`` reports the upload's bytes."""
        data = {k: v for k, v in {
            "intrinsics": None if intrinsics is None else intrinsics_json(intrinsics),
            "depth_intrinsics": None if depth_intrinsics is None else intrinsics_json(depth_intrinsics),
            "depth_scale": None if depth_scale is None else str(depth_scale)}.items() if v is not None}
        if isinstance(archive, (bytes, bytearray)):
            f, name = io.BytesIO(archive), "scene.tar.gz"
        elif isinstance(archive, (str, os.PathLike)):
            f, name = open(archive, "rb"), Path(archive).name
        else:
            f, name = archive, getattr(archive, "name", None)
        name = filename or (name if isinstance(name, str) else "scene.tar.gz")
        try:
            f.seek(0, os.SEEK_END)
            total = f.tell()
            f.seek(0)
            body = f if on_upload is None else _Counting(f, lambda sent: on_upload(sent, total))
            r = self._call("POST", f"/v1/scenes/{scene_id}/import", data=data,
                           files={"archive": (Path(str(name)).name, body, "application/octet-stream")})
        finally:
            if isinstance(archive, (str, os.PathLike)):
                f.close()
        return Job.model_validate(r.json())

    def import_folder(self, scene_id: str, folder, **kw) -> Job:
        """Pack a local scan folder (any layout the server reads) as a tar.gz and import it."""
        with tempfile.TemporaryFile() as tmp:
            pack_folder(Path(folder), tmp)
            return self.import_archive(scene_id, tmp, filename=f"{Path(folder).resolve().name}.tar.gz", **kw)

    def job(self, job_id: str) -> Job:
        return Job.model_validate(self._call("GET", f"/v1/jobs/{job_id}").json())

    def wait_job(self, job_id: str, on_progress: Callable[[Job], None] | None = None, poll_s: float = 0.5,
                 timeout_s: float | None = None) -> Job:
        """Poll until the job is no longer queued or running; ``on_progress`` sees every poll."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.status not in ("queued", "running"):
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"import job {job_id} still {job.status} after {timeout_s} s")
            time.sleep(poll_s)

    # -------------------------------------------------------------------------------- localize
    def localize_raw(self, scene_id: str | None, image, intrinsics, method: str | None = None,
                     distortion: Sequence[float] | None = None, return_coordinates: bool = False,
                     return_matches: bool = False, sequence_id: str | None = None,
                     timestamp: float | None = None) -> dict[str, Any]:
        """The API's answer as JSON, as it came. ``image``: a path or the photo's bytes; ``scene_id``
        None lets retrieval pick the scene (``POST /localize``)."""
        photo = Path(image).read_bytes() if isinstance(image, (str, os.PathLike)) else bytes(image)
        data = {"intrinsics": intrinsics_json(intrinsics, distortion)}
        for k, v in (("method", method), ("sequence_id", sequence_id), ("timestamp", timestamp)):
            if v is not None:
                data[k] = str(v)
        if return_coordinates:
            data["return_coordinates"] = "true"
        if return_matches:
            data["return_matches"] = "true"
        path = "/localize" if scene_id is None else f"/v1/scenes/{scene_id}/localize"
        return self._call("POST", path, data=data, files={"image": ("photo", photo, "application/octet-stream")}).json()

    def localize(self, scene_id: str | None, image, intrinsics, **kw) -> LocalizeResponse:
        """:meth:`localize_raw`, typed."""
        return LocalizeResponse.model_validate(self.localize_raw(scene_id, image, intrinsics, **kw))
