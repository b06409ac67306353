"""The embedded backend (the default, zero set-up): SQLite in WAL mode and ``.npy`` folders under
the data dir. See :mod:`scene_store.store` for the layout and the crash-safety argument."""
from __future__ import annotations

import fcntl
import functools
import io
import json
import os
import shutil
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pipeline.errors import ConflictError, NotFoundError

from .backends import FRAME_FILES, load_npy, remove_folder
from .index import load_index, save_index

_SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, created_at REAL NOT NULL,
    version INTEGER NOT NULL DEFAULT 0, keypoints TEXT NOT NULL DEFAULT 'sift');
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    uid TEXT NOT NULL, name TEXT, created_at REAL NOT NULL,
    pose TEXT NOT NULL, intrinsics TEXT NOT NULL, shapes TEXT NOT NULL,
    width INTEGER NOT NULL, height INTEGER NOT NULL, descriptor BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS frames_scene ON frames(scene_id);
CREATE TABLE IF NOT EXISTS refinements (
    frame_id INTEGER PRIMARY KEY REFERENCES frames(id) ON DELETE CASCADE,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    queued_at REAL NOT NULL, owner TEXT, lease_until REAL, asked_until REAL);
CREATE INDEX IF NOT EXISTS refinements_scene ON refinements(scene_id);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, scene_id TEXT NOT NULL, status TEXT NOT NULL, done INTEGER NOT NULL,
    total INTEGER NOT NULL, frame_ids TEXT NOT NULL, errors TEXT NOT NULL,
    created_at REAL NOT NULL, updated_at REAL NOT NULL);
