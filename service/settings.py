"""All configuration in one place, read from the environment (prefix ``DSMLOC_``) or the CLI.

| variable | default | meaning |
|---|---|---|
| DSMLOC_DATA_DIR | ``~/.local/share/dsmloc`` | scene store folder (SQLite + arrays + indexes) |
| DSMLOC_HOST / DSMLOC_PORT | 127.0.0.1 / 8000 | where ``dsmloc serve`` listens |
| DSMLOC_WORKERS | 1 | worker processes sharing one data dir (SQLite WAL + file locks) |
| DSMLOC_DEMO_SCENE | true | register the generated demo scene on first start |
| DSMLOC_MAX_UPLOAD_BYTES | 64 MiB | largest request body (413 beyond) |
| DSMLOC_MAX_ARCHIVE_BYTES | 2 GiB | largest import archive upload |
| DSMLOC_MAX_UNPACKED_BYTES | 8 GiB | largest unpacked archive (zip bombs) |
| DSMLOC_MAX_ARCHIVE_MEMBERS | 20000 | most files in an archive |
| DSMLOC_MAX_IMAGE_PIXELS | 40 M | largest image or depth map, checked from the header before decoding |
| DSMLOC_ONNX_THREADS | 2 | onnxruntime intra-op threads per model |
| DSMLOC_INDEX_SPEC | Flat | FAISS index_factory string for retrieval |
| DSMLOC_LOCALIZE_CONCURRENCY | 2 | localize requests computed at once |
| DSMLOC_LOCALIZE_QUEUE | 8 | localize requests allowed to wait; more get 503 + Retry-After |
| DSMLOC_LOG_LEVEL | info | log level |
| DSMLOC_READ_KEYS | (empty) | comma-separated bearer tokens that may localize and read |
| DSMLOC_ADMIN_KEYS | (empty) | comma-separated bearer tokens that may also create, upload, import, delete |
| DSMLOC_MAX_SEQUENCES_PER_SCENE | 64 | live video sequences per scene (least recently used evicted) |
| DSMLOC_SEQUENCE_IDLE_S | 60 | a sequence without frames for this long is forgotten |
| DSMLOC_SEQUENCE_MAX_GAP_S | 2 | a larger gap between a sequence's timestamps resets it |
"""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_data_dir() -> Path:
    return Path.home() / ".local" / "share" / "dsmloc"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DSMLOC_")

    data_dir: Path = Field(default_factory=default_data_dir)
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    demo_scene: bool = True
    max_upload_bytes: int = 64 * 2 ** 20
    max_archive_bytes: int = 2 * 2 ** 30
    max_unpacked_bytes: int = 8 * 2 ** 30
    max_archive_members: int = 20_000
    max_image_pixels: int = 40_000_000
    onnx_threads: int = 2
    index_spec: str = "Flat"
    localize_concurrency: int = 2
    localize_queue: int = 8
    log_level: str = "info"
    read_keys: str = ""
    admin_keys: str = ""
    max_sequences_per_scene: int = 64
    sequence_idle_s: float = 60.0
    sequence_max_gap_s: float = 2.0

    def read_key_list(self) -> list[str]:
        return [k.strip() for k in self.read_keys.split(",") if k.strip()]

    def admin_key_list(self) -> list[str]:
        return [k.strip() for k in self.admin_keys.split(",") if k.strip()]
