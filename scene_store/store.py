"""The scene store: scenes, frames (feature + coordinate arrays), a FAISS retrieval index per scene,
import jobs. The logic is here; where the state lives is a backend's (``scene_store.backends``):

* embedded (the default, zero set-up; ``scene_store.embedded``) — under the data dir::

    dsmloc.sqlite                 scenes, frames, jobs (WAL mode: many readers, one writer)
    scenes/<scene>/frames/<uid>/  feats.npy (float16, all levels stacked) and xyz.npy (float32)
    scenes/<scene>/index.faiss    retrieval index (frame ids inside)

* cluster (``DSMLOC_DATABASE_URL`` + ``DSMLOC_OBJECT_STORE``; ``scene_store.postgres``,
  ``scene_store.objects``) — PostgreSQL rows, one S3 object per frame, indexes as objects keyed by
  scene version, and a bounded local cache of hot frames on each replica.

Crash safety, by construction rather than by recovery code, the same for both:
* object first, row second: a frame's arrays are stored completely (files written to a hidden temp
  folder, fsynced and renamed into place; or one atomic object PUT) before its row is inserted, in
  one transaction. A frame exists iff its row exists, so a kill at any point leaves either the whole
  frame or none of it; unreferenced arrays are swept (on start; in the bucket once old enough).
* the FAISS index is derived data: written atomically, checked against the database (the ids inside
  it) when loaded, rebuilt from the descriptors kept in the database if they disagree.
* scenes are independent: a scene whose files are damaged is reported as such and refuses to
  localize, the others keep serving.
"""
from __future__ import annotations

import json
import os
import re
import threading
import time
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Intrinsics
from pipeline.correlation import SceneView
from pipeline.errors import ConflictError, DamagedSceneError, InputError, NotFoundError
from pipeline.sparse import DEFAULT_KEYPOINTS, KEYPOINT_KINDS

from .backends import Blobs, Metadata, StoreUnavailable, load_npy
from .index import build_index, index_ids, search

_ID = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


@dataclass
class SceneInfo:
    id: str
    name: str
    created_at: float
    frames: int
    damaged: str | None = None   # why the scene cannot serve, if it cannot
    keypoints: str = DEFAULT_KEYPOINTS   # its keypoint layer (pipeline.sparse.KEYPOINT_KINDS), fixed at creation


@dataclass
class FrameInfo:
    id: int
    scene_id: str
    name: str | None
    created_at: float
    pose: list
    intrinsics: dict             # at the backbone resolution
    width: int                   # of the uploaded image
    height: int


@dataclass
class FrameRecord:
    """What registration computed for one frame, ready to persist."""

    feats: list[np.ndarray]      # per level (h, w, C), any float dtype; stored as float16
    xyz: list[np.ndarray]        # per level (h, w, 3) float32 world, NaN = unknown
    descriptor: np.ndarray       # (D,) float32
    pose: np.ndarray             # (4, 4) camera-to-world
    intrinsics: Intrinsics       # at the backbone resolution
    width: int
    height: int
    name: str | None = None
    kp_xyz: np.ndarray | None = None   # (n, 3) float32 world points of sparse keypoints
    kp_desc: np.ndarray | None = None  # (n, D) uint8, D the scene's keypoint layer's (KEYPOINT_KINDS)
    kp_uv: np.ndarray | None = None    # (n, 2) float32 their pixels at the backbone resolution
    kp_lifted: np.ndarray | None = None  # (n, 3) float32 their points lifted from depth, which every
    #                                      pass over both sides starts from (pipeline.register.retriangulate)


@dataclass
class JobInfo:
    id: str
    scene_id: str
    status: str                  # queued | running | done | failed | interrupted
    done: int
    total: int
    frame_ids: list
    errors: list                 # [{"frame": name, "error": message}]
    created_at: float
    updated_at: float


def check_id(value: str, what: str = "scene id") -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise NotFoundError(f"unknown {what} {value!r}")
    return value


MAX_FRAMES_PER_SCENE = 10_000
"""Default frame limit per scene (DSMLOC_MAX_FRAMES_PER_SCENE)."""

DAMAGE_RECHECK_S = 10.0
"""A scene's files are checked for damage (:meth:`SceneStore.damage`) when its frames change, and
otherwise at most this often per process: damage done behind the store's back shows within this
long (and at once in the frames a query reads, which :func:`read_view` checks)."""

INDEX_SAVE_MIN = 64
"""The persisted FAISS index is rewritten after this many added frames at the least, and after an
eighth of the index otherwise (:meth:`SceneStore._append_to_index`): an import writes it O(log n)
times, not once per frame."""

