"""PostgreSQL metadata for the cluster backend (``DSMLOC_DATABASE_URL=postgresql://...``).

* Schema migrations are numbered SQL files in ``scene_store/migrations`` (``0001_initial.sql``, ...).
  A starting replica applies the ones newer than ``schema_version`` in one transaction, under an
  advisory lock, so replicas starting together migrate once and a failed migration changes nothing.
* Connections come from a psycopg_pool pool; each is checked when taken out, so a database restart
  costs the requests made while it is down (503) and nothing after: no restart of dsmloc.
* Import jobs are a queue in the ``jobs`` table: any replica claims the oldest queued job with
  ``SELECT ... FOR UPDATE SKIP LOCKED`` and holds a lease it renews (heartbeat); a job whose lease
  ran out belongs to a replica that died, and the next replica to look resumes it (after three
  claims it is marked interrupted instead).
"""
from __future__ import annotations

import json
import logging
import time
from contextlib import contextmanager
from importlib import resources

import numpy as np
import psycopg
from psycopg.rows import dict_row
from psycopg_pool import ConnectionPool

from pipeline.errors import ConflictError, NotFoundError

from .backends import StoreUnavailable
from .embedded import job_row

log = logging.getLogger("dsmloc.store")
_LOCK_KEY = 0x64736D6C   # advisory lock id for migrations ("dsml")
_SCENES = "SELECT s.*, (SELECT COUNT(*) FROM frames f WHERE f.scene_id = s.id) AS n FROM scenes s"
_FRAME_COLUMNS = ("scene_id", "uid", "name", "created_at", "pose", "intrinsics", "shapes", "width", "height",
                  "descriptor")


class LeaseLost(Exception):
    """Another replica took this job over (our lease ran out): stop without writing to it."""


def migrations() -> list[tuple[int, str, str]]:
    """(number, file name, SQL) of every migration shipped, in order."""
    out = []
    for f in resources.files("scene_store").joinpath("migrations").iterdir():
        if f.name.endswith(".sql"):
            out.append((int(f.name.split("_", 1)[0]), f.name, f.read_text()))
    return sorted(out)


