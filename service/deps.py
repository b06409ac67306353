"""Shared resources, handed to routes as FastAPI dependencies."""
from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request

from pipeline.models import Models
from pipeline.sequences import Sequences
from scene_store.store import SceneStore

from .jobs import ImportJobs
from .limits import Gate
from .observability import Metrics
from .refiner import MapRefiner
from .settings import Settings


@dataclass
class Runtime:
    settings: Settings
    store: SceneStore
    models: Models
    jobs: ImportJobs
    gate: Gate
    metrics: Metrics
    sequences: Sequences
    refiner: MapRefiner


def runtime(request: Request) -> Runtime:
    return request.app.state.runtime