_VIEW_FILES = ("feats.npy", "xyz.npy", "kp_xyz.npy", "kp_desc.npy", "kp_uv.npy")
VIEW_CACHE = 64
"""Opened frames kept per process (:meth:`SceneStore.load_views`): opening one costs five
memory-mapped ``np.load``s, 1.3 ms, and a query opens 5-10; each kept one holds two or three open
memory maps (file descriptors), not memory of its own."""
VIEW_ATTEMPTS = 8
"""Reads of one frame whose folder keeps going while it is read (:meth:`SceneStore.load_views`; the integrity
check's too, :meth:`SceneStore.damage`): a rewriter back to back (one every 13 ms) made 4 miss in a row once
in 12 000 reads; the refiner rewrites a frame once."""



def frame_arrays(rec: FrameRecord, keypoints: str = DEFAULT_KEYPOINTS) -> tuple[list, dict[str, np.ndarray]]:
    """A frame's levels stacked into the arrays that are stored: (shapes, {file name: array});
    ``keypoints``: its scene's layer, which its descriptors must be of (:func:`keypoint_descriptors`)."""
    shapes = [list(f.shape) for f in rec.feats]
    arrays = {"feats.npy": np.concatenate([f.reshape(-1, f.shape[-1]) for f in rec.feats]).astype(np.float16),
              "xyz.npy": np.concatenate([x.reshape(-1, 3) for x in rec.xyz]).astype(np.float32)}
    if rec.kp_xyz is not None:
        arrays["kp_xyz.npy"] = np.asarray(rec.kp_xyz, np.float32).reshape(-1, 3)
        arrays["kp_desc.npy"] = keypoint_descriptors(rec.kp_desc, len(arrays["kp_xyz.npy"]), keypoints)
        if rec.kp_uv is not None:
            arrays["kp_uv.npy"] = np.asarray(rec.kp_uv, np.float32).reshape(-1, 2)
        if rec.kp_lifted is not None:
            arrays["kp_lifted.npy"] = np.asarray(rec.kp_lifted, np.float32).reshape(-1, 3)
    return shapes, arrays


def keypoint_descriptors(desc, n: int, keypoints: str) -> np.ndarray:
    """``n`` keypoints' descriptors as a scene of the layer ``keypoints`` stores them: (n, D) uint8, D its
    length (:data:`KEYPOINT_KINDS`). A ValueError otherwise: a frame whose descriptors are another
    layer's would be stored whole, and no query of its scene could match them."""
    desc = np.asarray(desc, np.uint8)
    length = KEYPOINT_KINDS[keypoints]
    if desc.shape != (n, length):
        raise ValueError(f"keypoint descriptors of shape {desc.shape}: a {keypoints!r} scene stores ({n}, {length})")
    return desc


_DESCRIPTOR_LENGTHS = frozenset(KEYPOINT_KINDS.values())   # what a stored frame's may be, whatever its scene


def _levels(scene_id: str, fdir: Path, row) -> tuple[list, list]:
    """A stored frame's feature and coordinate levels, memory-mapped."""
    f_levels, x_levels, o = [], [], 0
    try:
        feats = load_npy(fdir / "feats.npy", "r")
        xyz = load_npy(fdir / "xyz.npy", "r")
        for h, w, c in json.loads(row["shapes"]):
            f_levels.append(feats[o:o + h * w].reshape(h, w, c))
            x_levels.append(np.asarray(xyz[o:o + h * w]).reshape(h, w, 3))
            o += h * w
        if o != len(feats) or o != len(xyz):
            raise ValueError("array sizes do not match the frame's shapes")
    except (OSError, ValueError, EOFError) as e:  # np.load raises EOFError on an empty file
        raise DamagedSceneError(f"scene {scene_id}: frame {row['id']} is unreadable ({e})") from e
    return f_levels, x_levels


def _folder_identity(fdir: Path) -> tuple | None:
    """Which folder is at ``fdir`` now (None: none): a cache may fetch a frame it evicted again, to the
    same path, and a folder's ctime changes with any entry added, removed or renamed."""
    try:
        st = os.stat(fdir)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_ctime_ns


