"""All configuration in one place, read from the environment (prefix ``DSMLOC_``) or the CLI.

The table of every variable, its default and meaning is docs/operations.md (a test keeps the two in
step)."""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from scene_store.layouts import DEFAULT_MAX_MEMBERS, DEFAULT_MAX_TOTAL_BYTES
from scene_store.objects import CACHE_BYTES, ORPHAN_AGE_S
from scene_store.store import MAX_FRAMES_PER_SCENE

from .schemas import KeypointLayer


def default_data_dir() -> Path:
    return Path.home() / ".local" / "share" / "dsmloc"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DSMLOC_")

    data_dir: Path = Field(default_factory=default_data_dir)
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    demo_scene: bool = True
    refine_after_s: float = 2.0     # frames uploaded one by one are refined once a scene is this quiet
    refine_wait_s: float = 1.0      # a query waits at most this long for the frames it chose to be refined
    max_upload_bytes: int = 64 * 2 ** 20
    max_archive_bytes: int = 2 * 2 ** 30
    max_unpacked_bytes: int = DEFAULT_MAX_TOTAL_BYTES
    max_archive_members: int = DEFAULT_MAX_MEMBERS
    max_image_pixels: int = 40_000_000
    max_frames_per_scene: int = MAX_FRAMES_PER_SCENE
    onnx_threads: int = 2
    index_spec: str = "Flat"
    # the keypoint layer of a scene created without one (SceneCreate.keypoints): an operator whose
    # clients do not choose can make every new scene precise (aliked) or fast (sift, the default)
    default_keypoints: KeypointLayer = "sift"
    localize_concurrency: int = 2
    localize_queue: int = 8
    localize_wait_s: float = 30.0
    log_level: str = "info"
    read_keys: str = ""
    admin_keys: str = ""
    max_sequences_per_scene: int = 64
    sequence_idle_s: float = 60.0
    sequence_max_gap_s: float = 2.0
    # the cluster store: both set -> PostgreSQL + S3 (docs/scaling.md); empty -> embedded under data_dir
    database_url: str = ""
    object_store: str = ""
    cache_bytes: int = CACHE_BYTES
    store_timeout_s: float = 5.0
    job_lease_s: float = 30.0
    orphan_age_s: float = ORPHAN_AGE_S

    def read_key_list(self) -> list[str]:
        return [k.strip() for k in self.read_keys.split(",") if k.strip()]

    def admin_key_list(self) -> list[str]:
        return [k.strip() for k in self.admin_keys.split(",") if k.strip()]
