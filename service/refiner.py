"""Map refinement after frame-by-frame uploads: the two-sided triangulation an import ends with.

A frame uploaded alone is triangulated against the frames registered before it; an import
triangulates all its frames, once they are stored, against neighbours on both sides
(``pipeline.register.retriangulate``), which on the kitchen took `dsm` from 79 to 89 % within (1 cm, 1°)
on every 4th query over the frames before alone. A client that
uploads frames one by one (``POST /v1/scenes/{id}/frames``) never ends an import, so each uploaded
frame is queued in the store's metadata, and once a scene has had no new frame for ``quiet_s``
seconds a background thread refines its queued frames. Queries meanwhile see each frame's old or
new points, both valid; ``GET /v1/scenes/{id}`` says ``refining`` until the queue has none of it.

A query does not wait for the quiet: it is taken to say that the uploads are done, and the frames
it retrieved are refined first, and waited for where a process is refining them or this one is
about to (:meth:`MapRefiner.settle`). A client that starts localizing the moment its last upload ends
(``../shared/tools/api_client.py`` does) would otherwise run its first queries on the map as
registration left it for the 2 s quiet and the 8-10 s the kitchen's 200 frames take
(``dsmloc_map_refine_seconds``, docs/results/http-settled.txt), and those queries were the ones that
lost precision over HTTP (docs/history/accuracy.md). Uploads may go on
after a query all the same (a robot mapping while others localize): each new frame queues the frames
it neighbours again, even one being refined at that moment, so every frame is refined against all the
frames around it in the end, however uploads and queries interleave (a frame re-queued while one
process refined it, and refined by another meanwhile, is queued once more when the first one's
older result lands). The asks are the store's: in a cluster the replica that holds a scene's frames
refines first those a query on any replica asked for, and that query waits for them as for its own
process's, so an answer does not depend on which replica took the uploads and which the query.

The queue is the store's (SQLite on one host, PostgreSQL in the cluster), not the process's: every
worker and replica reports the same ``refining``, whichever took the uploads; each claims a scene's
frames under a lease it renews while it works, so two never refine the same frames; and frames whose
process stopped first are refined by the next one to look (at once when it stopped cleanly and gave
them back, once the lease has run out when it died).
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from contextlib import nullcontext

import numpy as np

from pipeline import triangulate
from pipeline.errors import DsmlocError
from pipeline.register import retriangulate
from scene_store.backends import StoreUnavailable
from scene_store.store import SceneStore

log = logging.getLogger("dsmloc.refiner")

LEASE_S = 60.0      # a process that stops renewing for this long is taken for dead
POLL_S = 0.02       # a waiting query looks at the store this often (a frame takes 40-50 ms to refine)
ASK_S = 1.0         # a query's frames go first for its wait, and for this long at least (a wait of 0)


class MapRefiner:
    def __init__(self, store: SceneStore, quiet_s: float = 2.0, on_done=None):
        self.store = store
        self.quiet_s = quiet_s
        self.on_done = on_done                    # (scene_id, frames, seconds) -> None, for metrics
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._cv = threading.Condition()
        self._asked: set[str] = set()            # scenes queries asked for since the loop last looked
        self._poked = False                      # asked since the loop last claimed
        self._stop = False
        self._busy = False                       # refining a batch (this process's loop)
        self._thread = threading.Thread(target=self._loop, name="map-refiner", daemon=True)
        self._thread.start()

    def touch(self, scene_id: str, frame_id: int) -> None:
        """A frame was registered: refine it, and the frames it neighbours (they have a new view),
        with the scene's others once the scene is quiet."""
        ids, poses, _ = self.store.cameras(scene_id)
        at = np.flatnonzero(np.asarray(ids) == frame_id)
        near = triangulate.neighbours(poses[at[0]], ids, poses) if len(at) else []
        self.store.queue_refinement(scene_id, [frame_id, *near])
        with self._cv:
            self._cv.notify_all()

    def asked(self, scene_id: str, frame_ids, for_s: float) -> None:
        """A query is about to run on these queued frames of the scene: the scene's queue is claimed
        now, quiet or not, and for the next ``for_s`` (ASK_S at least) these frames are refined first,
        by whichever process holds them (the ask is the store's, :meth:`SceneStore.ask_refinement`)."""
        self.store.ask_refinement(scene_id, [int(f) for f in frame_ids], max(for_s, ASK_S))
        with self._cv:
            self._asked.add(scene_id)
            self._poked = True
            self._cv.notify_all()

    def refining(self) -> set[str]:
        """The scenes with frames queued or being refined, by any process."""
        return self.store.refining_scenes()

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until no scene has frames queued (tests, shutdown); whether that happened in time."""
        end = time.monotonic() + timeout_s
        while self.refining():
            if time.monotonic() > end:
                return False
            time.sleep(0.1)
        return True

    def _loop(self) -> None:
        while not self._stop:
            with self._cv:
                self._poked = False
            try:
                job = self.store.claim_refinement(self.owner, self.quiet_s, LEASE_S) or self._claim_asked()
            except StoreUnavailable:
                job = None
            if job is None:
                with self._cv:
                    if not self._stop and not self._poked:
                        self._cv.wait(max(self.quiet_s / 2, 0.05))
                continue
            self._busy = True
            try:
                self._refine(*job)
            finally:
                self._busy = False

    def _claim_asked(self) -> tuple[str, list[int]] | None:
        """The queued frames of a scene queries have asked for, however lately they were uploaded.
        A scene with none queued (or all held by another process) is forgotten until asked again."""
        with self._cv:
            scenes = list(self._asked)
        for scene_id in scenes:
            job = self.store.claim_refinement(self.owner, self.quiet_s, LEASE_S, scene_id=scene_id)
            if job is not None:
                return job
            with self._cv:
                self._asked.discard(scene_id)
        return None

    def _order(self, scene_id: str, frames: list[int]):
        """The claimed frames one at a time, those queries in any process have asked for first, in the
        order asked. The store is read before each frame (microseconds on SQLite, a round trip to
        PostgreSQL, against 40-50 ms to refine a frame), so an ask made meanwhile counts at once. An
        ask this process took meanwhile is then spent: were it kept for a claim after the batch, a
        robot mapping while others localize would have the scene claimed again batch after batch (611-730
        frames refined during the kitchen's 200 uploads instead of 310-340, and the queries' p50 195 ->
        231 ms; docs/results/http-two-workers.txt, section 2), where the quiet or a later ask claims it."""
        pending = dict.fromkeys(frames)
        while pending:
            with self._cv:            # an ask meanwhile is this batch's to order, not a claim after it
                self._asked.discard(scene_id)
            try:
                wanted = [f for f in self.store.asked_refinement(self.owner, scene_id) if f in pending]
            except StoreUnavailable:
                wanted = []
            fid = wanted[0] if wanted else next(iter(pending))
            del pending[fid]
            yield fid

    def _refined(self, scene_id: str, frame_id: int) -> None:
        """A frame is refined (its new points stored where they changed): off the queue at once, not
        with the rest of its batch, so that a query waiting on it (:meth:`settle`), in any process,
        goes on. If it was queued again while this process worked on it (a neighbour was uploaded),
        another process may have refined it with that neighbour and finished before this older
        result landed: queue it again, so that the last word has every neighbour."""
        if not self.store.finish_refinement(self.owner, [frame_id]):
            self.store.queue_refinement(scene_id, [frame_id])
        with self._cv:
            self._cv.notify_all()

    def settle(self, scene_id: str, frame_ids, timeout_s: float, aside=nullcontext) -> bool:
        """Wait, up to ``timeout_s``, while some of these frames of the scene wait for a refinement
        that will get to them first: held by a process refining the scene (this one or another
        replica: asked for here, :meth:`asked`, they go first wherever they are), or free while this
        process's loop is idle, so that it claims them now; whether it waited. A free frame queued
        behind the batch this loop is working through is not waited for: a robot mapping while
        others localize re-queues frames faster than they are refined, and waiting out the cap for
        them took 14 of 75 queries to 1 s each (docs/results/http-settled.txt). Why wait at all: a
        client that localizes right after its last upload (``api_client.py``) ran its first queries
        on frames triangulated against the frames before them alone, and over HTTP the kitchen's
        shares differed from the bench's by 0.5-1.9 points, where a settled map answers every query
        as the bench does. A frame takes 40-50 ms to refine while queries run (the kitchen's 200 in 8-10 s).
        ``aside``: entered for the wait itself (the route's :meth:`service.limits.Gate.aside`)."""
        pending = self.store.queued_frames(scene_id, list(frame_ids))
        if not pending:
            return False
        self.asked(scene_id, sorted(pending), timeout_s)  # refined first, waited for or not (timeout 0)
        end = time.monotonic() + timeout_s

        def waiting() -> bool:
            worth = [f for f, owner in pending.items() if owner is not None or not self._busy]
            return bool(worth) and not self._stop and time.monotonic() < end

        if not waiting():
            return False
        with aside():
            while waiting():
                with self._cv:             # woken by each frame done here; another replica's, polled
                    self._cv.wait(max(0.0, min(end - time.monotonic(), POLL_S)))
                pending = self.store.queued_frames(scene_id, sorted(pending))
        return True

    def _refine(self, scene_id: str, frames: list[int]) -> None:
        t0 = renewed = time.monotonic()
        lost = False

        def stop() -> bool:                       # between two frames: shutting down, or the lease lost
            nonlocal renewed, lost
            if not self._stop and time.monotonic() - renewed > LEASE_S / 3:
                renewed = time.monotonic()
                lost = not self.store.renew_refinement(self.owner, frames, LEASE_S)
            return self._stop or lost

        try:
            retriangulate(self.store, scene_id, self._order(scene_id, frames), stop=stop,
                          done=lambda fid: self._refined(scene_id, fid))
            if lost:                              # deleted meanwhile, or taken over: not ours to count
                log.info("refinement of scene %s given up: its frames are no longer queued here", scene_id)
                return
            if self._stop:
                self.store.release_refinement(self.owner, frames)   # for the next process, at once
                return
            self.store.finish_refinement(self.owner, frames)
            if self.on_done:
                self.on_done(scene_id, len(frames), time.monotonic() - t0)
            log.info("refined %d frame(s) of scene %s in %.1f s", len(frames), scene_id, time.monotonic() - t0)
        except StoreUnavailable:                  # the store is down: the lease runs out, and they are
            log.warning("refinement of scene %s postponed: store unavailable", scene_id)   # claimed again
        except DsmlocError as e:                  # the scene deleted meanwhile, or a frame damaged
            log.info("refinement of scene %s skipped: %s", scene_id, e)
            self._finish_quietly(frames)
        except Exception:                         # never take the thread down with one scene
            log.exception("refinement of scene %s failed", scene_id)
            self._finish_quietly(frames)

    def _finish_quietly(self, frames: list[int]) -> None:
        try:
            self.store.finish_refinement(self.owner, frames)
        except StoreUnavailable:
            pass

    def shutdown(self) -> None:
        """Stop after the frame being refined (the rest are given back to the queue), before the
        store closes."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join()
