"""The seam between the store's logic (:class:`scene_store.store.SceneStore`) and where its state
lives. Two narrow interfaces, each with two implementations:

==============  ==========================================  ==========================================
                embedded (default, ``scene_store.embedded``) cluster (``scene_store.postgres`` / ``.objects``)
==============  ==========================================  ==========================================
``Metadata``    SQLite in WAL mode under the data dir        PostgreSQL, versioned migrations, job queue
``Blobs``       ``.npy`` folders renamed into place          one S3 object per frame + a local LRU cache
==============  ==========================================  ==========================================

The rule that keeps a frame all-or-nothing is the store's, not a backend's: the frame's arrays are
written completely (``Blobs.put_frame``) before its row is inserted (``Metadata.insert_frame``), and
a frame exists iff its row does. Every backend raises :class:`StoreUnavailable` when its server
cannot be reached, which the HTTP layer answers with 503: a client should retry, nothing was lost.
"""
from __future__ import annotations

import os
import shutil
import threading
import uuid
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Protocol

import numpy as np


FRAME_FILES = frozenset({"feats.npy", "xyz.npy", "kp_xyz.npy", "kp_desc.npy", "kp_uv.npy", "kp_lifted.npy"})
"""The arrays a stored frame may have (``scene_store.store.frame_arrays``)."""

_NPY_HEADERS = threading.Lock()


def load_npy(path: Path, mmap_mode: str | None = None) -> np.ndarray:
    """``np.load`` of one ``.npy`` file, one thread at a time. Why: numpy parses the header with
    ``ast.literal_eval``, and CPython 3.11's parser keeps its recursion depth in state the threads
    share, so two threads opening frames at once (an import's two-sided triangulation, two requests)
    can fail with ``SystemError: AST constructor recursion depth mismatch`` (CPython gh-106905; it
    failed an import in CI). Memory-mapped, the lock covers the header and the mapping, not the reads."""
    with _NPY_HEADERS:
        return np.load(path, mmap_mode=mmap_mode)


def remove_folder(path: Path) -> None:
    """A frame's folder removed so that no reader sees part of it: renamed away in one step (to a
    hidden sibling, which a crash leaves for the sweep), then deleted. Why: ``shutil.rmtree`` unlinks
    one file at a time, and a reader meanwhile found a rewritten neighbour's ``feats.npy`` but not its
    keypoints, and read it as a frame without any, one that lent triangulation nothing: two imports of
    one room stored different points (CI; docs/results/partial-folder-race.txt). Readers check that the
    same folder is still there once they have read it (``scene_store.store.read_view``)."""
    gone = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.gone")
    try:
        os.rename(path, gone)
    except FileNotFoundError:
        return
    except OSError:                  # cannot be renamed (a busy mount point): removed in place
        gone = path
    shutil.rmtree(gone, ignore_errors=True)


class StoreUnavailable(Exception):
    """The database or the object store cannot be reached right now (HTTP 503, retry later)."""


class Metadata(Protocol):
    """Scenes, frames (all but their arrays), descriptors and jobs. Rows are dicts (or mappings)
    with the column names of the embedded schema."""

    def insert_scene(self, scene_id: str, name: str, now: float, keypoints: str = "sift") -> None: ...
    def scenes(self, scene_id: str | None = None) -> list: ...          # + "n", the frame count; "keypoints"
    def scene_exists(self, scene_id: str) -> bool: ...
    def version(self, scene_id: str) -> int | None: ...
    def delete_scene(self, scene_id: str) -> None: ...

    def insert_frame(self, scene_id: str, row: dict, max_frames: int) -> tuple[int, int]:
        """Insert in one transaction with the scene's version bump; returns (frame id, new version).
        Raises NotFoundError / ConflictError *before* anything commits."""

    def delete_frame(self, scene_id: str, frame_id: int) -> str | None: ...  # the uid, None if gone
    def move_frame(self, scene_id: str, frame_id: int, uid: str, new_uid: str) -> bool:
        """Point the frame's row at ``new_uid`` if it still names ``uid`` (one compare-and-set, the
        scene's version unchanged: the frame's pose and descriptor are); False if deleted or moved."""
    def frames(self, scene_id: str, ids: list[int] | None = None) -> list: ...
    def frame(self, scene_id: str, frame_id: int): ...
    def descriptors(self, scene_id: str) -> tuple[np.ndarray, list[bytes], int]: ...  # one snapshot
    def cameras(self, scene_id: str) -> tuple[int, list]: ...                         # one snapshot

    # frames waiting for the map's two-sided triangulation (service.refiner), shared by every process
    def queue_refinement(self, scene_id: str, frame_ids: list[int], now: float) -> None:
        """Queue the frames; one already queued is queued again, and taken back from a process
        refining it (that one's finish leaves it queued: it changed while being refined)."""
    def claim_refinement(self, owner: str, quiet_before: float, now: float, lease_s: float,
                         scene_id: str | None = None) -> tuple | None:
        """The scene whose newest queued frame is the oldest, if that is before ``quiet_before``: its
        frames no live owner holds, leased to ``owner`` until ``now + lease_s``, as (scene id, ids).
        ``scene_id``: that scene only."""

    def renew_refinement(self, owner: str, frame_ids: list[int], until: float) -> int: ...   # rows still ours
    def finish_refinement(self, owner: str, frame_ids: list[int]) -> int: ...  # rows removed (still ours)
    def release_refinement(self, owner: str, frame_ids: list[int]) -> None: ...
    def ask_refinement(self, scene_id: str, frame_ids: list[int], now: float, until: float) -> None:
        """Mark the frames asked for until ``until``, those without an ask still live at ``now``."""
    def asked_refinement(self, owner: str, scene_id: str, now: float) -> list[int]:
        """``owner``'s frames with an ask live at ``now``, the one that ends first first."""
    def refining_scenes(self) -> set[str]: ...
    def queued_frames(self, scene_id: str, frame_ids: list[int], now: float) -> dict[int, str | None]: ...

    def insert_job(self, job) -> None: ...
    def update_job(self, job) -> None: ...
    def get_job(self, job_id: str): ...


class Blobs(Protocol):
    """Frame arrays and derived retrieval indexes."""

    shared: bool            # other hosts use the same state (no file locks; sweeps go by age)
    index_on_append: bool   # persist the index after every added frame (cheap locally, not over S3)

    def create_scene(self, scene_id: str) -> None: ...
    def put_frame(self, scene_id: str, uid: str, arrays: dict[str, np.ndarray]) -> None:
        """Store a frame's arrays completely or not at all (raises, leaving nothing visible)."""

    def discard_frame(self, scene_id: str, uid: str) -> None: ...       # best effort
    def derive_frame(self, scene_id: str, uid: str, new_uid: str, arrays: dict[str, np.ndarray]) -> None:
        """Store frame ``new_uid``: ``uid``'s arrays with ``arrays`` in place of theirs, as
        :meth:`put_frame` does (whole or not at all). A uid's arrays never change, so that every
        process may keep what it read under it; a changed frame is a new uid that its row then names."""

    def frame_dir(self, scene_id: str, uid: str) -> Path:
        """A local folder holding the frame's ``.npy`` files (fetched into the cache if need be)."""

    def delete_scene(self, scene_id: str) -> None: ...
    def damage(self, scene_id: str, rows: list) -> str | None: ...
    def save_index(self, scene_id: str, version: int, index) -> None: ...
    def load_index(self, scene_id: str, version: int): ...             # raises if absent/unreadable
    def drop_index(self, scene_id: str) -> None: ...
    def writer(self) -> AbstractContextManager: ...
    def sweep(self, meta: Metadata) -> None: ...