"""
_FRAME_COLUMNS = ("scene_id", "uid", "name", "created_at", "pose", "intrinsics", "shapes", "width", "height",
                  "descriptor")
_SCENES = "SELECT s.*, (SELECT COUNT(*) FROM frames f WHERE f.scene_id = s.id) AS n FROM scenes s"


# columns later releases added, each to the table an earlier release's database has without it
_ADDED_COLUMNS = (("scenes", "keypoints", "TEXT NOT NULL DEFAULT 'sift'"), ("refinements", "asked_until", "REAL"))


def _missing_columns(db) -> list[tuple[str, str, str]]:
    have = {t: {r["name"] for r in db.execute(f"PRAGMA table_info({t})")} for t in {t for t, _, _ in _ADDED_COLUMNS}}
    return [c for c in _ADDED_COLUMNS if c[1] not in have[c[0]]]


def job_row(r):
    from .store import JobInfo

    return JobInfo(r["id"], r["scene_id"], r["status"], r["done"], r["total"], json.loads(r["frame_ids"]),
                   json.loads(r["errors"]), r["created_at"], r["updated_at"])


def _id_chunks(frame_ids, size: int = 500):
    """Frame ids in chunks, each with its ``?, ?, ...`` placeholders: SQLite binds 999 values at most in
    older builds."""
    ids = [int(f) for f in frame_ids]
    for lo in range(0, len(ids), size):
        chunk = ids[lo:lo + size]
        yield chunk, ", ".join("?" * len(chunk))


class SqliteMetadata:
    def __init__(self, root: Path):
        self.db_path = Path(root) / "dsmloc.sqlite"
        self._local = threading.local()
        with self._db() as db:
            db.executescript(_SCHEMA)
        self._upgrade()

    def _upgrade(self) -> None:
        """A database an earlier release made brought up to :data:`_SCHEMA` in place (``CREATE TABLE IF
        NOT EXISTS`` leaves an existing table as it was): the scenes' keypoint layer (SIFT for every
        scene made before there was a choice) and the refinement queue's asks. Checked again inside a
        writer's transaction, so that workers opening the data dir together add each column once."""
        with self._db() as db:
            if not _missing_columns(db):
                return
        with self._tx() as db:
            for table, column, kind in _missing_columns(db):
                db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")

    @contextmanager
    def _db(self):
        """This thread's connection, opened on its first use. Why kept: opening one and setting its
        pragmas cost about as much as the statements a query runs on it (a kitchen query made 8
        connections, 3.8 ms of its calling thread's time). Every statement runs in autocommit (or in
        :meth:`_tx`'s transaction), so a kept connection holds no snapshot between two uses and sees
        every commit; a forked child opens its own."""
        db = getattr(self._local, "db", None)
        if db is None or self._local.pid != os.getpid():
            db = sqlite3.connect(self.db_path, timeout=30, isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA foreign_keys=ON")
            db.execute("PRAGMA synchronous=FULL")
            db.row_factory = sqlite3.Row
            self._local.db, self._local.pid = db, os.getpid()
        elif db.in_transaction:          # left open by a failed ROLLBACK: start clean
            db.rollback()
        yield db

    @contextmanager
    def _tx(self, mode: str = "IMMEDIATE"):
        with self._db() as db:
            db.execute(f"BEGIN {mode}")
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    # -- scenes -----------------------------------------------------------------------------
    def insert_scene(self, scene_id, name, now, keypoints="sift"):
        with self._tx() as db:
            db.execute("INSERT INTO scenes (id, name, created_at, keypoints) VALUES (?, ?, ?, ?)",
                       (scene_id, name, now, keypoints))

    def scenes(self, scene_id=None):
        with self._db() as db:
            if scene_id is None:
                return db.execute(_SCENES + " ORDER BY created_at").fetchall()
            return db.execute(_SCENES + " WHERE id = ?", (scene_id,)).fetchall()

    def scene_exists(self, scene_id):
        with self._db() as db:
            return db.execute("SELECT 1 FROM scenes WHERE id = ?", (scene_id,)).fetchone() is not None

    def version(self, scene_id):
        with self._db() as db:
            row = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
        return None if row is None else row["version"]

    def delete_scene(self, scene_id):
        with self._tx() as db:
            db.execute("DELETE FROM frames WHERE scene_id = ?", (scene_id,))
            db.execute("DELETE FROM jobs WHERE scene_id = ?", (scene_id,))
            db.execute("DELETE FROM scenes WHERE id = ?", (scene_id,))

    def known(self) -> tuple[set, set]:
        """Scene ids and (scene id, frame uid) pairs, for the crash sweep."""
        with self._db() as db:
            return ({r["id"] for r in db.execute("SELECT id FROM scenes")},
                    {(r["scene_id"], r["uid"]) for r in db.execute("SELECT scene_id, uid FROM frames")})

    def interrupt_jobs(self):
        with self._db() as db:
            db.execute("UPDATE jobs SET status='interrupted', updated_at=? WHERE status IN ('queued','running')",
                       (time.time(),))

    # -- frames -----------------------------------------------------------------------------
    def insert_frame(self, scene_id, row, max_frames):
        with self._tx() as db:
            if db.execute("SELECT 1 FROM scenes WHERE id = ?", (scene_id,)).fetchone() is None:
                raise NotFoundError(f"unknown scene id {scene_id!r}")  # deleted meanwhile
            n = db.execute("SELECT COUNT(*) FROM frames WHERE scene_id = ?", (scene_id,)).fetchone()[0]
            if n >= max_frames:
                raise ConflictError(f"scene {scene_id!r} has reached its limit of {max_frames} "
                                    "frames (DSMLOC_MAX_FRAMES_PER_SCENE)")
            cur = db.execute(f"INSERT INTO frames ({', '.join(_FRAME_COLUMNS)}) VALUES ({', '.join('?' * 10)})",
                             tuple(row[c] for c in _FRAME_COLUMNS))
            frame_id = int(cur.lastrowid)
            db.execute("UPDATE scenes SET version = version + 1 WHERE id = ?", (scene_id,))
            version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()["version"]
        return frame_id, version

    def delete_frame(self, scene_id, frame_id):
        with self._tx() as db:
            row = db.execute("SELECT uid FROM frames WHERE id = ? AND scene_id = ?", (frame_id, scene_id)).fetchone()
            if row is None:   # deleted by a concurrent request
                return None
            db.execute("DELETE FROM frames WHERE id = ?", (frame_id,))
            db.execute("UPDATE scenes SET version = version + 1 WHERE id = ?", (scene_id,))
        return row["uid"]

    def move_frame(self, scene_id, frame_id, uid, new_uid):
        with self._tx() as db:
            return db.execute("UPDATE frames SET uid = ? WHERE scene_id = ? AND id = ? AND uid = ?",
                              (new_uid, scene_id, int(frame_id), uid)).rowcount == 1

    def frames(self, scene_id, ids=None):
        with self._db() as db:
            if ids is None:
                return db.execute("SELECT * FROM frames WHERE scene_id = ? ORDER BY id", (scene_id,)).fetchall()
            return db.execute(f"SELECT * FROM frames WHERE scene_id = ? AND id IN ({','.join('?' * len(ids))})",
                              (scene_id, *map(int, ids))).fetchall()

    def frame(self, scene_id, frame_id):
        with self._db() as db:
            return db.execute("SELECT * FROM frames WHERE scene_id = ? AND id = ?", (scene_id, int(frame_id))).fetchone()

    def descriptors(self, scene_id):
        with self._tx("") as db:   # one read transaction: the rows and the version of the same snapshot
            rows = db.execute("SELECT id, descriptor FROM frames WHERE scene_id = ? ORDER BY id", (scene_id,)).fetchall()
            version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
        return (np.array([r["id"] for r in rows], np.int64), [r["descriptor"] for r in rows],
                version["version"] if version else -1)

    def cameras(self, scene_id):
        with self._tx("") as db:
            version = db.execute("SELECT version FROM scenes WHERE id = ?", (scene_id,)).fetchone()
            if version is None:
                raise NotFoundError(f"unknown scene id {scene_id!r}")
            rows = db.execute("SELECT id, pose, intrinsics FROM frames WHERE scene_id = ? ORDER BY id",
                              (scene_id,)).fetchall()
        return version["version"], rows

    # -- jobs -------------------------------------------------------------------------------
    # -- map refinement queue (service.refiner) ------------------------------------------------
    def queue_refinement(self, scene_id, frame_ids, now):
        with self._tx() as db:   # (frames deleted meanwhile are left out by the SELECT)
            db.executemany("INSERT INTO refinements (frame_id, scene_id, queued_at) SELECT id, scene_id, ? "
                           "FROM frames WHERE id = ? AND scene_id = ? ON CONFLICT (frame_id) DO UPDATE SET "
                           "queued_at = excluded.queued_at, owner = NULL, lease_until = NULL",
                           [(now, int(f), scene_id) for f in frame_ids])

    def claim_refinement(self, owner, quiet_before, now, lease_s, scene_id=None):
        only, args = ("WHERE scene_id = ?", (scene_id,)) if scene_id is not None else ("", ())
        with self._db() as db:   # every worker asks every second: most often a read finds nothing
            if db.execute(f"SELECT 1 FROM refinements {only} LIMIT 1", args).fetchone() is None:
                return None
        with self._tx() as db:   # IMMEDIATE: one claimer at a time on this host
            r = db.execute(f"SELECT scene_id, MAX(queued_at) AS last FROM refinements {only} GROUP BY scene_id "
                           "HAVING MAX(queued_at) <= ? AND SUM(owner IS NULL OR lease_until < ?) > 0 "
                           "ORDER BY last LIMIT 1", (*args, quiet_before, now)).fetchone()
            if r is None:
                return None
            free = "scene_id = ? AND (owner IS NULL OR lease_until < ?)"
            ids = [row["frame_id"] for row in db.execute(f"SELECT frame_id FROM refinements WHERE {free} "
                                                         "ORDER BY frame_id", (r["scene_id"], now))]
            db.execute(f"UPDATE refinements SET owner = ?, lease_until = ? WHERE {free}",
                       (owner, now + lease_s, r["scene_id"], now))
        return r["scene_id"], ids

    def _owned_rows(self, sql, owner, frame_ids, *before):
        """``sql`` on this owner's rows of ``frame_ids``; how many rows it touched."""
        n = 0
        with self._tx() as db:
            for chunk, marks in _id_chunks(frame_ids):
                n += db.execute(f"{sql} WHERE owner = ? AND frame_id IN ({marks})", (*before, owner, *chunk)).rowcount
        return n

    def renew_refinement(self, owner, frame_ids, until):
        return self._owned_rows("UPDATE refinements SET lease_until = ?", owner, frame_ids, until)

    def finish_refinement(self, owner, frame_ids):
        return self._owned_rows("DELETE FROM refinements", owner, frame_ids)

    def release_refinement(self, owner, frame_ids):
        self._owned_rows("UPDATE refinements SET owner = NULL, lease_until = NULL", owner, frame_ids)

    def ask_refinement(self, scene_id, frame_ids, now, until):
        """A write, behind the uploads' while a robot maps: 3.3 ms at the median, 21 at most, for the
        55 of 138 kitchen queries that had queued frames (docs/results/http-two-workers.txt, section 2)."""
        with self._tx() as db:
            for chunk, marks in _id_chunks(frame_ids):
                db.execute("UPDATE refinements SET asked_until = ? WHERE scene_id = ? AND "
                           f"(asked_until IS NULL OR asked_until < ?) AND frame_id IN ({marks})",
                           (until, scene_id, now, *chunk))

    def asked_refinement(self, owner, scene_id, now):
        with self._db() as db:
            return [r["frame_id"] for r in db.execute(
                "SELECT frame_id FROM refinements WHERE scene_id = ? AND owner = ? AND asked_until >= ? "
                "ORDER BY asked_until, frame_id", (scene_id, owner, now))]

    def refining_scenes(self):
        with self._db() as db:
            return {r["scene_id"] for r in db.execute("SELECT DISTINCT scene_id FROM refinements")}

    def queued_frames(self, scene_id, frame_ids, now):
        found = {}
        with self._db() as db:
            for chunk, marks in _id_chunks(frame_ids):
                found.update((r["frame_id"], r["owner"]) for r in db.execute(
                    "SELECT frame_id, CASE WHEN lease_until >= ? THEN owner END AS owner FROM refinements "
                    f"WHERE scene_id = ? AND frame_id IN ({marks})", (now, scene_id, *chunk)))
        return found

    def insert_job(self, job):
        with self._tx() as db:
            db.execute("INSERT INTO jobs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (job.id, job.scene_id, job.status, job.done, job.total, json.dumps(job.frame_ids),
                        json.dumps(job.errors), job.created_at, job.updated_at))

    def update_job(self, job):
        with self._tx() as db:
            db.execute("UPDATE jobs SET status=?, done=?, total=?, frame_ids=?, errors=?, updated_at=? WHERE id=?",
                       (job.status, job.done, job.total, json.dumps(job.frame_ids), json.dumps(job.errors),
                        job.updated_at, job.id))

    def get_job(self, job_id):
        with self._db() as db:
            r = db.execute("SELECT * FROM jobs WHERE id = ?", (str(job_id),)).fetchone()
        return None if r is None else job_row(r)


