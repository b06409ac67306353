"""Query latency and server memory against scene size, on a scene grown by copying registered frames.

Usage (after a benchmark that kept its store, e.g. ``python -m evaluation.bench ... --store-dir S``)::

    python -m evaluation.scale ../shared/data/7scenes_redkitchen --source S \\
        --rgb-intrinsics 525,525,320,240 --sizes 200,1000,3000,10000 --work /tmp/scale --json scale.json

* **Growing the scene, cheaply.** One scene per size in the ``--work`` store (kept: a rerun measures
  the same scenes again). The source scene's frames are copied, record by record, through
  :meth:`SceneStore.add_frame` (the real files and rows) without running the backbone again. Copy c
  is the source scene moved by ``c * 50 m`` along x (poses and 3D points alike), so copies are
  distinct places, and its retrieval descriptors are blended with a fixed random unit vector
  (``0.7 d + 0.3 r``, re-normalised): the copies stay in the index, the camera table and the
  store as distractors, while the query's own place keeps winning appearance retrieval. Each copy
  goes through the store's own ``add_frame``, index included (an in-place FAISS append; the
  persisted index is rewritten a few times in all), so a 10 000-frame scene is a few minutes' work.
* **Measuring.** Each size is measured alone in a fresh process (``measure`` below), which loads the
  models, opens the store and localizes the same queries (``--queries`` of the split, evenly spaced)
  with each method: p50 / p90 of the query latency and of its stages, the poses' errors against the
  layout's (or ``--poses``) truth, and the process's resident memory, current and peak (``VmRSS`` /
  ``VmHWM`` of ``/proc/self/status``: file-backed, memory-mapped pages count while resident). Then
  one more process localizes every query in every size's scene in turn ("interleaved"), so that the
  sizes share the machine's load: on a shared machine that is the latency trend to read; the
  processes apart are minutes apart and their loads are not the same.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.camera import pose_errors, transform
from scene_store.store import FrameRecord, SceneStore

COPY_OFFSET_M = 50.0      # copy c sits c * 50 m along x: far beyond any room's extent
DESCRIPTOR_BLEND = 0.3    # weight of the copy's random direction in its retrieval descriptors


def _proc_status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise KeyError(key)


def _records(store: SceneStore, scene_id: str) -> list[FrameRecord]:
    """The scene's frames as records (arrays memory-mapped from the store), in id order."""
    frames = store.list_frames(scene_id)
    index = store.index(scene_id)
    out = []
    for info in frames:
        v = store.load_views(scene_id, [info.id])[0]
        out.append(FrameRecord(list(v.feats), list(v.xyz), index.reconstruct(int(info.id)), v.pose, v.intrinsics,
                               info.width, info.height, info.name, v.kp_xyz, v.kp_desc, v.kp_uv, v.kp_lifted))
    return out


def moved_copy(rec: FrameRecord, copy: int, rng_seed: int = 0) -> FrameRecord:
    """Frame ``rec`` of copy number ``copy``: moved ``copy * COPY_OFFSET_M`` along x, its descriptor
    blended with the copy's own fixed random direction; copy 0 is the frame itself."""
    if copy == 0:
        return rec
    shift = np.eye(4)
    shift[0, 3] = copy * COPY_OFFSET_M
    r = np.random.default_rng([rng_seed, copy]).normal(size=rec.descriptor.shape)
    d = (1 - DESCRIPTOR_BLEND) * rec.descriptor + DESCRIPTOR_BLEND * r / np.linalg.norm(r)
    move = lambda a: None if a is None else transform(np.asarray(a, np.float32), shift).astype(np.float32)
    return replace(rec, xyz=[move(x) for x in rec.xyz], pose=shift @ rec.pose,
                   descriptor=(d / np.linalg.norm(d)).astype(np.float32), kp_xyz=move(rec.kp_xyz),
                   name=f"{rec.name}@copy{copy}")


