"""Import jobs: an uploaded archive is unpacked and registered in the background, one job at a time
per process (registration is CPU-bound; running imports side by side would only slow localization
down).

* Embedded store (:class:`ImportJobs`): a thread of the receiving process runs the job; a restart
  marks it interrupted (the store's sweep).
* Cluster store (:class:`QueuedImportJobs`): the archive goes to the object store and the job to the
  PostgreSQL queue; every replica runs a worker that claims the oldest queued job (``FOR UPDATE SKIP
  LOCKED``), so any replica may run any import, and a job queued on a replica that dies is run by
  another. While it runs, the worker renews a lease (heartbeat every lease/3); a replica killed
  mid-import stops renewing, and once the lease has run out the next worker to look resumes the job
  from the archive kept in the object store, skipping the frames already registered (each frame is
  all-or-nothing, so none is half there, and none is registered twice). A job claimed three times
  is marked ``interrupted`` instead: its archive may be what kills the replicas.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

from pipeline.camera import Intrinsics
from pipeline.register import import_layout
from scene_store.backends import StoreUnavailable
from scene_store.layouts import extract_archive, read_layout
from scene_store.store import JobInfo, SceneStore

log = logging.getLogger("dsmloc.jobs")


def make_jobs(store: SceneStore, backbone, settings):
    return (QueuedImportJobs if store.shared else ImportJobs)(store, backbone, settings)


class ImportJobs:
    def __init__(self, store: SceneStore, backbone, settings):
        self.store = store
        self.backbone = backbone
        self.settings = settings
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="import")

    def tmp_dir(self) -> Path:
        d = self.store.root / "tmp"
        d.mkdir(exist_ok=True)
        return Path(tempfile.mkdtemp(dir=d))

    def _unpack(self, archive: Path, work: Path):
        """Bad archives are the client's 4xx, answered at once."""
        try:
            folder = extract_archive(archive, work / "x", self.settings.max_archive_members,
                                     self.settings.max_unpacked_bytes)
            return read_layout(folder)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise

    def submit(self, scene_id: str, archive: Path, work: Path, intrinsics: Intrinsics | None,
               depth_intrinsics: Intrinsics | None, depth_scale: float | None) -> JobInfo:
        """Unpack now, register later."""
        with self.store.writer():   # the upload in tmp/ is work in progress for sibling processes
            layout = self._unpack(archive, work)
            archive.unlink(missing_ok=True)
            job = self.store.create_job(scene_id, len(layout.frames) + len(layout.errors))
            held = ExitStack()   # a queued job's upload stays protected from sibling sweeps until it has run
            held.enter_context(self.store.writer())
            self.pool.submit(self._run, held, job, layout, work, intrinsics, depth_intrinsics, depth_scale)
            return job

    def _run(self, held, job, layout, work, intrinsics, depth_intrinsics, depth_scale):
        with held:
            self._import(job, layout, work, intrinsics, depth_intrinsics, depth_scale)

    def _import(self, job, layout, work, intrinsics, depth_intrinsics, depth_scale, skip=frozenset()):
        try:
            import_layout(self.store, self.backbone, job, layout, intrinsics, depth_intrinsics, depth_scale,
                          self.settings.max_image_pixels, skip)
        except Exception as e:  # never lose a job silently
            log.exception("import job %s failed", job.id)
            job.status = "failed"
            job.errors.append({"frame": None, "error": f"internal error: {type(e).__name__}"})
            self.store.update_job(job)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def shutdown(self):
        self.pool.shutdown(wait=False, cancel_futures=True)


def _k(d: dict | None) -> Intrinsics | None:
    return None if d is None else Intrinsics(**d)