# ------------------------------------------------------------------------------------------------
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


def npy_problem(path: Path, shape: tuple[int, int], dtype) -> str | None:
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


def frame_dir_problem(fdir: Path, shapes: list) -> str | None:
    """Cheap integrity check of one frame folder from file sizes; None when it is complete."""
    n = sum(h * w for h, w, _ in shapes)
    for name, cols, dtype in (("feats.npy", shapes[0][2], np.float16), ("xyz.npy", 3, np.float32)):
        problem = npy_problem(fdir / name, (n, cols), dtype)
        if problem:
            return f"{name} {problem}"
    return None


class FolderBlobs:
    """``scenes/<scene>/frames/<uid>/*.npy`` and ``scenes/<scene>/index.faiss`` under the data dir."""

    index_on_append = True
    shared = False

    def __init__(self, root: Path):
        self.root = Path(root)
        (self.root / "scenes").mkdir(parents=True, exist_ok=True)

    def scene_dir(self, scene_id: str) -> Path:
        return self.root / "scenes" / scene_id

    def create_scene(self, scene_id):
        (self.scene_dir(scene_id) / "frames").mkdir(parents=True, exist_ok=True)

    def put_frame(self, scene_id, uid, arrays):
        (self.scene_dir(scene_id) / "frames").mkdir(parents=True, exist_ok=True)
        self._publish(scene_id, uid, arrays)

    def derive_frame(self, scene_id, uid, new_uid, arrays):
        """The arrays it keeps are hard links to ``uid``'s files, not copies (a re-triangulated
        frame rewrites 12 bytes a keypoint, not its 0.9 MB of features). The scene's folder is not
        made again: FileNotFoundError when it or ``uid`` was deleted meanwhile."""
        self._publish(scene_id, new_uid, arrays, linked_from=self.frame_dir(scene_id, uid))

    def _publish(self, scene_id, uid, arrays, linked_from: Path | None = None):
        """Files written into a hidden folder, fsynced, then renamed into place at once."""
        fdir = self.scene_dir(scene_id) / "frames"
        tmp = fdir / f".{uid}.tmp"
        tmp.mkdir()
        try:
            for p in linked_from.iterdir() if linked_from is not None else ():
                if p.name in FRAME_FILES and p.name not in arrays:
                    try:
                        os.link(p, tmp / p.name)
                    except OSError:               # a file system without hard links
                        _fsync_write(tmp / p.name, load_npy(p))
            for name, a in arrays.items():
                _fsync_write(tmp / name, a)
            os.replace(tmp, fdir / uid)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def discard_frame(self, scene_id, uid):
        remove_folder(self.scene_dir(scene_id) / "frames" / uid)

    def frame_dir(self, scene_id, uid):
        return self.scene_dir(scene_id) / "frames" / uid

    def delete_scene(self, scene_id):
        remove_folder(self.scene_dir(scene_id))   # gone at once for a reader, as a frame's folder is

    def damage(self, scene_id, rows):
        for r in rows:
            problem = frame_dir_problem(self.frame_dir(scene_id, r["uid"]), json.loads(r["shapes"]))
            if problem:
                return f"frame {r['id']}: {problem}"
        return None

    def save_index(self, scene_id, version, index):
        save_index(index, self.scene_dir(scene_id) / "index.faiss")

    def load_index(self, scene_id, version):
        return load_index(self.scene_dir(scene_id) / "index.faiss")   # checked against the database by the caller

    def drop_index(self, scene_id):
        (self.scene_dir(scene_id) / "index.faiss").unlink(missing_ok=True)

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

    def sweep(self, meta: SqliteMetadata) -> None:
        """Remove what a crash may have left: temp folders, frame folders without a row, half-written
        array replacements inside frame folders, and the folders of deleted scenes; jobs that were running are marked interrupted. Only when no
        process is writing: with several workers on one data dir, a busy sibling means nothing
        crashed, and its temp files are work in progress."""
        with self.exclusive(blocking=False) as alone:
            if not alone:
                return
            known, uids = meta.known()
            meta.interrupt_jobs()
            shutil.rmtree(self.root / "tmp", ignore_errors=True)  # uploads of imports a crash interrupted
            for sdir in (self.root / "scenes").iterdir():
                if sdir.name not in known:
                    shutil.rmtree(sdir, ignore_errors=True)
                    continue
                fdir = sdir / "frames"
                for f in fdir.iterdir() if fdir.exists() else []:
                    if (sdir.name, f.name) not in uids:
                        shutil.rmtree(f, ignore_errors=True)
                    elif f.is_dir():
                        for tmp in f.glob(".*.tmp"):   # an in-place replacement (earlier releases) a crash interrupted
                            tmp.unlink(missing_ok=True)
                for tmp in sdir.glob(".*.tmp"):
                    tmp.unlink(missing_ok=True)
