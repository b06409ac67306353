"""Map refinement after frame-by-frame uploads: the two-sided triangulation an import ends with.

Registration triangulates a frame against the frames registered before it; an import then
triangulates all its frames again against neighbours on both sides (``pipeline.register.retriangulate``),
which on the kitchen took `dsm` from 79 to 89 % within (1 cm, 1°) on every 4th query. A client that
uploads frames one by one (``POST /v1/scenes/{id}/frames``) never ends an import, so this process
remembers the frames it registered and, once a scene has had no new frame for ``quiet_s`` seconds,
refines them in a background thread. Queries meanwhile see each frame's old or new points, both
valid; ``GET /v1/scenes/{id}`` says ``refining`` until it is done.

The pending set lives in this process: frames a process registered and did not refine before it
stopped stay as registration left them (precise, a little less so).
"""
from __future__ import annotations

import logging
import threading
import time

from pipeline.errors import DsmlocError
from pipeline.register import retriangulate
from scene_store.backends import StoreUnavailable
from scene_store.store import SceneStore

log = logging.getLogger("dsmloc.refiner")


class MapRefiner:
    def __init__(self, store: SceneStore, quiet_s: float = 2.0, on_done=None):
        self.store = store
        self.quiet_s = quiet_s
        self.on_done = on_done                    # (scene_id, frames, seconds) -> None, for metrics
        self._pending: dict[str, tuple[set[int], float]] = {}
        self._running: str | None = None
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name="map-refiner", daemon=True)
        self._thread.start()

    def touch(self, scene_id: str, frame_id: int) -> None:
        """A frame was registered: refine it (with the scene's others) once the scene is quiet."""
        with self._cv:
            frames, _ = self._pending.get(scene_id, (set(), 0.0))
            frames.add(int(frame_id))
            self._pending[scene_id] = (frames, time.monotonic())
            self._cv.notify_all()

    def refining(self, scene_id: str) -> bool:
        """Whether frames of the scene wait for refinement or are being refined."""
        with self._cv:
            return scene_id in self._pending or self._running == scene_id

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until nothing is pending (tests, shutdown); whether that happened in time."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while self._pending or self._running:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.2))
        return True

    def _next(self) -> tuple[str, set[int]] | None:
        """The scene quiet the longest, taken out of the pending set; None when none is quiet yet."""
        now = time.monotonic()
        ready = [(t, s) for s, (_, t) in self._pending.items() if now - t >= self.quiet_s]
        if not ready:
            return None
        _, scene_id = min(ready)
        frames, _ = self._pending.pop(scene_id)
        self._running = scene_id
        return scene_id, frames

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (job := self._next()) is None:
                    self._cv.wait(self.quiet_s / 2 if self._pending else None)
                if self._stop:
                    return
            scene_id, frames = job
            t0 = time.monotonic()
            try:
                retriangulate(self.store, scene_id, sorted(frames), stop=lambda: self._stop)
                if self.on_done:
                    self.on_done(scene_id, len(frames), time.monotonic() - t0)
                log.info("refined %d frame(s) of scene %s in %.1f s", len(frames), scene_id, time.monotonic() - t0)
            except StoreUnavailable:                # the store is down: try again once it is quiet again
                with self._cv:
                    old, _ = self._pending.get(scene_id, (set(), 0.0))
                    self._pending[scene_id] = (old | frames, time.monotonic())
            except DsmlocError as e:                # the scene or a frame was deleted meanwhile
                log.info("refinement of scene %s skipped: %s", scene_id, e)
            except Exception:                       # never take the thread down with one scene
                log.exception("refinement of scene %s failed", scene_id)
            finally:
                with self._cv:
                    self._running = None
                    self._cv.notify_all()

    def shutdown(self) -> None:
        """Stop after the frame being refined (pending ones stay as registration left them), before
        the store closes."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join()
