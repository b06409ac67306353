"""Import jobs: an uploaded archive is unpacked and registered in the background, one job at a time
(registration is CPU-bound; running imports side by side would only slow localization down)."""
from __future__ import annotations

import logging
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

from pipeline.camera import Intrinsics
from pipeline.register import import_layout
from scene_store.layouts import extract_archive, read_layout
from scene_store.store import JobInfo, SceneStore

log = logging.getLogger("dsmloc.jobs")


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

    def submit(self, scene_id: str, archive: Path, work: Path, intrinsics: Intrinsics | None,
               depth_intrinsics: Intrinsics | None, depth_scale: float | None) -> JobInfo:
        """Unpack now (bad archives are the client's 4xx, answered at once), register later."""
        with self.store.writer():   # the upload in tmp/ is work in progress for sibling processes
            return self._submit(scene_id, archive, work, intrinsics, depth_intrinsics, depth_scale)

    def _submit(self, scene_id, archive, work, intrinsics, depth_intrinsics, depth_scale) -> JobInfo:
        try:
            folder = extract_archive(archive, work / "x", self.settings.max_archive_members,
                                     self.settings.max_unpacked_bytes)
            archive.unlink(missing_ok=True)
            layout = read_layout(folder)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
        job = self.store.create_job(scene_id, len(layout.frames) + len(layout.errors))
        held = ExitStack()   # a queued job's upload stays protected from sibling sweeps until it has run
        held.enter_context(self.store.writer())
        self.pool.submit(self._run, held, job, layout, work, intrinsics, depth_intrinsics, depth_scale)
        return job

    def _run(self, held, job, layout, work, intrinsics, depth_intrinsics, depth_scale):
        with held:
            self._import(job, layout, work, intrinsics, depth_intrinsics, depth_scale)

    def _import(self, job, layout, work, intrinsics, depth_intrinsics, depth_scale):
        try:
            import_layout(self.store, self.backbone, job, layout, intrinsics, depth_intrinsics, depth_scale,
                          self.settings.max_image_pixels)
        except Exception as e:  # never lose a job silently
            log.exception("import job %s failed", job.id)
            job.status = "failed"
            job.errors.append({"frame": None, "error": f"internal error: {type(e).__name__}"})
            self.store.update_job(job)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def shutdown(self):
        self.pool.shutdown(wait=False, cancel_futures=True)