def grow(store: SceneStore, scene_id: str, base: list[FrameRecord], size: int, log=print) -> int:
    """Add moved copies of ``base`` to the scene until it holds ``size`` frames; returns the count."""
    n = len(store.list_frames(scene_id))
    if n >= size:
        return n
    t0 = time.perf_counter()
    while n < size:
        copy, i = divmod(n, len(base))
        store.add_frame(scene_id, moved_copy(base[i], copy))
        n += 1
        if n % 1000 == 0:
            log(f"  {n} frames ({time.perf_counter() - t0:.0f} s)")
    log(f"scene has {n} frames ({time.perf_counter() - t0:.0f} s to copy)")
    return n


def measure(data_dir: Path, store_dir: Path, scene_ids: Sequence[str], methods: Sequence[str], n_queries: int,
            rgb_k, poses: Path | None, index_spec: str = "Flat") -> dict:
    """Localize ``n_queries`` evenly spaced split queries with each method in this process, in every
    scene of ``scene_ids``; with several scenes, query by query in a rotating order, so that every
    scene sees the same machine load. Per scene and method: latency percentiles, stage medians and
    errors; and this process's RSS (current and peak, MiB), meaningful for one scene at a time."""
    from pipeline.frames import decode_image
    from pipeline.localize import localize
    from pipeline.models import load_models
    from scene_store.layouts import read_layout

    from .bench import read_poses, load_split

    layout = read_layout(data_dir)
    _, query_names = load_split(data_dir / "split.json")
    step = max(1, len(query_names) // n_queries)
    names = query_names[::step][:n_queries]
    index = {name: i for i, name in enumerate(layout.frames.names)}
    truth = read_poses(poses, names) if poses else {}
    store = SceneStore(store_dir, index_spec)
    models = load_models()
    rss_loaded = _proc_status_mb("VmRSS")
    k = rgb_k or layout.intrinsics
    images = [(name, decode_image(layout.frames[index[name]].image)) for name in names]
    for sid in scene_ids:
        localize(images[0][1], k, store, sid, models, methods[0])      # warm-up: index, camera table
    acc = {(sid, m): ([], {}, []) for sid in scene_ids for m in methods}
    for m in methods:
        for qi, (name, rgb) in enumerate(images):
            r = qi % len(scene_ids)
            for sid in list(scene_ids[r:]) + list(scene_ids[:r]):
                lat, stages, errs = acc[(sid, m)]
                t = time.perf_counter()
                res = localize(rgb, k, store, sid, models, m)
                lat.append(1e3 * (time.perf_counter() - t))
                for st, ms in res.timings_ms.items():
                    stages.setdefault(st, []).append(ms)
                errs.append(pose_errors(res.pose_c2w if res.localized else None,
                                        truth.get(name, layout.frames[index[name]].pose)))
    out = {"queries": len(names), "rss_after_load_mb": rss_loaded, "scenes": {}}
    for sid in scene_ids:
        row = {"frames": len(store.list_frames(sid)), "methods": {}}
        for m in methods:
            lat, stages, errs = acc[(sid, m)]
            e = np.array(errs, np.float64)
            row["methods"][m] = {
                "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p90_ms": float(np.percentile(lat, 90)),
                "stage_p50_ms": {st: float(np.median(v)) for st, v in stages.items() if st != "total"},
                "median_t_cm": float(100 * np.median(e[:, 0])), "median_r_deg": float(np.median(e[:, 1])),
                "pct_5cm_5deg": float(100 * np.mean((e[:, 0] < 0.05) & (e[:, 1] < 5)))}
        out["scenes"][sid] = row
    out["rss_mb"] = _proc_status_mb("VmRSS")
    out["peak_rss_mb"] = _proc_status_mb("VmHWM")
    return out


def _describe(r: dict) -> str:
    return "; ".join(f"{m} p50 {x['latency_p50_ms']:.0f} ms p90 {x['latency_p90_ms']:.0f} ms (retrieval "
                     f"{x['stage_p50_ms'].get('retrieval', 0):.0f}, co-visible "
                     f"{x['stage_p50_ms'].get('covisible_retrieval', 0):.0f}), median {x['median_t_cm']:.2f} cm, "
                     f"{x['pct_5cm_5deg']:.0f} % within 5 cm/5°" for m, x in r["methods"].items())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m evaluation.scale", description=__doc__.split("\n\n")[0])
    p.add_argument("data_dir", type=Path, help="the source scene's data folder (queries, truth)")
    p.add_argument("--source", type=Path, required=True, help="a store holding the registered source scene")
    p.add_argument("--scene", help="its scene id (default: the store's only scene)")
    p.add_argument("--sizes", default="200,1000,3000,10000", help="scene sizes to measure, frames")
    p.add_argument("--work", type=Path, required=True, help="folder for the grown store (needs ~0.9 MB per frame)")
    p.add_argument("--methods", default="dsm,sparse")
    p.add_argument("--queries", type=int, default=12)
    p.add_argument("--rgb-intrinsics", metavar="FX,FY,CX,CY")
    p.add_argument("--depth-intrinsics", metavar="FX,FY,CX,CY", help="unused; accepted as for the bench")
    p.add_argument("--poses", type=Path, metavar="DIR", help="truth poses, as for the bench")
    p.add_argument("--index-spec", default="Flat", help="FAISS index_factory spec of the grown scenes (as "
                   "DSMLOC_INDEX_SPEC), e.g. HNSW32; scenes are named by it, so specs do not share scenes")
    p.add_argument("--json", type=Path, metavar="OUT.json")
    p.add_argument("--measure-only", metavar="SCENE_ID", help=argparse.SUPPRESS)   # the child process
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from .bench import parse_intrinsics

    rgb_k = parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics")
    methods = [m for m in args.methods.split(",") if m]
    if args.measure_only:
        print(json.dumps(measure(args.data_dir, args.work, args.measure_only.split(","), methods, args.queries, rgb_k,
                                 args.poses, args.index_spec)))
        return 0
    source = SceneStore(args.source)
    scenes = [s for s in source.list_scenes() if s.frames]
    scene_id = args.scene or (scenes[0].id if len(scenes) == 1 else None)
    if scene_id is None:
        print(f"error: {args.source} holds {len(scenes)} scenes with frames; name one with --scene", file=sys.stderr)
        return 2
    base = _records(source, scene_id)
    work = SceneStore(args.work, args.index_spec)
    rows, ids = [], []

    def child(scene_ids: list[str]) -> dict:
        cmd = [sys.executable, "-m", "evaluation.scale", str(args.data_dir), "--source", str(args.source),
               "--work", str(args.work), "--methods", args.methods, "--queries", str(args.queries),
               "--index-spec", args.index_spec, "--measure-only", ",".join(scene_ids)]
        if args.rgb_intrinsics:
            cmd += ["--rgb-intrinsics", args.rgb_intrinsics]
        if args.poses:
            cmd += ["--poses", str(args.poses)]
        return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True,
                                         cwd=Path(__file__).resolve().parents[1]).stdout.splitlines()[-1])

    for size in sorted(int(s) for s in args.sizes.split(",")):
        name = f"scale {size} of {scene_id} ({args.index_spec})"   # one scene per size: a rerun measures it as it is
        grown = (next((s for s in work.list_scenes() if s.name == name), None)
                 or work.create_scene(name, source.keypoints_of(scene_id)))   # its frames' keypoint layer
        n = grow(work, grown.id, base, size)
        row = child([grown.id])                  # alone in a fresh process: its memory
        rows.append(row | {"size": n})
        ids.append(grown.id)
        print(f"{n:6d} frames alone: rss {row['rss_mb']:.0f} MiB (peak {row['peak_rss_mb']:.0f}, after loading "
              f"{row['rss_after_load_mb']:.0f}); {_describe(row['scenes'][grown.id])}", flush=True)
    interleaved = child(ids) if len(ids) > 1 else None   # every size, query by query: the latency trend
    if interleaved:
        for sid, r in interleaved["scenes"].items():
            print(f"{r['frames']:6d} frames interleaved: {_describe(r)}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"source": str(args.source), "scene": scene_id, "index_spec": args.index_spec,
                                         "alone": rows, "interleaved": interleaved}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