def read_view(scene_id: str, fdir: Path, row, keypoints_only: bool = False) -> SceneView:
    """One stored frame as a SceneView, its arrays memory-mapped from ``fdir`` (float16 features stay
    float16); with ``keypoints_only`` no feature or coordinate levels (triangulation reads a dozen
    frames per registered one and needs their keypoints alone). Raises DamagedSceneError when a file
    is missing, short or of the wrong shape."""
    fid = row["id"]
    folder = _folder_identity(fdir)
    f_levels, x_levels = ([], []) if keypoints_only else _levels(scene_id, fdir, row)
    kp_xyz = kp_desc = kp_uv = kp_lifted = None
    if keypoints_only and not (fdir / "feats.npy").exists():
        # gone (a rewrite moved the frame to a new uid since its row was read: load_views reads the row
        # again), not a frame without keypoints: read as one, a neighbour lent triangulation nothing
        raise DamagedSceneError(f"scene {scene_id}: frame {fid} is unreadable (its files are missing)")
    if (fdir / "kp_xyz.npy").exists():
        try:
            kp_xyz = load_npy(fdir / "kp_xyz.npy", "r")
            kp_desc = load_npy(fdir / "kp_desc.npy", "r")
            if (kp_xyz.shape[1:] != (3,) or kp_desc.ndim != 2 or len(kp_desc) != len(kp_xyz)
                    or kp_desc.shape[1] not in _DESCRIPTOR_LENGTHS):
                raise ValueError("keypoint arrays do not match")
            if (fdir / "kp_uv.npy").exists():      # frames stored before triangulated keypoints have none
                kp_uv = load_npy(fdir / "kp_uv.npy", "r")
                if kp_uv.shape != (len(kp_xyz), 2):
                    raise ValueError("keypoint pixels do not match")
            if (fdir / "kp_lifted.npy").exists():  # frames stored before the one-pass release have none
                kp_lifted = load_npy(fdir / "kp_lifted.npy", "r")
                if kp_lifted.shape != kp_xyz.shape:
                    raise ValueError("keypoints' depth-lifted points do not match")
        except (OSError, ValueError, EOFError) as e:
            raise DamagedSceneError(f"scene {scene_id}: frame {fid} keypoints are unreadable ({e})") from e
    if folder is None or _folder_identity(fdir) != folder:
        # retired while it was read (a rewrite's old uid, an evicted cache entry, maybe fetched again
        # since): what was found missing may have gone meanwhile. A folder is whole from the rename that
        # publishes it to the one that retires it (Blobs, remove_folder), so the same one still there
        # was read whole
        raise DamagedSceneError(f"scene {scene_id}: frame {fid} was removed while it was read")
    return SceneView(f_levels, x_levels, np.array(json.loads(row["pose"])),
                     Intrinsics(**json.loads(row["intrinsics"])), fid, kp_xyz, kp_desc, kp_uv, kp_lifted)


