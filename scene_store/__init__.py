"""Scene storage and import (archives in the 7-Scenes and TUM layouts)."""
from __future__ import annotations

from pathlib import Path


def open_store(data_dir: Path, index_spec: str = "Flat", max_frames_per_scene: int | None = None,
               database_url: str = "", object_store: str = "", cache_bytes: int | None = None,
               timeout_s: float = 5.0, orphan_age_s: float | None = None):
    """The store the configuration names: embedded (SQLite + files under ``data_dir``) by default;
    PostgreSQL + S3 when both ``database_url`` and ``object_store`` are set, ``data_dir`` then
    holding only this replica's frame cache and import uploads in flight."""
    from .store import MAX_FRAMES_PER_SCENE, SceneStore

    limit = max_frames_per_scene or MAX_FRAMES_PER_SCENE
    if not database_url and not object_store:
        return SceneStore(data_dir, index_spec, limit)
    if not (database_url.startswith(("postgresql://", "postgres://")) and object_store.startswith("s3://")):
        raise ValueError("the cluster store needs both DSMLOC_DATABASE_URL=postgresql://... and "
                         "DSMLOC_OBJECT_STORE=s3://bucket/prefix")
    try:
        from .objects import CACHE_BYTES, ORPHAN_AGE_S, S3Blobs
        from .postgres import PostgresMetadata
    except ImportError as e:
        raise RuntimeError(f"the cluster store needs pip install 'dsmloc[cluster]' ({e})") from e
    meta = PostgresMetadata(database_url, timeout_s)
    blobs = S3Blobs(object_store, Path(data_dir) / "cache", cache_bytes or CACHE_BYTES, timeout_s,
                    ORPHAN_AGE_S if orphan_age_s is None else orphan_age_s)
    return SceneStore(data_dir, index_spec, limit, meta=meta, blobs=blobs)