class PostgresMetadata:
    def __init__(self, url: str, timeout_s: float = 5.0, pool_size: int = 8):
        self.pool = ConnectionPool(url, min_size=1, max_size=pool_size, timeout=timeout_s, open=False,
                                   kwargs={"row_factory": dict_row, "connect_timeout": max(1, int(timeout_s))},
                                   check=ConnectionPool.check_connection, name="dsmloc")
        self.pool.open(wait=False)
        self._owned: dict[str, str] = {}    # job id -> the owner tag this process claimed it with
        self.migrate()

    def close(self) -> None:
        self.pool.close()

    @contextmanager
    def _tx(self):
        """One transaction (committed at the end of the block, rolled back on an exception); a lost
        or unreachable server becomes StoreUnavailable."""
        try:
            with self.pool.connection() as conn:
                with conn.cursor() as cur:
                    yield cur
        except (psycopg.OperationalError, psycopg.InterfaceError) as e:   # PoolTimeout is one too
            raise StoreUnavailable(f"database unavailable: {type(e).__name__}: {str(e).strip()[:200]}") from e

    def migrate(self) -> int:
        """Apply the migrations newer than the database's schema version; returns the version."""
        with self._tx() as cur:
            cur.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
            cur.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, "
                        "name TEXT NOT NULL, applied_at DOUBLE PRECISION NOT NULL)")
            current = cur.execute("SELECT COALESCE(MAX(version), 0) AS v FROM schema_version").fetchone()["v"]
            for number, name, sql in migrations():
                if number > current:
                    cur.execute(sql)
                    cur.execute("INSERT INTO schema_version VALUES (%s, %s, %s)", (number, name, time.time()))
                    log.info("applied migration %s", name)
                    current = number
        return current

    # -- scenes -----------------------------------------------------------------------------
    def insert_scene(self, scene_id, name, now, keypoints="sift"):
        with self._tx() as cur:
            cur.execute("INSERT INTO scenes (id, name, created_at, keypoints) VALUES (%s, %s, %s, %s)",
                        (scene_id, name, now, keypoints))

    def scenes(self, scene_id=None):
        with self._tx() as cur:
            if scene_id is None:
                return cur.execute(_SCENES + " ORDER BY created_at").fetchall()
            return cur.execute(_SCENES + " WHERE id = %s", (scene_id,)).fetchall()

    def scene_exists(self, scene_id):
        with self._tx() as cur:
            return cur.execute("SELECT 1 FROM scenes WHERE id = %s", (scene_id,)).fetchone() is not None

    def version(self, scene_id):
        with self._tx() as cur:
            row = cur.execute("SELECT version FROM scenes WHERE id = %s", (scene_id,)).fetchone()
        return None if row is None else row["version"]

    def delete_scene(self, scene_id):
        with self._tx() as cur:
            cur.execute("DELETE FROM scenes WHERE id = %s", (scene_id,))   # frames and jobs cascade

    def known(self) -> tuple[set, set]:
        with self._tx() as cur:
            return ({r["id"] for r in cur.execute("SELECT id FROM scenes")},
                    {(r["scene_id"], r["uid"]) for r in cur.execute("SELECT scene_id, uid FROM frames")})

    def versions(self) -> dict[str, int]:
        with self._tx() as cur:
            return {r["id"]: r["version"] for r in cur.execute("SELECT id, version FROM scenes")}

    # -- frames -----------------------------------------------------------------------------
    def insert_frame(self, scene_id, row, max_frames):
        with self._tx() as cur:
            # the scene's row lock serialises the writers of one scene (limit check, version bump)
            if cur.execute("SELECT 1 FROM scenes WHERE id = %s FOR UPDATE", (scene_id,)).fetchone() is None:
                raise NotFoundError(f"unknown scene id {scene_id!r}")  # deleted meanwhile
            n = cur.execute("SELECT COUNT(*) AS n FROM frames WHERE scene_id = %s", (scene_id,)).fetchone()["n"]
            if n >= max_frames:
                raise ConflictError(f"scene {scene_id!r} has reached its limit of {max_frames} "
                                    "frames (DSMLOC_MAX_FRAMES_PER_SCENE)")
            # created_at from the database's clock, like the jobs': a resumed import compares the two
            # (see service.jobs), and replicas' clocks may disagree
            cols = [c for c in _FRAME_COLUMNS if c != "created_at"]
            frame_id = cur.execute(
                f"INSERT INTO frames ({', '.join(cols)}, created_at) VALUES ({', '.join(['%s'] * len(cols))}, "
                "EXTRACT(EPOCH FROM clock_timestamp())) RETURNING id", tuple(row[c] for c in cols)).fetchone()["id"]
            version = cur.execute("UPDATE scenes SET version = version + 1 WHERE id = %s RETURNING version",
                                  (scene_id,)).fetchone()["version"]
        return int(frame_id), int(version)

    def delete_frame(self, scene_id, frame_id):
        with self._tx() as cur:
            row = cur.execute("DELETE FROM frames WHERE id = %s AND scene_id = %s RETURNING uid",
                              (frame_id, scene_id)).fetchone()
            if row is None:
                return None
            cur.execute("UPDATE scenes SET version = version + 1 WHERE id = %s", (scene_id,))
        return row["uid"]

    def move_frame(self, scene_id, frame_id, uid, new_uid):
        with self._tx() as cur:
            return cur.execute("UPDATE frames SET uid = %s WHERE scene_id = %s AND id = %s AND uid = %s",
                               (new_uid, scene_id, int(frame_id), uid)).rowcount == 1

    def frames(self, scene_id, ids=None):
        with self._tx() as cur:
            if ids is None:
                return cur.execute("SELECT * FROM frames WHERE scene_id = %s ORDER BY id", (scene_id,)).fetchall()
            return cur.execute("SELECT * FROM frames WHERE scene_id = %s AND id = ANY(%s)",
                               (scene_id, [int(i) for i in ids])).fetchall()

    def frame(self, scene_id, frame_id):
        with self._tx() as cur:
            return cur.execute("SELECT * FROM frames WHERE scene_id = %s AND id = %s",
                               (scene_id, int(frame_id))).fetchone()

    def descriptors(self, scene_id):
        with self._tx() as cur:
            cur.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")   # rows and version: one snapshot
            rows = cur.execute("SELECT id, descriptor FROM frames WHERE scene_id = %s ORDER BY id",
                               (scene_id,)).fetchall()
            version = cur.execute("SELECT version FROM scenes WHERE id = %s", (scene_id,)).fetchone()
        return (np.array([r["id"] for r in rows], np.int64), [bytes(r["descriptor"]) for r in rows],
                version["version"] if version else -1)

    def cameras(self, scene_id):
        with self._tx() as cur:
            cur.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
            version = cur.execute("SELECT version FROM scenes WHERE id = %s", (scene_id,)).fetchone()
            if version is None:
                raise NotFoundError(f"unknown scene id {scene_id!r}")
            rows = cur.execute("SELECT id, pose, intrinsics FROM frames WHERE scene_id = %s ORDER BY id",
                               (scene_id,)).fetchall()
        return version["version"], rows

    # -- jobs -------------------------------------------------------------------------------
    def insert_job(self, job, params: dict | None = None, upload: str | None = None):
        with self._tx() as cur:
            job.created_at = float(cur.execute("SELECT EXTRACT(EPOCH FROM clock_timestamp()) AS t").fetchone()["t"])
            cur.execute("INSERT INTO jobs (id, scene_id, status, done, total, frame_ids, errors, created_at, "
                        "updated_at, params, upload) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
                        (job.id, job.scene_id, job.status, job.done, job.total, json.dumps(job.frame_ids),
                         json.dumps(job.errors), job.created_at, job.updated_at, json.dumps(params or {}), upload))

    def update_job(self, job):
        owner = self._owned.get(job.id)
        with self._tx() as cur:
            cur.execute("UPDATE jobs SET status=%s, done=%s, total=%s, frame_ids=%s, errors=%s, updated_at=%s "
                        "WHERE id=%s" + (" AND owner=%s" if owner else ""),
                        (job.status, job.done, job.total, json.dumps(job.frame_ids), json.dumps(job.errors),
                         job.updated_at, job.id, *([owner] if owner else [])))
            if owner and cur.rowcount == 0:
                raise LeaseLost(f"job {job.id} was taken over by another replica")

    def get_job(self, job_id):
        with self._tx() as cur:
            r = cur.execute("SELECT * FROM jobs WHERE id = %s", (str(job_id),)).fetchone()
        return None if r is None else job_row(r)

    def claim_job(self, owner: str, lease_s: float, max_attempts: int = 3):
        """The oldest job to act on, locked for this replica, as ``(what, job, params, upload)``:

        * ``"run"``: a queued job, now running under our lease;
        * ``"resume"``: a running job whose replica died (its lease ran out), now ours to finish;
        * ``"interrupted"``: such a job claimed ``max_attempts`` times already (its archive may be
          what kills replicas), now marked interrupted; or None."""
        now = time.time()
        with self._tx() as cur:
            r = cur.execute("SELECT * FROM jobs WHERE status = 'queued' OR (status = 'running' AND lease_until < %s) "
                            "ORDER BY created_at LIMIT 1 FOR UPDATE SKIP LOCKED", (now,)).fetchone()
            if r is None:
                return None
            job = job_row(r)
            if r["status"] == "running" and r["attempts"] >= max_attempts:
                job.status = "interrupted"
                job.errors.append({"frame": None, "error": f"replica {r['owner']} stopped during the import, "
                                                           f"attempt {r['attempts']} of {max_attempts}; the frames "
                                                           "registered are kept"})
                cur.execute("UPDATE jobs SET status=%s, errors=%s, updated_at=%s, owner=NULL, lease_until=NULL "
                            "WHERE id=%s", (job.status, json.dumps(job.errors), now, job.id))
                return "interrupted", job, {}, r["upload"]
            what = "resume" if r["status"] == "running" else "run"
            if what == "resume":
                log.warning("job %s: replica %s stopped renewing its lease; %s resumes it", job.id, r["owner"], owner)
            cur.execute("UPDATE jobs SET status='running', owner=%s, lease_until=%s, updated_at=%s, "
                        "attempts = attempts + 1 WHERE id=%s", (owner, now + lease_s, now, job.id))
            job.status = "running"
        self._owned[job.id] = owner
        return what, job, json.loads(r["params"]), r["upload"]

    def renew(self, job_id: str, lease_s: float) -> bool:
        """Heartbeat: extend our lease; False when the job is no longer ours."""
        owner = self._owned.get(job_id)
        with self._tx() as cur:
            cur.execute("UPDATE jobs SET lease_until=%s WHERE id=%s AND owner=%s AND status='running'",
                        (time.time() + lease_s, job_id, owner))
            return cur.rowcount == 1

    def release(self, job_id: str) -> None:
        """The job has finished (or failed) here: clear the lease so that nobody reclaims it."""
        owner = self._owned.pop(job_id, None)
        with self._tx() as cur:
            cur.execute("UPDATE jobs SET owner=NULL, lease_until=NULL WHERE id=%s AND owner=%s", (job_id, owner))

    # -- map refinement queue (service.refiner) ------------------------------------------------
    def queue_refinement(self, scene_id, frame_ids, now):
        with self._tx() as cur:   # (frames deleted meanwhile are left out by the SELECT)
            cur.execute("INSERT INTO refinements (frame_id, scene_id, queued_at) SELECT id, scene_id, %s "
                        "FROM frames WHERE id = ANY(%s) AND scene_id = %s ON CONFLICT (frame_id) DO UPDATE SET "
                        "queued_at = excluded.queued_at, owner = NULL, lease_until = NULL",
                        (now, [int(f) for f in frame_ids], scene_id))

    def claim_refinement(self, owner, quiet_before, now, lease_s, scene_id=None):
        free = "(owner IS NULL OR lease_until < %s)"
        only, args = ("WHERE scene_id = %s", (scene_id,)) if scene_id is not None else ("", ())
        with self._tx() as cur:
            # rows, not tables, are what replicas race for: the chosen scene's free rows are locked
            # and those another replica locked first are skipped (it claims them)
            r = cur.execute(f"SELECT scene_id, MAX(queued_at) AS last FROM refinements {only} GROUP BY scene_id "
                            f"HAVING MAX(queued_at) <= %s AND bool_or{free} ORDER BY last LIMIT 1",
                            (*args, quiet_before, now)).fetchone()
            if r is None:
                return None
            ids = [row["frame_id"] for row in cur.execute(
                f"SELECT frame_id FROM refinements WHERE scene_id = %s AND {free} ORDER BY frame_id "
                "FOR UPDATE SKIP LOCKED", (r["scene_id"], now))]
            if not ids:
                return None
            cur.execute("UPDATE refinements SET owner = %s, lease_until = %s WHERE frame_id = ANY(%s)",
                        (owner, now + lease_s, ids))
        return r["scene_id"], ids

    def renew_refinement(self, owner, frame_ids, until):
        with self._tx() as cur:
            cur.execute("UPDATE refinements SET lease_until = %s WHERE owner = %s AND frame_id = ANY(%s)",
                        (until, owner, [int(f) for f in frame_ids]))
            return cur.rowcount

    def finish_refinement(self, owner, frame_ids):
        with self._tx() as cur:
            cur.execute("DELETE FROM refinements WHERE owner = %s AND frame_id = ANY(%s)",
                        (owner, [int(f) for f in frame_ids]))
            return cur.rowcount

    def release_refinement(self, owner, frame_ids):
        with self._tx() as cur:
            cur.execute("UPDATE refinements SET owner = NULL, lease_until = NULL WHERE owner = %s "
                        "AND frame_id = ANY(%s)", (owner, [int(f) for f in frame_ids]))

    def ask_refinement(self, scene_id, frame_ids, now, until):
        with self._tx() as cur:   # rows with a live ask are left alone (no row lock taken)
            cur.execute("UPDATE refinements SET asked_until = %s WHERE scene_id = %s AND frame_id = ANY(%s) "
                        "AND (asked_until IS NULL OR asked_until < %s)",
                        (until, scene_id, [int(f) for f in frame_ids], now))

    def asked_refinement(self, owner, scene_id, now):
        with self._tx() as cur:
            return [r["frame_id"] for r in cur.execute(
                "SELECT frame_id FROM refinements WHERE scene_id = %s AND owner = %s AND asked_until >= %s "
                "ORDER BY asked_until, frame_id", (scene_id, owner, now))]

    def refining_scenes(self):
        with self._tx() as cur:
            return {r["scene_id"] for r in cur.execute("SELECT DISTINCT scene_id FROM refinements")}

    def queued_frames(self, scene_id, frame_ids, now):
        with self._tx() as cur:
            return {r["frame_id"]: r["owner"] for r in cur.execute(
                "SELECT frame_id, CASE WHEN lease_until >= %s THEN owner END AS owner FROM refinements "
                "WHERE scene_id = %s AND frame_id = ANY(%s)", (now, scene_id, [int(f) for f in frame_ids]))}

    def uploads_in_use(self) -> set[str]:
        with self._tx() as cur:
            return {r["upload"] for r in cur.execute(
                "SELECT upload FROM jobs WHERE upload IS NOT NULL AND status IN ('queued', 'running')")}