class QueuedImportJobs(ImportJobs):
    POLL_S = 1.0

    def __init__(self, store: SceneStore, backbone, settings):
        super().__init__(store, backbone, settings)
        self.owner = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.lease_s = float(settings.job_lease_s)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._sweep_local_uploads(settings.orphan_age_s)
        self.worker = threading.Thread(target=self._loop, name="import-worker", daemon=True)
        self.worker.start()

    def submit(self, scene_id, archive, work, intrinsics, depth_intrinsics, depth_scale) -> JobInfo:
        """Check the archive here (4xx at once), then hand it to whichever replica claims the job."""
        try:
            layout = self._unpack(archive, work)
            self.store._require_scene(scene_id)
            now = time.time()
            job = JobInfo(uuid.uuid4().hex[:16], scene_id, "queued", 0, len(layout.frames) + len(layout.errors),
                          [], [], now, now)
            key = self.store.blobs.key("uploads", job.id)
            with open(archive, "rb") as f:
                self.store.blobs.put(key, f.read())          # object first: a queued job's archive exists
            params = {"intrinsics": intrinsics and intrinsics.as_dict(),
                      "depth_intrinsics": depth_intrinsics and depth_intrinsics.as_dict(), "depth_scale": depth_scale}
            self.store.meta.insert_job(job, params, key)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        self._wake.set()
        return job

    def _sweep_local_uploads(self, min_age_s: float) -> None:
        """Upload folders a crash left in ``DATA_DIR/tmp`` (the job itself lives on in the queue); by
        age, since sibling workers on this data dir may be receiving uploads right now."""
        tmp = self.store.root / "tmp"
        for d in tmp.iterdir() if tmp.is_dir() else []:
            try:
                if time.time() - d.stat().st_mtime > min_age_s:
                    shutil.rmtree(d, ignore_errors=True)
            except FileNotFoundError:
                pass

    def _loop(self):
        while not self._stop.is_set():
            try:
                claimed = self.store.meta.claim_job(self.owner, self.lease_s)
            except StoreUnavailable as e:
                log.warning("job queue unavailable: %s", e)
                claimed = None
            except Exception:
                log.exception("job queue poll failed")
                claimed = None
            if claimed is None:
                self._wake.wait(self.POLL_S)
                self._wake.clear()
                continue
            what, job, params, upload = claimed
            if what == "interrupted":
                log.warning("import job %s interrupted: its replica stopped", job.id)
                self._forget_upload(upload)
                continue
            self._run_claimed(job, params, upload, resume=what == "resume")

    def _already_registered(self, job: JobInfo, layout) -> frozenset:
        """For a resumed job: the layout's frames its dead replica registered. Its recorded frame ids,
        and the frames of the scene with a layout frame's name created since the job was, which
        covers a frame committed just before the kill, whose id the job row never got (both times
        are the database's clock)."""
        names = set(layout.frames.names)
        rows = [r for r in self.store.meta.frames(job.scene_id)
                if r["id"] in set(job.frame_ids) or (r["name"] in names and r["created_at"] >= job.created_at)]
        job.frame_ids = sorted({r["id"] for r in rows})
        return frozenset(r["name"] for r in rows)

    def _run_claimed(self, job: JobInfo, params: dict, upload: str, resume: bool = False):
        beat = threading.Event()

        def heartbeat():
            while not beat.wait(self.lease_s / 3):
                try:
                    if not self.store.meta.renew(job.id, self.lease_s):
                        log.warning("import job %s: lease lost", job.id)
                        return
                except StoreUnavailable as e:
                    log.warning("import job %s: lease not renewed: %s", job.id, e)

        hb = threading.Thread(target=heartbeat, name=f"lease-{job.id}", daemon=True)
        hb.start()
        work = self.tmp_dir()
        try:
            data = self.store.blobs.get(upload)
            if data is None:
                raise FileNotFoundError(f"the upload of job {job.id} is gone from the object store")
            (work / "upload").write_bytes(data)
            layout = read_layout(extract_archive(work / "upload", work / "x", self.settings.max_archive_members,
                                                 self.settings.max_unpacked_bytes))
            skip = self._already_registered(job, layout) if resume else frozenset()
            self._import(job, layout, work, _k(params.get("intrinsics")), _k(params.get("depth_intrinsics")),
                         params.get("depth_scale"), skip)
        except Exception as e:
            log.exception("import job %s could not start", job.id)
            job.status = "failed"
            job.errors.append({"frame": None, "error": f"{type(e).__name__}: {e}"})
            try:
                self.store.update_job(job)
            except Exception:
                log.exception("import job %s: could not record the failure", job.id)
        finally:
            beat.set()
            shutil.rmtree(work, ignore_errors=True)
            try:
                self.store.meta.release(job.id)
            except Exception:
                log.exception("import job %s: lease not released (it will expire)", job.id)
            self._forget_upload(upload)

    def _import(self, job, layout, work, intrinsics, depth_intrinsics, depth_scale, skip=frozenset()):
        from scene_store.postgres import LeaseLost

        try:
            super()._import(job, layout, work, intrinsics, depth_intrinsics, depth_scale, skip)
        except LeaseLost:
            log.warning("import job %s was taken over by another replica; stopping", job.id)

    def _forget_upload(self, key: str | None):
        if key:
            try:
                self.store.blobs.delete(key)
            except StoreUnavailable:
                pass   # the sweep removes uploads of finished jobs

    def shutdown(self):
        self._stop.set()
        self._wake.set()
        super().shutdown()
