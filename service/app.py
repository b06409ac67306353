"""The FastAPI application: wiring only (settings -> store + models -> routers)."""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI

from pipeline.models import load_models
from pipeline.sequences import Sequences
from scene_store import open_store

from . import errors
from .demo import ensure_demo_scene
from .deps import Runtime
from .jobs import make_jobs
from .limits import BodyLimit, Gate
from .observability import Metrics, RequestContext
from .refiner import MapRefiner
from .routes import health, localize, scenes, stream, viewer
from .settings import Settings

log = logging.getLogger("dsmloc")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        store = open_store(settings.data_dir, settings.index_spec, settings.max_frames_per_scene,
                           settings.database_url, settings.object_store, settings.cache_bytes,
                           settings.store_timeout_s, settings.orphan_age_s)
        models = load_models(threads=settings.onnx_threads)
        if settings.demo_scene:
            ensure_demo_scene(store, models.register_backbone)
        jobs = make_jobs(store, models.register_backbone, settings)
        app.state.metrics = Metrics(store)
        refiner = MapRefiner(store, settings.refine_after_s, app.state.metrics.refined)
        app.state.runtime = Runtime(settings, store, models, jobs,
                                    Gate(settings.localize_concurrency, settings.localize_queue, settings.localize_wait_s), app.state.metrics,
                                    Sequences(settings.max_sequences_per_scene, settings.sequence_idle_s,
                                              settings.sequence_max_gap_s), refiner)
        log.info("serving %d scene(s) from %s", len(store.list_scenes()),
                 "PostgreSQL + S3" if store.shared else settings.data_dir)
        yield
        refiner.shutdown()
        jobs.shutdown()
        store.close()

    app = FastAPI(title="dsmloc", version="1.0.0", lifespan=lifespan,
                  description="Camera localization by dense scene matching (DSM, CVPR 2021): register a scene "
                              "from posed RGB-D frames, then POST a photo to get its 6-DoF camera pose. Poses are "
                              "camera-to-world 4x4, metres, OpenCV axes (x right, y down, z forward).")
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes, archive_limit=settings.max_archive_bytes)
    app.add_middleware(RequestContext, metrics_getter=lambda: getattr(app.state, "metrics", None))
    errors.install(app)
    app.include_router(health.router)
    app.include_router(scenes.router)
    app.include_router(localize.router)
    app.include_router(stream.router)
    app.include_router(viewer.router)
    app.mount("/viewer/static", viewer.static, name="viewer-static")
    return app
