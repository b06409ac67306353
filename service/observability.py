"""Prometheus metrics, a request id on every response, and structured JSON logs.

Metrics (``GET /metrics``, Prometheus text format):
* ``dsmloc_http_requests_total{route, method, status}`` and ``dsmloc_http_request_seconds{route, method}``
  — per endpoint, labelled by the route *template* (``/v1/scenes/{scene_id}/localize``) so ids don't
  explode cardinality;
* ``dsmloc_stage_seconds{stage}`` — backbone, retrieval, covisible_retrieval, correlation, heads,
  matching, pnp, refine, total, and settle (a query that waited for its frames' refinement, service.refiner);
* ``dsmloc_localize_total{method, outcome}`` with outcome ``localized`` or the failure reason class;
* ``dsmloc_scenes`` / ``dsmloc_frames`` — what the store holds, read at scrape time;
  ``dsmloc_store_up`` 0 while the (cluster) database cannot be reached;
* ``dsmloc_frame_cache_{hits,misses}_total`` and ``dsmloc_frame_cache_bytes`` — the cluster store's
  local frame cache (this process's).

With several worker processes (``dsmloc serve --workers N``) every worker writes its samples to the
folder named by ``PROMETHEUS_MULTIPROC_DIR`` (the CLI makes a fresh one per start) and a scrape,
whichever worker answers it, sums them all: one scrape target, as with one process.
"""
from __future__ import annotations

import json
import logging
import os
import re
import time
import uuid

from prometheus_client import CollectorRegistry, Counter, Histogram, multiprocess
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from starlette.types import ASGIApp, Receive, Scope, Send

from scene_store.backends import StoreUnavailable

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self, store):
        self.registry = CollectorRegistry()
        self.requests = Counter("dsmloc_http_requests", "HTTP requests", ["route", "method", "status"],
                                registry=self.registry)
        self.latency = Histogram("dsmloc_http_request_seconds", "HTTP request latency", ["route", "method"],
                                 buckets=_BUCKETS, registry=self.registry)
        self.stages = Histogram("dsmloc_stage_seconds", "localization time per pipeline stage", ["stage"],
                                buckets=_BUCKETS, registry=self.registry)
        self.outcomes = Counter("dsmloc_localize", "localize results", ["method", "outcome"],
                                registry=self.registry)
        self.first_pose_checks = Counter("dsmloc_first_pose_checks", "weak first poses checked against the "
                                         "keypoints matched over the whole image and the finest map, by "
                                         "the start kept",
                                         ["method", "kept"], registry=self.registry)
        self.refinements = Counter("dsmloc_map_refined_frames", "frames uploaded one by one and then "
                                   "triangulated against neighbours on both sides", registry=self.registry)
        self.refine_seconds = Histogram("dsmloc_map_refine_seconds", "time per map refinement", buckets=_BUCKETS,
                                        registry=self.registry)
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            self.exposition = CollectorRegistry()            # what /metrics serves: every worker's samples
            multiprocess.MultiProcessCollector(self.exposition)
        else:
            self.exposition = self.registry
        self.exposition.register(_StoreCollector(store))

    def refined(self, scene_id: str, frames: int, seconds: float) -> None:
        self.refinements.inc(frames)
        self.refine_seconds.observe(seconds)

    def observe_localize(self, method: str, localized: bool, reason: str, timings_ms: dict,
                         first_pose_check: str | None = None) -> None:
        """``first_pose_check``: which start the whole-image check kept ("dense", "whole_image" or
        "finest"), where it ran: a scene where many queries need it is one whose queries stand far from
        its frames."""
        for stage, ms in timings_ms.items():
            self.stages.labels(stage).observe(ms / 1e3)
        self.outcomes.labels(method, "localized" if localized else _reason_class(reason)).inc()
        if first_pose_check is not None:
            self.first_pose_checks.labels(method, first_pose_check).inc()


def _reason_class(reason: str) -> str:
    """Bounded label values: the reason's leading words without numbers ("only N inliers" -> "only_inliers")."""
    words = re.sub(r"[^a-z ]", " ", (reason or "unknown").lower()).split()[:3]
    return "_".join(words) or "unknown"


class _StoreCollector:
    def __init__(self, store):
        self.store = store

    def collect(self):
        try:
            scenes = self.store.list_scenes()
        except StoreUnavailable:   # the database is down: the other metrics still serve, and say so
            yield GaugeMetricFamily("dsmloc_store_up", "whether the scene store answered the scrape", value=0)
            return
        yield GaugeMetricFamily("dsmloc_store_up", "whether the scene store answered the scrape", value=1)
        yield GaugeMetricFamily("dsmloc_scenes", "scenes stored", value=len(scenes))
        yield GaugeMetricFamily("dsmloc_frames", "frames stored", value=sum(s.frames for s in scenes))
        cache = getattr(self.store.blobs, "cache", None)
        if cache is not None:
            yield CounterMetricFamily("dsmloc_frame_cache_hits", "frames read from the local cache", value=cache.hits)
            yield CounterMetricFamily("dsmloc_frame_cache_misses", "frames fetched from the object store",
                                      value=cache.misses)
            yield GaugeMetricFamily("dsmloc_frame_cache_bytes", "bytes in the local frame cache", value=cache.bytes)
        yield GaugeMetricFamily("dsmloc_damaged_scenes", "scenes whose files are damaged",
                                value=sum(1 for s in scenes if s.damaged))


class RequestContext:
    """ASGI middleware: a request id (the client's ``X-Request-ID`` if sane, else a new one) echoed in
    the response header, one JSON log line per request, and the per-route metrics."""

    def __init__(self, app: ASGIApp, metrics_getter):
        self.app = app
        self.metrics_getter = metrics_getter
        self.log = logging.getLogger("dsmloc.access")

    async def __call__(self, scope: Scope, receive: Receive, send: Send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = dict(scope.get("headers", [])).get(b"x-request-id", b"").decode("latin-1")
        rid = given if re.fullmatch(r"[A-Za-z0-9._-]{1,64}", given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(msg):
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                msg = {**msg, "headers": [*msg.get("headers", []), (b"x-request-id", rid.encode())]}
            await send(msg)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            dt = time.perf_counter() - t0
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            metrics = self.metrics_getter()
            if metrics is not None:
                metrics.requests.labels(path, scope["method"], str(status)).inc()
                metrics.latency.labels(path, scope["method"]).observe(dt)
            self.log.info("request", extra={"request_id": rid, "method": scope["method"], "path": scope["path"],
                                            "route": path, "status": status, "ms": round(1e3 * dt, 1)})


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any structured extras."""

    _skip = set(logging.makeLogRecord({}).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        out = {"time": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
               "message": record.getMessage()}
        out.update({k: v for k, v in record.__dict__.items() if k not in self._skip})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(level: str) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger("dsmloc")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