class SceneStore:
    """The store's logic, whatever the backend: ``SceneStore(data_dir)`` is the embedded store;
    :func:`scene_store.open_store` builds the cluster one (PostgreSQL + S3) from the settings."""

    def __init__(self, root: Path | str, index_spec: str = "Flat", max_frames_per_scene: int = MAX_FRAMES_PER_SCENE,
                 meta: Metadata | None = None, blobs: Blobs | None = None):
        from .embedded import FolderBlobs, SqliteMetadata

        self.root = Path(root)          # local: the embedded store's files, or a replica's cache and uploads
        self.root.mkdir(parents=True, exist_ok=True)
        self.index_spec = index_spec
        self.max_frames_per_scene = max_frames_per_scene
        self.meta = meta if meta is not None else SqliteMetadata(self.root)
        self.blobs = blobs if blobs is not None else FolderBlobs(self.root)
        self.shared = self.blobs.shared   # state shared with other hosts (the cluster backend)
        self._indexes: dict[str, tuple[int, object]] = {}
        self._cameras: dict[str, tuple[int, tuple]] = {}
        self._views: OrderedDict = OrderedDict()     # (scene, uid, keypoints_only) -> (stamp, SceneView)
        self._damage: dict[str, tuple[int, float, str | None]] = {}   # scene -> (version, checked at, problem)
        self._lock = threading.Lock()
        self._index_lock = threading.Lock()        # an index object's in-place add, against its searches
        self._index_saved: dict[str, int] = {}     # scene -> frames in its persisted index, as last written
        self._keypoints: dict[str, str] = {}       # scene -> its keypoint layer (fixed: never stale)
        self.sweep()

    def sweep(self) -> None:
        """Remove what a crash may have left (see the backends' ``sweep``)."""
        self.blobs.sweep(self.meta)

    @contextmanager
    def writer(self):
        """Held by every write in progress, so that a starting process never sweeps away another's
        half-done work (a shared file lock on one host; nothing in the cluster backend, whose sweep
        goes by age)."""
        with self.blobs.writer():
            yield

    # -- scenes -----------------------------------------------------------------------------
    def create_scene(self, name: str, keypoints: str = DEFAULT_KEYPOINTS) -> SceneInfo:
        """A new, empty scene; ``keypoints``: its keypoint layer (:data:`KEYPOINT_KINDS`), which its
        frames and its queries are extracted with, fixed for the scene's life (their descriptors match
        only each other's)."""
        if not isinstance(name, str) or not name.strip() or len(name) > 200:
            raise InputError("name", "must be a non-empty string of at most 200 characters")
        if not isinstance(keypoints, str) or keypoints not in KEYPOINT_KINDS:
            raise InputError("keypoints", f"must be one of {', '.join(KEYPOINT_KINDS)}")
        scene_id = uuid.uuid4().hex[:12]
        now = time.time()
        self.meta.insert_scene(scene_id, name.strip(), now, keypoints)
        self.blobs.create_scene(scene_id)
        self._keypoints[scene_id] = keypoints
        return SceneInfo(scene_id, name.strip(), now, 0, keypoints=keypoints)

    def keypoints_of(self, scene_id: str) -> str:
        """The scene's keypoint layer, for registration and queries: read once per process, since it
        never changes (and scene ids are never reused), so a query pays no round trip for it."""
        kind = self._keypoints.get(scene_id)
        if kind is None:
            rows = self.meta.scenes(check_id(scene_id))
            if not rows:
                raise NotFoundError(f"unknown scene id {scene_id!r}")
            kind = self._keypoints[scene_id] = rows[0]["keypoints"]
        return kind

    def _scene_info(self, row) -> SceneInfo:
        self._keypoints[row["id"]] = row["keypoints"]
        return SceneInfo(row["id"], row["name"], row["created_at"], row["n"],
                         self._damage_of(row["id"], row["version"]), row["keypoints"])

    def _damage_of(self, scene_id: str, version: int) -> str | None:
        """:meth:`damage`, checked again when the scene's frames change and at least every
        DAMAGE_RECHECK_S: the check opens every frame's files (12 ms a request at 200 frames, and
        linear in them), and every localize request asks."""
        now = time.monotonic()
        with self._lock:
            hit = self._damage.get(scene_id)
        if hit is not None and hit[0] == version and now - hit[1] < DAMAGE_RECHECK_S:
            return hit[2]
        problem = self.damage(scene_id)
        with self._lock:
            self._damage[scene_id] = (version, now, problem)
        return problem

    def list_scenes(self) -> list[SceneInfo]:
        return [self._scene_info(r) for r in self.meta.scenes()]

    def get_scene(self, scene_id: str) -> SceneInfo:
        rows = self.meta.scenes(check_id(scene_id))
        if not rows:
            raise NotFoundError(f"unknown scene id {scene_id!r}")
        return self._scene_info(rows[0])

    def delete_scene(self, scene_id: str) -> None:
        self._require_scene(scene_id)
        self.meta.delete_scene(scene_id)
        self._indexes.pop(scene_id, None)
        self._cameras.pop(scene_id, None)
        self._damage.pop(scene_id, None)
        self._keypoints.pop(scene_id, None)
        self._forget_views(scene_id)
        self.blobs.delete_scene(scene_id)

    def damage(self, scene_id: str) -> str | None:
        """Cheap integrity check (embedded: each array file present and exactly as long as the
        frame's shapes need); None when the scene is healthy. Contents are not read: damage inside
        the data shows when the frame is loaded."""
        for r in self.meta.frames(scene_id):
            # a frame found wanting may have been rewritten since the rows were read, its old uid gone: it
            # is checked again under its new one. (Read again for all the rows at once, a refinement
            # rewriting a frame every 40-50 ms while the 200 frames were checked, twice, found a rewritten
            # one each time, and the kitchen's scene answered 409 "damaged" to every query for 10 s)
            for moved in self._rows_as_moved(scene_id, r):
                problem = None if moved is None else self.blobs.damage(scene_id, [moved])   # None: deleted
                if problem is None:
                    break
            if problem:
                return problem
        return None

    def _rows_as_moved(self, scene_id: str, row, refetch_once: bool = False):
        """``row``, then, each time the caller comes back (it found the frame's folder gone), the frame's
        row read again: until it keeps its uid (once more with ``refetch_once``: the cluster cache
        fetches an evicted folder again), up to VIEW_ATTEMPTS rows; None last where the frame was deleted."""
        yield row
        for attempt in range(1, VIEW_ATTEMPTS):
            again = self.meta.frame(scene_id, row["id"])
            if again is None:
                yield None
                return
            if again["uid"] == row["uid"] and not (refetch_once and attempt == 1):
                return
            row = again
            yield row

    # -- frames -----------------------------------------------------------------------------
    def _require_scene(self, scene_id: str) -> None:
        """Existence only (no integrity scan): what writers need, O(1)."""
        if not self.meta.scene_exists(check_id(scene_id)):
            raise NotFoundError(f"unknown scene id {scene_id!r}")

    def add_frame(self, scene_id: str, rec: FrameRecord) -> int:
        with self.writer():
            return self._add_frame(scene_id, rec)

    def _add_frame(self, scene_id: str, rec: FrameRecord) -> int:
        """Object first, row second: the arrays are stored completely before the row that makes the
        frame exist commits, so a kill at any point leaves the whole frame or none of it."""
        self._require_scene(scene_id)
        uid = uuid.uuid4().hex
        shapes, arrays = frame_arrays(rec, self.keypoints_of(scene_id))
        try:
            self.blobs.put_frame(scene_id, uid, arrays)
        except OSError:   # the scene's folder vanished under us: it was deleted meanwhile
            self._require_scene(scene_id)
            raise
        row = {"scene_id": scene_id, "uid": uid, "name": rec.name, "created_at": time.time(),
               "pose": json.dumps(rec.pose.tolist()), "intrinsics": json.dumps(rec.intrinsics.as_dict()),
               "shapes": json.dumps(shapes), "width": rec.width, "height": rec.height,
               "descriptor": np.ascontiguousarray(rec.descriptor, np.float32).tobytes()}
        try:
            frame_id, version = self.meta.insert_frame(scene_id, row, self.max_frames_per_scene)
        except (NotFoundError, ConflictError, InputError):
            self.blobs.discard_frame(scene_id, uid)   # refused before commit: the arrays are nobody's
            raise
        except StoreUnavailable:
            # the commit's outcome is unknown (the connection may have dropped after it): the arrays
            # stay, and the sweep removes them if no row names them
            raise
        except BaseException:
            if not self.shared:
                self.blobs.discard_frame(scene_id, uid)
            raise
        self._append_to_index(scene_id, frame_id, rec.descriptor, version)
        self._append_camera(scene_id, frame_id, rec, version)
        return frame_id

    def replace_keypoints(self, scene_id: str, frame_id: int, kp_xyz: np.ndarray) -> None:
        """New world points for a stored frame's keypoints (the same keypoints, re-triangulated).
        The arrays under a uid never change, so that every process and replica may keep what it
        read: the new points go into a new uid (the other arrays linked or copied,
        ``Blobs.derive_frame``), which the frame's row then names in one compare-and-set. A reader
        sees the old frame or the new one, whole; a crash leaves an orphan for the sweep. The old
        uid is deleted at once: a reader that read the row before the move finds it gone and reads
        the row again (:meth:`load_views`). A DELETE racing the write wins: what was written goes and
        NotFoundError says so (a refinement racing a DELETE once left a scene's folder behind);
        ConflictError when another process rewrote the frame meanwhile (its points stand)."""
        fid = int(frame_id)
        with self.writer():
            r = self.meta.frame(scene_id, fid)
            if r is None:
                raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
            uid = uuid.uuid4().hex
            try:
                view = read_view(scene_id, self.blobs.frame_dir(scene_id, r["uid"]), r, keypoints_only=True)
                kp_xyz = np.asarray(kp_xyz, np.float32)
                if view.kp_xyz is None or kp_xyz.shape != view.kp_xyz.shape:
                    raise ValueError(f"frame {frame_id}: {kp_xyz.shape} points for "
                                     f"{None if view.kp_xyz is None else view.kp_xyz.shape} keypoints")
                self.blobs.derive_frame(scene_id, r["uid"], uid, {"kp_xyz.npy": kp_xyz})
                moved = self.meta.move_frame(scene_id, fid, r["uid"], uid)
            except (OSError, DamagedSceneError):   # its files gone: deleted, or moved, meanwhile?
                now = self.meta.frame(scene_id, fid)
                if now is not None and now["uid"] == r["uid"]:
                    raise                             # damaged
                moved = False
            if not moved:
                self.blobs.discard_frame(scene_id, uid)
                if self.meta.frame(scene_id, fid) is not None:
                    raise ConflictError(f"frame {frame_id} of scene {scene_id!r} was rewritten meanwhile")
                if not self.meta.scene_exists(scene_id):
                    self.blobs.delete_scene(scene_id)   # no folder outlives its scene
                raise NotFoundError(f"frame {frame_id} of scene {scene_id!r} was deleted meanwhile")
            self.blobs.discard_frame(scene_id, r["uid"])
            self._forget_views(scene_id, r["uid"])

    def _append_camera(self, scene_id: str, frame_id: int, rec: FrameRecord, version: int) -> None:
        """Extend the cached camera table by the frame just added when it is one version behind, as
        the index is: registration reads the table for every frame (its triangulation neighbours)."""
        with self._lock:
            cached = self._cameras.get(scene_id)
            if cached is None or cached[0] != version - 1:
                return
            ids, poses, k = cached[1]
            i = rec.intrinsics
            self._cameras[scene_id] = (version, (np.append(ids, np.int64(frame_id)),
                                                 np.concatenate([poses, np.asarray(rec.pose, np.float64)[None]]),
                                                 np.concatenate([k, [[i.fx, i.fy, i.cx, i.cy]]])))

    def _append_to_index(self, scene_id: str, frame_id: int, descriptor: np.ndarray, version: int) -> None:
        """Add one frame to the cached index, in place, when it is exactly one version behind (the
        common case of a single writer); otherwise rebuild from the database. The persisted copy is
        rewritten once the frames added since it was make up an eighth of the index (and at least
        INDEX_SAVE_MIN): it is derived data, which :meth:`index` checks against the database and
        rebuilds where it is behind, and a deletion rewrites it at once. Why: copying the whole index
        and writing it again for every frame cost 0.7 s a frame at 10 000 frames (exact index,
        160 MiB), more than the frame's own registration; now an import writes it a few times, and
        every frame's add is a FAISS append."""
        with self._lock:
            cached = self._indexes.get(scene_id)
            if cached is not None and cached[0] == version - 1 and cached[1].is_trained:
                index = cached[1]
                with self._index_lock:      # FAISS allows concurrent searches, not a search during an add
                    index.add_with_ids(np.ascontiguousarray(descriptor[None], np.float32),
                                       np.array([frame_id], np.int64))
                self._indexes[scene_id] = (version, index)
                # the write only reads the index, as searches do, so they need not wait for it; the next
                # add does (self._lock)
                behind = index.ntotal - self._index_saved.get(scene_id, 0)
                if self.blobs.index_on_append and behind >= max(INDEX_SAVE_MIN, index.ntotal // 8):
                    self._save_index(scene_id, version, index)
                return
        if self.blobs.index_on_append:
            self._refresh_index(scene_id)

    def _save_index(self, scene_id: str, version: int, index) -> None:
        try:
            self.blobs.save_index(scene_id, version, index)
        except StoreUnavailable:
            return   # derived data: the next reader of this version builds it again
        self._index_saved[scene_id] = index.ntotal

    def delete_frame(self, scene_id: str, frame_id: int) -> None:
        info = self.get_frame(scene_id, frame_id)
        uid = self.meta.delete_frame(scene_id, info.id)
        if uid is None:   # deleted by a concurrent request
            raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
        self.blobs.discard_frame(scene_id, uid)
        self._forget_views(scene_id, uid)
        if self.blobs.index_on_append:
            self._refresh_index(scene_id)

    def _frame_info(self, r) -> FrameInfo:
        return FrameInfo(r["id"], r["scene_id"], r["name"], r["created_at"], json.loads(r["pose"]),
                         json.loads(r["intrinsics"]), r["width"], r["height"])

    def list_frames(self, scene_id: str) -> list[FrameInfo]:
        self._require_scene(scene_id)
        return [self._frame_info(r) for r in self.meta.frames(scene_id)]

    def get_frame(self, scene_id: str, frame_id: int) -> FrameInfo:
        self._require_scene(scene_id)
        if not 0 < int(frame_id) < 2 ** 63:   # database integers are 64-bit signed
            raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
        r = self.meta.frame(scene_id, int(frame_id))
        if r is None:
            raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
        return self._frame_info(r)

    def load_views(self, scene_id: str, frame_ids: list[int], keypoints_only: bool = False) -> list[SceneView]:
        """The retrieved frames' arrays, memory-mapped from local files (the cluster backend fetches
        those not in its cache first); ``keypoints_only``: see :func:`read_view`."""
        rows = {r["id"]: r for r in self.meta.frames(scene_id, [int(f) for f in frame_ids])}
        views = []
        for fid in frame_ids:
            r = rows.get(fid)
            if r is None:   # deleted after retrieval chose it (the index follows the rows' version)
                self._require_scene(scene_id)                 # ... with its scene: 404
                raise ConflictError(f"scene {scene_id}: frame {fid} was deleted while this request ran; "
                                    "send it again")
            views.append(self._view_again(scene_id, r, keypoints_only))
        return views

    def _view_again(self, scene_id: str, row, keypoints_only: bool) -> SceneView:
        """:meth:`_view`, read again where the frame's folder went while it was read: the row moved to a
        new uid (a rewrite; the refiner rewrites each frame once, a query reads it a few times), or the
        cluster cache evicted it (fetched again, once). A folder that stays unreadable is damage."""
        for moved in self._rows_as_moved(scene_id, row, refetch_once=True):
            if moved is None:
                break
            try:
                return self._view(scene_id, moved, keypoints_only)
            except DamagedSceneError as e:
                error = e
        raise error

    def _view(self, scene_id: str, row, keypoints_only: bool) -> SceneView:
        """A frame as :func:`read_view` opens it, kept while its files stay the same. A uid names
        arrays that never change (:meth:`replace_keypoints`), so the stamp is there for damage: a file
        changed behind the store's back is opened again, and the checks of :func:`read_view` see it."""
        fdir = self.blobs.frame_dir(scene_id, row["uid"])
        try:
            stamp = tuple((st.st_ino, st.st_size, st.st_mtime_ns)
                          for st in (os.stat(fdir / name) for name in _VIEW_FILES))
        except FileNotFoundError:
            stamp = None                    # a frame without keypoints, or gone: opened every time
        key = (scene_id, row["uid"], keypoints_only)
        with self._lock:
            hit = self._views.get(key)
            if stamp is not None and hit is not None and hit[0] == stamp:
                self._views.move_to_end(key)
                return hit[1]
        view = read_view(scene_id, fdir, row, keypoints_only)
        if stamp is not None:
            with self._lock:
                self._views[key] = (stamp, view)
                while len(self._views) > VIEW_CACHE:
                    self._views.popitem(last=False)
        return view

    def _forget_views(self, scene_id: str, uid: str | None = None) -> None:
        """Close the kept views of one frame (or of the whole scene): their memory maps would hold
        deleted files' disk space, and this process should see its own replacements at once."""
        with self._lock:
            for key in [k for k in self._views if k[0] == scene_id and uid in (None, k[1])]:
                del self._views[key]

    # -- retrieval --------------------------------------------------------------------------
    def _descriptors(self, scene_id: str):
        ids, blobs, version = self.meta.descriptors(scene_id)
        desc = np.stack([np.frombuffer(b, np.float32) for b in blobs]) if blobs else None
        return ids, desc, version

    def _refresh_index(self, scene_id: str):
        """Rebuild and persist the scene's index from the database (the source of truth)."""
        with self._lock:
            ids, desc, version = self._descriptors(scene_id)
            if desc is None:
                self.blobs.drop_index(scene_id)
                self._indexes.pop(scene_id, None)
                return None
            index = build_index(desc, ids, self.index_spec)
            self._save_index(scene_id, version, index)
            self._indexes[scene_id] = (version, index)
            return index

    def _current(self, cache: dict, scene_id: str):
        """What ``cache`` holds for the scene's current version (another writer may have changed it
        since), or None; NotFoundError for an unknown scene."""
        version = self.meta.version(scene_id)
        if version is None:
            raise NotFoundError(f"unknown scene id {scene_id!r}")
        cached = cache.get(scene_id)
        return cached[1] if cached and cached[0] == version else None

    def index(self, scene_id: str):
        """The scene's index: cached per process, reloaded when another writer changed the scene,
        rebuilt when the persisted copy is missing, unreadable or disagrees with the database."""
        cached = self._current(self._indexes, scene_id)
        if cached is not None:
            return cached
        ids, _, version = self._descriptors(scene_id)
        try:
            index = self.blobs.load_index(scene_id, version)
            if not np.array_equal(np.sort(index_ids(index)), ids):
                raise ValueError("index and database disagree")
        except Exception:
            return self._refresh_index(scene_id)
        self._indexes[scene_id] = (version, index)
        self._index_saved[scene_id] = index.ntotal
        return index

    def search(self, scene_id: str, descriptor: np.ndarray, n: int) -> list[tuple[int, float]]:
        index = self.index(scene_id)
        if index is None:
            raise ConflictError(f"scene {scene_id!r} has no frames yet: register frames before localizing")
        with self._index_lock:
            hits = search(index, descriptor, n)
        if not hits:
            raise ConflictError(f"retrieval found no frame of scene {scene_id!r} for this image")
        return hits

    def cameras(self, scene_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every frame's camera: ids (n,), camera-to-world poses (n, 4, 4) and intrinsics (n, 4) as
        fx, fy, cx, cy at the backbone resolution; for pose-guided retrieval. Cached per scene version."""
        cached = self._current(self._cameras, scene_id)
        if cached is not None:
            return cached
        version, rows = self.meta.cameras(scene_id)
        ids = np.array([r["id"] for r in rows], np.int64)
        poses = np.array([json.loads(r["pose"]) for r in rows], np.float64).reshape(-1, 4, 4)
        ks = [json.loads(r["intrinsics"]) for r in rows]
        k = np.array([[d["fx"], d["fy"], d["cx"], d["cy"]] for d in ks], np.float64).reshape(-1, 4)
        with self._lock:
            self._cameras[scene_id] = (version, (ids, poses, k))
        return ids, poses, k

    # -- map refinement queue ---------------------------------------------------------------
    # Frames uploaded one by one wait in the metadata for the map's two-sided triangulation
    # (service/refiner.py): every process sees which scenes are being refined, and a frame whose
    # process stopped before refining it is refined by the next one, once its lease has run out.
    def queue_refinement(self, scene_id: str, frame_ids: list[int]) -> None:
        """Queue the frames for refinement; those already queued, or being refined, are queued again."""
        self.meta.queue_refinement(scene_id, frame_ids, time.time())

    def claim_refinement(self, owner: str, quiet_s: float, lease_s: float,
                         scene_id: str | None = None) -> tuple[str, list[int]] | None:
        """The frames of the scene that has had no new one for ``quiet_s`` the longest, leased to
        ``owner`` for ``lease_s``; None when no scene is due. ``scene_id``: that scene's free frames,
        however lately they came (a query has asked for the scene: its uploads are taken as done)."""
        now = time.time()
        if scene_id is not None:
            return self.meta.claim_refinement(owner, now, now, lease_s, scene_id)
        return self.meta.claim_refinement(owner, now - quiet_s, now, lease_s)

    def renew_refinement(self, owner: str, frame_ids: list[int], lease_s: float) -> bool:
        """Extend the lease; False when none of the frames is queued under ``owner`` any more (deleted)."""
        return self.meta.renew_refinement(owner, frame_ids, time.time() + lease_s) > 0

    def finish_refinement(self, owner: str, frame_ids: list[int]) -> int:
        """The frames' refinement done; how many of them were still ``owner``'s (the others were queued
        again meanwhile, or deleted)."""
        return self.meta.finish_refinement(owner, frame_ids)

    def release_refinement(self, owner: str, frame_ids: list[int]) -> None:
        """Give the frames back unrefined (a process stopping), for any process to claim at once."""
        self.meta.release_refinement(owner, frame_ids)

    def ask_refinement(self, scene_id: str, frame_ids: list[int], for_s: float) -> None:
        """A query wants these queued frames of the scene refined first, for the next ``for_s`` seconds
        (as long as it may wait), by whichever process holds them, now or once claimed: the ask is the
        store's, so a replica refining a scene's frames puts the ones a query on another replica waits
        for before its own order (service.refiner). A frame whose ask is still live keeps it: the
        queries that asked first are served first. An ask ends, so that the frames of queries long
        answered do not go before those of the query waiting now."""
        if len(frame_ids):
            now = time.time()
            self.meta.ask_refinement(scene_id, frame_ids, now, now + for_s)

    def asked_refinement(self, owner: str, scene_id: str) -> list[int]:
        """``owner``'s frames of the scene with a live ask, the ask that ends first first."""
        return self.meta.asked_refinement(owner, scene_id, time.time())

    def refining_scenes(self) -> set[str]:
        return self.meta.refining_scenes()

    def queued_frames(self, scene_id: str, frame_ids: list[int]) -> dict[int, str | None]:
        """Which of the scene's frames are queued for refinement, each with the owner refining it under
        a lease still running (None: free for any process to claim)."""
        return self.meta.queued_frames(scene_id, frame_ids, time.time()) if len(frame_ids) else {}

    # -- import jobs ------------------------------------------------------------------------
    def create_job(self, scene_id: str, total: int) -> JobInfo:
        self._require_scene(scene_id)
        now = time.time()
        job = JobInfo(uuid.uuid4().hex[:16], scene_id, "queued", 0, total, [], [], now, now)
        self.meta.insert_job(job)
        return job

    def update_job(self, job: JobInfo) -> None:
        job.updated_at = time.time()
        self.meta.update_job(job)

    def get_job(self, job_id: str) -> JobInfo:
        job = self.meta.get_job(str(job_id))
        if job is None:
            raise NotFoundError(f"unknown job id {job_id!r}")
        return job

    def close(self) -> None:
        """Release the backend's connections (the cluster store's pool)."""
        close = getattr(self.meta, "close", None)
        if close is not None:
            close()
