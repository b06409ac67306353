"""The scene store on disk: SQLite for metadata, memory-mappable ``.npy`` files for frame arrays,
a persisted FAISS index per scene.

Layout under the data dir::

    dsmloc.sqlite                 scenes, frames, jobs (WAL mode: many readers, one writer)
    scenes/<scene>/frames/<uid>/  feats.npy (float16, all levels stacked) and xyz.npy (float32)
    scenes/<scene>/index.faiss    retrieval index (frame ids inside)

Crash safety, by construction rather than by recovery code:
* a frame's files are written into a hidden temp folder, fsynced and renamed into place; only then
  is its row inserted, in one transaction. A frame exists iff its row exists, so a kill at any point
  leaves either the whole frame or none of it; unreferenced folders are swept on start.
* the FAISS index is derived data: written atomically, checked against the database (the ids inside
  it) when loaded, rebuilt from the descriptors kept in SQLite if they disagree.
* scenes are independent: a scene whose files are damaged is reported as such and refuses to
  localize, the others keep serving.
"""
from __future__ import annotations

import functools
import io
import fcntl
import json
import os
import re
import shutil
import sqlite3
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from pipeline.camera import Intrinsics
from pipeline.correlation import SceneView
from pipeline.errors import ConflictError, DamagedSceneError, InputError, NotFoundError

from .index import build_index, index_ids, load_index, save_index, search

_ID = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, created_at REAL NOT NULL,
    version INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    uid TEXT NOT NULL, name TEXT, created_at REAL NOT NULL,
    pose TEXT NOT NULL, intrinsics TEXT NOT NULL, shapes TEXT NOT NULL,
    width INTEGER NOT NULL, height INTEGER NOT NULL, descriptor BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS frames_scene ON frames(scene_id);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, scene_id TEXT NOT NULL, status TEXT NOT NULL, done INTEGER NOT NULL,
    total INTEGER NOT NULL, frame_ids TEXT NOT NULL, errors TEXT NOT NULL,
    created_at REAL NOT NULL, updated_at REAL NOT NULL);
"""


@dataclass
class SceneInfo:
    id: str
    name: str
    created_at: float
    frames: int
    damaged: str | None = None   # why the scene cannot serve, if it cannot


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
    kp_desc: np.ndarray | None = None  # (n, 128) uint8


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


def _fsync_write(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, array)
        f.flush()
        os.fsync(f.fileno())


@functools.lru_cache(maxsize=64)
def _npy_size(descr: str, shape: tuple[int, ...]) -> int:
    """Bytes of the file ``np.save`` writes for a C-order array (format 1.0 header + data)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.tell() + int(np.prod(shape)) * np.dtype(descr).itemsize


