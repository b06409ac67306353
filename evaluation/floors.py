"""The CPU floors behind issue 13's targets that stay out of reach, measured on a scene's own frames.

    python -m evaluation.floors ../shared/data/7scenes_redkitchen --store STORE \\
        --rgb-intrinsics 525,525,320,240 --images 20 --frames 80

- *The feature extractors alone*, per query image: each keypoint layer (SIFT, ALIKED) on the keypoint
  thread it runs on in the service, and the backbone; median CPU and wall ms. Registration computes a
  layer and the backbone for every frame, so 20 frames/s on two cores (100 ms of CPU a frame) is out
  of reach once they add up to more.
- *An import's last step*, the two-sided triangulation of ``--frames`` frames, on one thread against
  ``register.IMPORT_WORKERS``, alternating on fresh copies of ``STORE`` (a ``dsmloc bench --store-dir``
  store), and whether the two maps are the same to the bit, as :func:`pipeline.register.retriangulate`
  promises.

The query's own floors (every thread's CPU, the calling thread's) are rows of ``dsmloc bench --profile``.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def extractor_cpu(images: list[np.ndarray], k, backbone) -> dict[str, dict[str, float]]:
    """``{"sift": {"cpu_ms", "wall_ms"}, "aliked": {...}, "backbone": {...}}``, medians over the images. A
    keypoint layer's CPU is its thread's together with OpenCV's or onnxruntime's own pool (the
    process's CPU while it runs alone)."""
    from pipeline import sparse

    def timed(fn) -> dict[str, float]:
        cpu, wall = [], []
        for rgb in images:
            c, w = time.process_time(), time.perf_counter()
            fn(rgb)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
        return {"cpu_ms": 1e3 * float(np.median(cpu)), "wall_ms": 1e3 * float(np.median(wall))}

    layer = lambda kind: lambda rgb: sparse.in_background(sparse.extract, rgb, k, kind).result()
    timed(lambda rgb: backbone(rgb, k))                           # warm-up: sessions, pools, caches
    for kind in sparse.KEYPOINT_KINDS:                            # ... and each layer's (ALIKED's session)
        layer(kind)(images[0])
    return {**{kind: timed(layer(kind)) for kind in sparse.KEYPOINT_KINDS},
            "backbone": timed(lambda rgb: backbone(rgb, k))}


def retriangulation_ab(store_dir: Path, n_frames: int, workers: int, rounds: int = 2) -> dict:
    """Seconds of :func:`pipeline.register.retriangulate` over the store's first ``n_frames`` frames, per
    thread count (``{1: [...], workers: [...]}``, alternating), and whether every round's map equals the
    first one's (``"identical"``) and how many points were triangulated (``"points"``)."""
    from pipeline.register import retriangulate
    from scene_store.store import SceneStore

    seconds: dict[int, list[float]] = {1: [], workers: []}
    maps, points = [], set()
    with tempfile.TemporaryDirectory(prefix="dsmloc-floors-") as tmp:
        for r in range(rounds):
            for n in ((1, workers) if r % 2 == 0 else (workers, 1)):
                copy = Path(tmp) / f"{r}-{n}"
                shutil.copytree(store_dir, copy)
                store = SceneStore(copy)
                scene = next(s.id for s in store.list_scenes() if s.frames)
                ids = [int(i) for i in store.cameras(scene)[0][:n_frames]]
                t = time.perf_counter()
                points.add(retriangulate(store, scene, ids, workers=n))
                seconds[n].append(time.perf_counter() - t)
                maps.append([v.kp_xyz for v in store.load_views(scene, ids, keypoints_only=True)])
                shutil.rmtree(copy)
    identical = all(all(np.array_equal(a, b) for a, b in zip(maps[0], m)) for m in maps[1:])
    return {**seconds, "identical": identical and len(points) == 1, "points": min(points)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.floors", description=__doc__.split("\n\n")[0])
    p.add_argument("data_dir", type=Path)
    p.add_argument("--store", type=Path, required=True, help="a store with the scene registered (bench --store-dir)")
    p.add_argument("--rgb-intrinsics", metavar="FX,FY,CX,CY")
    p.add_argument("--images", type=int, default=20, help="query images for the extractors")
    p.add_argument("--frames", type=int, default=80, help="frames of the store to triangulate again")
    args = p.parse_args(argv)
    from pipeline.frames import decode_image
    from pipeline.models import load_models
    from pipeline.register import IMPORT_WORKERS
    from pipeline.sparse import KEYPOINT_KINDS
    from scene_store.layouts import read_layout

    from .bench import load_split, parse_intrinsics

    layout = read_layout(args.data_dir)
    _, queries = load_split(args.data_dir / "split.json")
    index = {n: i for i, n in enumerate(layout.frames.names)}
    names = queries[::max(1, len(queries) // args.images)][:args.images]
    images = [decode_image(layout.frames[index[n]].image) for n in names]
    k = parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics") or layout.intrinsics
    ext = extractor_cpu(images, k, load_models().backbone)
    for name, row in ext.items():
        print(f"{name}: {row['cpu_ms']:.0f} ms of CPU, {row['wall_ms']:.0f} ms wall (median of {len(images)} images)")
    for kind in KEYPOINT_KINDS:
        both = ext[kind]["cpu_ms"] + ext["backbone"]["cpu_ms"]
        print(f"{kind} and the backbone: {both:.0f} ms of CPU a frame; 20 frames/s on 2 cores allows 100")
    ab = retriangulation_ab(args.store, args.frames, IMPORT_WORKERS)
    for n in (1, IMPORT_WORKERS):
        print(f"re-triangulation of {args.frames} frames on {n} thread(s): "
              + ", ".join(f"{s:.2f}" for s in ab[n]) + " s")
    print(f"same map to the bit: {ab['identical']} ({ab['points']} points triangulated)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
