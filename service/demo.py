"""The built-in demo scene: a procedurally generated room (``scenegen``), so a fresh server answers
at once and nothing non-commercial ships. Even frames are registered; odd frames are never stored,
so they serve as honest query photos (``dsmloc demo-image``)."""
from __future__ import annotations

import fcntl
import logging

import numpy as np

from pipeline.camera import Intrinsics
from pipeline.frames import RGBDFrame
from pipeline.register import IMPORT_WORKERS, register_frames, retriangulate
from scene_store.store import SceneStore

DEMO_SEED = 7
DEMO_FRAMES = 48
DEMO_NAME = "demo"
log = logging.getLogger("dsmloc.demo")


def demo_scene():
    from scenegen import generate_scene

    return generate_scene(DEMO_SEED, n_frames=DEMO_FRAMES, kinect_noise=True)


def ensure_demo_scene(store: SceneStore, backbone) -> str | None:
    """Register the demo scene once per data dir (a marker file remembers it, so a user who deletes
    the demo scene does not get it back on the next start)."""
    marker = store.root / "demo-registered"
    if marker.exists():
        return None
    with open(store.root / ".demo.lock", "a+b") as lock:   # several workers starting together: once
        fcntl.flock(lock, fcntl.LOCK_EX)
        if marker.exists():
            return None
        return _register_demo(store, backbone, marker)


def _register_demo(store: SceneStore, backbone, marker) -> str:
    scene = demo_scene()
    k = Intrinsics(*scene.intrinsics)
    info = store.create_scene(DEMO_NAME)
    makers = [lambda f=f, i=i: RGBDFrame(f.rgb, f.depth_m, f.pose, k, f"demo-{2 * i:03d}")
              for i, f in enumerate(scene.frames[::2])]
    ids = []
    for fid, _ in register_frames(store, backbone, info.id, makers):
        if isinstance(fid, Exception):      # a generated frame is always valid: a bug, not bad input
            raise fid
        ids.append(fid)
    retriangulate(store, info.id, ids, workers=IMPORT_WORKERS)   # as an import ends (pipeline.register.retriangulate)
    marker.write_text(info.id)
    log.info("registered demo scene %s (%d frames)", info.id, len(scene.frames[::2]))
    return info.id


def demo_query(index: int = 17) -> tuple[np.ndarray, Intrinsics, np.ndarray]:
    """An unregistered (odd) frame of the demo room: RGB, intrinsics and its true camera-to-world."""
    if index % 2 == 0:
        raise ValueError("even demo frames are registered; pick an odd index for an honest query")
    scene = demo_scene()
    f = scene.frames[index]
    return f.rgb, Intrinsics(*scene.intrinsics), f.pose