def _npy_problem(path: Path, shape: tuple[int, int], dtype) -> str | None:
    """Why ``path`` is not a complete .npy array of ``shape``, or None. One stat when the size is
    what this numpy writes; otherwise the header is read (files from another numpy version)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return "is missing"
    except OSError as e:
        return f"is unreadable ({e.strerror})"
    if size == _npy_size(np.dtype(dtype).str, tuple(shape)):
        return None
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                return f"has an unsupported .npy version {version}"
            found, _, found_dtype = read_header(f)
            expected = f.tell() + int(np.prod(found)) * found_dtype.itemsize
    except (OSError, ValueError, EOFError):  # numpy raises ValueError/EOFError for bad or short headers
        return "is unreadable (not an .npy array)"
    if tuple(found) != tuple(shape) or found_dtype != np.dtype(dtype):
        return f"holds {found_dtype} {list(found)}, expected {np.dtype(dtype)} {list(shape)}"
    if size != expected:
        return f"is truncated or padded ({size} bytes, expected {expected})"
    return None


def check_id(value: str, what: str = "scene id") -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise NotFoundError(f"unknown {what} {value!r}")
    return value


MAX_FRAMES_PER_SCENE = 10_000
"""Default frame limit per scene (DSMLOC_MAX_FRAMES_PER_SCENE)."""


class SceneStore:
    def __init__(self, root: Path | str, index_spec: str = "Flat", max_frames_per_scene: int = MAX_FRAMES_PER_SCENE):
        self.root = Path(root)
        self.index_spec = index_spec
        self.max_frames_per_scene = max_frames_per_scene
        (self.root / "scenes").mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / "dsmloc.sqlite"
        self._indexes: dict[str, tuple[int, object]] = {}
        self._cameras: dict[str, tuple[int, tuple]] = {}
        self._lock = threading.Lock()
        with self._db() as db:
            db.executescript(_SCHEMA)
        self.sweep()

    # -- plumbing ---------------------------------------------------------------------------
    @contextmanager
    def _db(self):
        db = sqlite3.connect(self.db_path, timeout=30, isolation_level=None)
        try:
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA foreign_keys=ON")
            db.execute("PRAGMA synchronous=FULL")
            db.row_factory = sqlite3.Row
            yield db
        finally:
            db.close()

    @contextmanager
    def _tx(self):
        with self._db() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    def scene_dir(self, scene_id: str) -> Path:
        return self.root / "scenes" / check_id(scene_id)

    @contextmanager
    def writer(self):
        """Held (shared) by every write in progress, in every process using this data dir, so that a
        starting process never sweeps away another's half-done work (see :meth:`sweep`)."""
        with open(self.root / ".lock", "a+b") as f:
            fcntl.flock(f, fcntl.LOCK_SH)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    @contextmanager
    def exclusive(self, blocking: bool = True):
        """Exclusive use of the data dir (no write in progress anywhere); yields False if not
        ``blocking`` and another process is writing."""
        with open(self.root / ".lock", "a+b") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def sweep(self) -> None:
        """Remove what a crash may have left: temp folders, frame folders without a row, and the
        folders of deleted scenes; jobs that were running are marked interrupted. Only when no
        process is writing: with several workers on one data dir, a busy sibling means nothing
        crashed, and its temp files are work in progress."""
        with self.exclusive(blocking=False) as alone:
            if alone:
                self._sweep()

    def _sweep(self) -> None:
        with self._db() as db:
            known = {r["id"] for r in db.execute("SELECT id FROM scenes")}
            uids = {(r["scene_id"], r["uid"]) for r in db.execute("SELECT scene_id, uid FROM frames")}
            db.execute("UPDATE jobs SET status='interrupted', updated_at=? WHERE status IN ('queued','running')",
                       (time.time(),))
        shutil.rmtree(self.root / "tmp", ignore_errors=True)  # uploads unpacked for imports a crash interrupted
        for sdir in (self.root / "scenes").iterdir():
            if sdir.name not in known:
                shutil.rmtree(sdir, ignore_errors=True)
                continue
            fdir = sdir / "frames"
            for f in fdir.iterdir() if fdir.exists() else []:
                if (sdir.name, f.name) not in uids:
                    shutil.rmtree(f, ignore_errors=True)
            for tmp in sdir.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)

    # -- scenes -----------------------------------------------------------------------------
    def create_scene(self, name: str) -> SceneInfo:
        if not isinstance(name, str) or not name.strip() or len(name) > 200:
            raise InputError("name", "must be a non-empty string of at most 200 characters")
        scene_id = uuid.uuid4().hex[:12]
        now = time.time()
        with self._tx() as db:
            db.execute("INSERT INTO scenes (id, name, created_at) VALUES (?, ?, ?)", (scene_id, name.strip(), now))
        (self.scene_dir(scene_id) / "frames").mkdir(parents=True, exist_ok=True)
        return SceneInfo(scene_id, name.strip(), now, 0)

    def _scene_info(self, row) -> SceneInfo:
        return SceneInfo(row["id"], row["name"], row["created_at"], row["n"], self.damage(row["id"]))

    def list_scenes(self) -> list[SceneInfo]:
        with self._db() as db:
            rows = db.execute("SELECT s.*, (SELECT COUNT(*) FROM frames f WHERE f.scene_id = s.id) AS n "
                              "FROM scenes s ORDER BY created_at").fetchall()
        return [self._scene_info(r) for r in rows]

    def get_scene(self, scene_id: str) -> SceneInfo:
        check_id(scene_id)
        with self._db() as db:
            row = db.execute("SELECT s.*, (SELECT COUNT(*) FROM frames f WHERE f.scene_id = s.id) AS n "
                             "FROM scenes s WHERE id = ?", (scene_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"unknown scene id {scene_id!r}")
        return self._scene_info(row)

    def delete_scene(self, scene_id: str) -> None:
        self._require_scene(scene_id)
        with self._tx() as db:
            db.execute("DELETE FROM frames WHERE scene_id = ?", (scene_id,))
            db.execute("DELETE FROM jobs WHERE scene_id = ?", (scene_id,))
            db.execute("DELETE FROM scenes WHERE id = ?", (scene_id,))
        self._indexes.pop(scene_id, None)
        self._cameras.pop(scene_id, None)
        shutil.rmtree(self.scene_dir(scene_id), ignore_errors=True)

    def damage(self, scene_id: str) -> str | None:
        """Cheap integrity check from file sizes (each array file present and exactly as long as the
        frame's shapes need; a header is read only when a size is off); None when the scene is
        healthy. Contents are not read: damage inside the data shows when the frame is loaded."""
        sdir = self.scene_dir(scene_id)
        with self._db() as db:
            rows = db.execute("SELECT id, uid, shapes FROM frames WHERE scene_id = ?", (scene_id,)).fetchall()
        for r in rows:
            shapes = json.loads(r["shapes"])
            n = sum(h * w for h, w, _ in shapes)
            for name, cols, dtype in (("feats.npy", shapes[0][2], np.float16), ("xyz.npy", 3, np.float32)):
                problem = _npy_problem(sdir / "frames" / r["uid"] / name, (n, cols), dtype)
                if problem:
                    return f"frame {r['id']}: {name} {problem}"
        return None

    # -- frames -----------------------------------------------------------------------------
    def _require_scene(self, scene_id: str) -> None:
        """Existence only (no integrity scan): what writers need, O(1)."""
        check_id(scene_id)
        with self._db() as db:
            if db.execute("SELECT 1 FROM scenes WHERE id = ?", (scene_id,)).fetchone() is None:
                raise NotFoundError(f"unknown scene id {scene_id!r}")

    def add_frame(self, scene_id: str, rec: FrameRecord) -> int:
        with self.writer():
            return self._add_frame(scene_id, rec)

    def _add_frame(self, scene_id: str, rec: FrameRecord) -> int:
        self._require_scene(scene_id)
        uid = uuid.uuid4().hex
        fdir = self.scene_dir(scene_id) / "frames"
        fdir.mkdir(parents=True, exist_ok=True)
        tmp = fdir / f".{uid}.tmp"
        tmp.mkdir()
        try:
            shapes = [list(f.shape) for f in rec.feats]
            _fsync_write(tmp / "feats.npy", np.concatenate([f.reshape(-1, f.shape[-1]) for f in rec.feats]).astype(np.float16))
            _fsync_write(tmp / "xyz.npy", np.concatenate([x.reshape(-1, 3) for x in rec.xyz]).astype(np.float32))
            if rec.kp_xyz is not None:
                _fsync_write(tmp / "kp_xyz.npy", np.asarray(rec.kp_xyz, np.float32).reshape(-1, 3))
                _fsync_write(tmp / "kp_desc.npy", np.asarray(rec.kp_desc, np.uint8).reshape(-1, 128))
            os.replace(tmp, fdir / uid)
        except BaseException as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, OSError):   # the scene's folder vanished under us: it was deleted meanwhile
                self._require_scene(scene_id)
            raise
        try:
            with self._tx() as db:
                if db.execute("SELECT 1 FROM scenes WHERE id = ?", (scene_id,)).fetchone() is None:
                    raise NotFoundError(f"unknown scene id {scene_id!r}")  # deleted meanwhile
                n = db.execute("SELECT COUNT(*) FROM frames WHERE scene_id = ?", (scene_id,)).fetchone()[0]
                if n >= self.max_frames_per_scene:
                    raise ConflictError(f"scene {scene_id!r} has reached its limit of {self.max_frames_per_scene} "
                                        "frames (DSMLOC_MAX_FRAMES_PER_SCENE)")
                cur = db.execute(
                    "INSERT INTO frames (scene_id, uid, name, created_at, pose, intrinsics, shapes, width, height,"
                    " descriptor) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (scene_id, uid, rec.name, time.time(), json.dumps(rec.pose.tolist()),
                     json.dumps(rec.intrinsics.as_dict()), json.dumps(shapes), rec.width, rec.height,
                     np.ascontiguousarray(rec.descriptor, np.float32).tobytes()))
                frame_id = int(cur.lastrowid)
                db.execute("UPDATE scenes SET version = version + 1 WHERE id = ?", (scene_id,))
                version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()["version"]
        except BaseException:
            shutil.rmtree(fdir / uid, ignore_errors=True)
            raise
        self._append_to_index(scene_id, frame_id, rec.descriptor, version)
        return frame_id

    def _append_to_index(self, scene_id: str, frame_id: int, descriptor: np.ndarray, version: int) -> None:
        """Add one frame to the cached index when it is exactly one version behind (the common case
        of a single writer); otherwise rebuild from the database. Keeps imports O(n), not O(n^2)."""
        with self._lock:
            cached = self._indexes.get(scene_id)
            if cached is not None and cached[0] == version - 1 and cached[1].is_trained:
                # add to a copy and swap it in: searches running on the cached object are never
                # disturbed (FAISS allows concurrent searches, not a search during an add)
                index = faiss.clone_index(cached[1])
                index.add_with_ids(np.ascontiguousarray(descriptor[None], np.float32), np.array([frame_id], np.int64))
                save_index(index, self.scene_dir(scene_id) / "index.faiss")
                self._indexes[scene_id] = (version, index)
                return
        self._refresh_index(scene_id)

    def delete_frame(self, scene_id: str, frame_id: int) -> None:
        info = self.get_frame(scene_id, frame_id)
        with self._tx() as db:
            row = db.execute("SELECT uid FROM frames WHERE id = ?", (info.id,)).fetchone()
            if row is None:   # deleted by a concurrent request
                raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
            uid = row["uid"]
            db.execute("DELETE FROM frames WHERE id = ?", (info.id,))
            db.execute("UPDATE scenes SET version = version + 1 WHERE id = ?", (scene_id,))
        shutil.rmtree(self.scene_dir(scene_id) / "frames" / uid, ignore_errors=True)
        self._refresh_index(scene_id)

    def _frame_info(self, r) -> FrameInfo:
        return FrameInfo(r["id"], r["scene_id"], r["name"], r["created_at"], json.loads(r["pose"]),
                         json.loads(r["intrinsics"]), r["width"], r["height"])

    def list_frames(self, scene_id: str) -> list[FrameInfo]:
        self._require_scene(scene_id)
        with self._db() as db:
            rows = db.execute("SELECT * FROM frames WHERE scene_id = ? ORDER BY id", (scene_id,)).fetchall()
        return [self._frame_info(r) for r in rows]

    def get_frame(self, scene_id: str, frame_id: int) -> FrameInfo:
        self._require_scene(scene_id)
        if not 0 < int(frame_id) < 2 ** 63:   # SQLite integers are 64-bit signed
            raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
        with self._db() as db:
            r = db.execute("SELECT * FROM frames WHERE scene_id = ? AND id = ?", (scene_id, int(frame_id))).fetchone()
        if r is None:
            raise NotFoundError(f"unknown frame id {frame_id} in scene {scene_id!r}")
        return self._frame_info(r)

    def load_views(self, scene_id: str, frame_ids: list[int]) -> list[SceneView]:
        """The retrieved frames' arrays, memory-mapped (features stay float16 on disk)."""
        with self._db() as db:
            rows = {r["id"]: r for r in db.execute(
                f"SELECT * FROM frames WHERE scene_id = ? AND id IN ({','.join('?' * len(frame_ids))})",
                (scene_id, *map(int, frame_ids)))}
        views = []
        for fid in frame_ids:
            r = rows.get(fid)
            if r is None:
                raise DamagedSceneError(f"scene {scene_id}: index names frame {fid} that is not stored")
            fdir = self.scene_dir(scene_id) / "frames" / r["uid"]
            try:
                feats = np.load(fdir / "feats.npy", mmap_mode="r")
                xyz = np.load(fdir / "xyz.npy", mmap_mode="r")
                shapes = json.loads(r["shapes"])
                f_levels, x_levels, o = [], [], 0
                for h, w, c in shapes:
                    f_levels.append(feats[o:o + h * w].reshape(h, w, c))
                    x_levels.append(np.asarray(xyz[o:o + h * w]).reshape(h, w, 3))
                    o += h * w
                if o != len(feats) or o != len(xyz):
                    raise ValueError("array sizes do not match the frame's shapes")
            except (OSError, ValueError, EOFError) as e:  # np.load raises EOFError on an empty file
                raise DamagedSceneError(f"scene {scene_id}: frame {fid} is unreadable ({e})") from e
            kp_xyz = kp_desc = None
            if (fdir / "kp_xyz.npy").exists():
                try:
                    kp_xyz = np.load(fdir / "kp_xyz.npy", mmap_mode="r")
                    kp_desc = np.load(fdir / "kp_desc.npy", mmap_mode="r")
                    if kp_xyz.shape[1:] != (3,) or kp_desc.shape != (len(kp_xyz), 128):
                        raise ValueError("keypoint arrays do not match")
                except (OSError, ValueError, EOFError) as e:
                    raise DamagedSceneError(f"scene {scene_id}: frame {fid} keypoints are unreadable ({e})") from e
            views.append(SceneView(f_levels, x_levels, np.array(json.loads(r["pose"])),
                                   Intrinsics(**json.loads(r["intrinsics"])), fid, kp_xyz, kp_desc))
        return views

    # -- retrieval --------------------------------------------------------------------------
    def _descriptors(self, scene_id: str):
        with self._db() as db:   # one read transaction: the rows and the version of the same snapshot
            db.execute("BEGIN")
            rows = db.execute("SELECT id, descriptor FROM frames WHERE scene_id = ? ORDER BY id", (scene_id,)).fetchall()
            version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
            db.execute("COMMIT")
        ids = np.array([r["id"] for r in rows], np.int64)
        desc = np.stack([np.frombuffer(r["descriptor"], np.float32) for r in rows]) if rows else None
        return ids, desc, (version["version"] if version else -1)

    def _refresh_index(self, scene_id: str):
        """Rebuild and persist the scene's index from SQLite (the source of truth)."""
        with self._lock:
            ids, desc, version = self._descriptors(scene_id)
            path = self.scene_dir(scene_id) / "index.faiss"
            if desc is None:
                path.unlink(missing_ok=True)
                self._indexes.pop(scene_id, None)
                return None
            index = build_index(desc, ids, self.index_spec)
            save_index(index, path)
            self._indexes[scene_id] = (version, index)
            return index

    def index(self, scene_id: str):
        """The scene's index: cached per process, reloaded when another writer changed the scene,
        rebuilt when the persisted file is missing, unreadable or disagrees with the database."""
        with self._db() as db:
            row = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"unknown scene id {scene_id!r}")
        cached = self._indexes.get(scene_id)
        if cached and cached[0] == row["version"]:
            return cached[1]
        path = self.scene_dir(scene_id) / "index.faiss"
        ids, _, version = self._descriptors(scene_id)
        try:
            index = load_index(path)
            if not np.array_equal(np.sort(index_ids(index)), ids):
                raise ValueError("index and database disagree")
        except Exception:
            return self._refresh_index(scene_id)
        self._indexes[scene_id] = (version, index)
        return index

    def search(self, scene_id: str, descriptor: np.ndarray, n: int) -> list[tuple[int, float]]:
        index = self.index(scene_id)
        if index is None:
            raise ConflictError(f"scene {scene_id!r} has no frames yet: register frames before localizing")
        hits = search(index, descriptor, n)
        if not hits:
            raise ConflictError(f"retrieval found no frame of scene {scene_id!r} for this image")
        return hits

    def cameras(self, scene_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every frame's camera: ids (n,), camera-to-world poses (n, 4, 4) and intrinsics (n, 4) as
        fx, fy, cx, cy at the backbone resolution; for pose-guided retrieval. Cached per scene version."""
        with self._db() as db:
            db.execute("BEGIN")
            version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
            if version is None:
                db.execute("COMMIT")
                raise NotFoundError(f"unknown scene id {scene_id!r}")
            cached = self._cameras.get(scene_id)
            if cached and cached[0] == version["version"]:
                db.execute("COMMIT")
                return cached[1]
            rows = db.execute("SELECT id, pose, intrinsics FROM frames WHERE scene_id = ? ORDER BY id",
                              (scene_id,)).fetchall()
            db.execute("COMMIT")
        ids = np.array([r["id"] for r in rows], np.int64)
        poses = np.array([json.loads(r["pose"]) for r in rows], np.float64).reshape(-1, 4, 4)
        ks = [json.loads(r["intrinsics"]) for r in rows]
        k = np.array([[d["fx"], d["fy"], d["cx"], d["cy"]] for d in ks], np.float64).reshape(-1, 4)
        with self._lock:
            self._cameras[scene_id] = (version["version"], (ids, poses, k))
        return ids, poses, k

    # -- import jobs ------------------------------------------------------------------------
    def create_job(self, scene_id: str, total: int) -> JobInfo:
        self._require_scene(scene_id)
        now = time.time()
        job = JobInfo(uuid.uuid4().hex[:16], scene_id, "queued", 0, total, [], [], now, now)
        with self._tx() as db:
            db.execute("INSERT INTO jobs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (job.id, scene_id, job.status, 0, total, "[]", "[]", now, now))
        return job

    def update_job(self, job: JobInfo) -> None:
        job.updated_at = time.time()
        with self._tx() as db:
            db.execute("UPDATE jobs SET status=?, done=?, total=?, frame_ids=?, errors=?, updated_at=? WHERE id=?",
                       (job.status, job.done, job.total, json.dumps(job.frame_ids), json.dumps(job.errors),
                        job.updated_at, job.id))

    def get_job(self, job_id: str) -> JobInfo:
        with self._db() as db:
            r = db.execute("SELECT * FROM jobs WHERE id = ?", (str(job_id),)).fetchone()
        if r is None:
            raise NotFoundError(f"unknown job id {job_id!r}")
        return JobInfo(r["id"], r["scene_id"], r["status"], r["done"], r["total"], json.loads(r["frame_ids"]),
                       json.loads(r["errors"]), r["created_at"], r["updated_at"])
