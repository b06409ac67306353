"""The localization benchmark: register a scene's map frames, localize its queries, score every method.

Usage (the kitchen-revisit protocol of ``shared/data/README.md``)::

    python -m evaluation.bench ../shared/data/7scenes_redkitchen \\
        --rgb-intrinsics 525,525,320,240 --depth-intrinsics 585,585,320,240 \\
        --methods top1,dsm --json bench-out/kitchen.json

* The folder is read with :func:`scene_store.layouts.read_layout` (7-Scenes or TUM layout) and split by
  ``split.json`` (``map`` and ``query`` lists of frame names, e.g. ``"frame-000012"``).
* Map frames go through the service's own registration path (``make_frame`` -> ``frame_record`` ->
  ``SceneStore.add_frame``) into a fresh scene, in a temporary store unless ``--store-dir`` is given;
  each frame is timed end to end (decode + validate, backbone + coordinates, fsynced write + index).
* Each query is localized from its colour image and the RGB intrinsics only, once per method, in the
  same run; its depth and pose are used only for scoring. Latency = wall time of the ``localize`` call.
* Intrinsics: ``--rgb-intrinsics`` are the image camera's; ``--depth-intrinsics`` (if given) mean the
  depth is not registered and is reprojected (7-Scenes: RGB 525, depth 585; ``camera-intrinsics.txt``
  there is the *depth* camera's). Without ``--rgb-intrinsics`` the folder's intrinsics file is taken as
  the image camera's, with registered depth (ICL-NUIM, TUM).
* ``--poses DIR``: every frame's pose, map and query alike, is read from ``DIR/<name>.pose.txt``
  (4x4 camera-to-world) instead of the layout's own: kitchen-revisit-sfm registers the map with, and
  scores the queries against, the SfM pseudo ground truth in ``7scenes_redkitchen/sfm_poses``.
* Deterministic: nothing here draws random numbers; PnP-RANSAC runs with its fixed seed (0) and FAISS
  is exact (Flat). Latencies of course vary with the machine's load.
* ``--plots DIR`` (needs matplotlib) writes ``coordinate_cdf.png`` (share of query cells within each
  scene-coordinate error, one curve per method) and ``coordinate_map.png`` (one query's predicted finest
  coordinate maps beside the truth; ``--plot-query NAME``, default the median query of the first dense
  method); see :mod:`evaluation.plots`.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from pipeline.camera import Intrinsics, pose_errors, quaternion_wxyz
from pipeline.errors import DsmlocError, InputError
from pipeline.frames import decode_image, make_frame
from pipeline.localize import MAP_STAGES, localize, localize_video
from pipeline.methods import METHODS, method_config, parse_method
from pipeline.sequences import Sequences
from pipeline.models import Models, load_models
from pipeline.register import IMPORT_WORKERS, register_frames, retriangulate
from pipeline.scene_coords import coordinate_pyramid
from pipeline.sparse import DEFAULT_KEYPOINTS, KEYPOINT_KINDS
from scene_store.layouts import read_layout
from scene_store.store import SceneStore

from .degrade import motion_blur
from .metrics import (CONFIDENT_KEY, CONFIDENT_SHARE_KEY, COORD_THRESHOLDS_M, REACHABLE_KEY, coord_key,
                      coordinate_accuracy, format_table, share_within, summarize)
from .profile import format_profile, peak_rss_mb
from .reachable import reachable_errors

DEFAULT_METHODS = ("top1", "dsm")


def parse_intrinsics(text: str | None, field: str, distortion: str | None = None,
                     distortion_field: str = "--distortion") -> Intrinsics | None:
    """``"fx,fy,cx,cy"`` (pixels) and optional ``"k1,k2,p1,p2[,k3[,k4,k5,k6]]"`` -> :class:`Intrinsics`;
    None stays None."""
    if text is None:
        if distortion is not None:
            raise InputError(distortion_field, f"needs {field} (the coefficients belong to that camera)")
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(field, f"expected fx,fy,cx,cy (four numbers in pixels), got {text!r}") from None
    if len(values) != 4:
        raise InputError(field, f"expected fx,fy,cx,cy (four numbers in pixels), got {text!r}")
    k = Intrinsics.parse(values, field)
    if distortion is None:
        return k
    try:
        coeffs = [float(x) for x in distortion.split(",")]
    except ValueError:
        raise InputError(distortion_field, f"expected comma-separated numbers k1,k2,p1,p2[,k3...], got "
                                           f"{distortion!r}") from None
    return Intrinsics.parse({**k.as_dict(), "distortion": coeffs}, distortion_field)


def load_split(path: Path) -> tuple[list[str], list[str]]:
    """``split.json`` -> (map frame names, query frame names)."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or not all(isinstance(data.get(k), list) for k in ("map", "query")):
        raise ValueError(f"{path}: expected an object with 'map' and 'query' lists of frame names")
    return [str(n) for n in data["map"]], [str(n) for n in data["query"]]


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _finite_or_none(x):
    """JSON has no infinity: non-finite floats are written as null (the failure count says why)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, np.generic):
        return _finite_or_none(x.item())
    return x


def check_methods(methods: Sequence[str]) -> None:
    """A ``ValueError`` naming every method that is not a name of :data:`pipeline.methods.METHODS`
    (with optional ``+key=value`` overrides and an ``@video`` / ``@video-both`` suffix)."""
    unknown = [m for m in methods if m.split("@")[0].split("+")[0] not in METHODS
               or m.partition("@")[2] not in ("", "video", "video-both")]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")


def run_benchmark(data_dir: Path | str, methods: Sequence[str] = DEFAULT_METHODS, *,
                  rgb_intrinsics: Intrinsics | None = None, depth_intrinsics: Intrinsics | None = None,
                  depth_scale: float | None = None, split: Path | str | None = None,
                  poses: Path | str | None = None,
                  limit_queries: int | None = None, every: int = 1, store_dir: Path | str | None = None,
                  models: Models | None = None, threads: int = 2, keep_maps: bool | str = False,
                  log: Callable[[str], None] | None = None, map_points: str = "triangulated",
                  keypoints: str = DEFAULT_KEYPOINTS, query_blur: float = 0.0) -> dict:
    """Register ``data_dir``'s map frames, localize its queries with every method, return all numbers.

    ``methods``: names from :data:`pipeline.methods.METHODS`; one the installation cannot run (``dsm``
    without trained heads) is reported under ``summary[m]["skipped"]``, an unknown name is a
    ``ValueError`` (raised before any work). ``rgb_intrinsics`` / ``depth_intrinsics``: see the module
    docstring. ``depth_scale``: depth units per metre (default: the layout's, 1000 for 7-Scenes).
    ``split``: default ``data_dir/split.json``. ``poses``: a folder of ``<name>.pose.txt`` that replaces
    the layout's poses for every frame used (a ``ValueError`` names the first one missing or malformed).
    Queries are subsampled with stride ``every``, then cut to
    the first ``limit_queries``. ``models``: preloaded models (else ``load_models(threads=threads)``).
    ``log``: progress lines (e.g. ``print``), or None for silence. ``keypoints``: the scene's keypoint
    layer (:data:`pipeline.sparse.KEYPOINT_KINDS`), its map frames' and its queries'. ``keep_maps``:
    also keep the predicted finest coordinate maps and the true ones (for :mod:`evaluation.plots`):
    True = of every query, a query name = of that query only (a ``ValueError`` if it is not among the
    queries used). ``query_blur``: each query image blurred along a line that many pixels long, in a
    direction of its own (:func:`evaluation.degrade.motion_blur`); the map's frames are left sharp.

    Returns ``{"config", "registration", "summary": {method: summarize(...) | {"skipped": why}},
    "queries": [per-query dicts], "_arrays": {...}}``; translation in metres inside ``queries`` (``t_m``),
    cm in summaries. ``_arrays`` holds numpy arrays for plots, never written to JSON (:func:`json_ready`):
    ``coord_errors`` ``{method: [per-query 1-D array of per-cell errors, metres, inf = miss]}`` (aligned
    with ``queries``), and with ``keep_maps`` ``coord_maps`` ``{method: {query: (60, 80, 3) world
    metres}}`` (dense methods, localize calls that returned) and ``true_coords`` ``{query: (60, 80, 3)}``.
    """
    say = log or (lambda _msg: None)
    data_dir = Path(data_dir)
    check_methods(methods)
    if every < 1:
        raise ValueError("every must be >= 1")
    if not (math.isfinite(query_blur) and query_blur >= 0):
        raise ValueError(f"query_blur must be a length in pixels >= 0, not {query_blur}")
    layout = read_layout(data_dir)
    image_k = rgb_intrinsics or layout.intrinsics
    if image_k is None:
        raise ValueError(f"{data_dir}: no intrinsics file; give --rgb-intrinsics fx,fy,cx,cy")
    scale = depth_scale if depth_scale is not None else (layout.depth_scale or 1000.0)
    split_path = Path(split) if split is not None else data_dir / "split.json"
    map_names, query_names = load_split(split_path)
    query_names = query_names[::every][:limit_queries]
    if isinstance(keep_maps, str) and keep_maps not in query_names:
        raise ValueError(f"query {keep_maps!r} is not among the {len(query_names)} queries used "
                         f"(after --every / --limit-queries); first ones: {', '.join(query_names[:3])}")
    index = {name: i for i, name in enumerate(layout.frames.names)}
    missing = [n for n in map_names + query_names if n not in index]
    if missing:
        raise ValueError(f"{len(missing)} split frame(s) not usable in {data_dir} (first: {missing[0]}); "
                         f"layout errors: {dict(layout.errors).get(missing[0], 'not found')}")

    truth = read_poses(Path(poses), map_names + query_names) if poses is not None else {}
    models = models or load_models(threads=threads)
    runnable, summary = [], {}
    for m in methods:
        try:
            method_config(m.split("@")[0], models)
            runnable.append(m)
        except DsmlocError as e:
            summary[m] = {"skipped": str(e)}
            say(f"skipping {m}: {e}")

    with tempfile.TemporaryDirectory(prefix="dsmloc-bench-") as tmp:
        store = SceneStore(Path(store_dir) if store_dir is not None else Path(tmp))
        scene = store.create_scene(f"bench {data_dir.name}", keypoints)
        registration = _register(store, scene.id, layout, map_names, index, image_k, depth_intrinsics, scale,
                                 models, say, truth, map_points)
        per_query = []
        acc = {m: {"errors": [], "lat": [], "coord": [], "reach": [], "confident": [], "before": [], "maps": {}} for m in runnable}
        true_maps = {}
        # "<method>@video": the queries in frame order as one sequence, with temporal fusion
        sequences = {m: Sequences(idle_s=1e9) for m in runnable if "@" in m}
        for qi, name in enumerate(query_names):
            lf = layout.frames[index[name]]
            true_pose = np.asarray(truth.get(name, lf.pose), np.float64)  # the pose file as written is the truth
            query = make_frame(lf.image, lf.depth, true_pose, image_k, depth_intrinsics, scale, name=name)
            true_xyz = coordinate_pyramid(query.depth_m, query.intrinsics, query.pose)[-1]
            rgb = decode_image(lf.image)  # RGB only: the localizer never sees the query's depth or pose
            rgb = motion_blur(rgb, query_blur, name)
            keep = keep_maps is True or keep_maps == name
            if keep:
                true_maps[name] = true_xyz
            row = {"name": name, "methods": {}}
            for m in runnable:
                row["methods"][m] = _localize_one(rgb, image_k, store, scene.id, models, m, true_pose,
                                                    true_xyz, acc[m], sequences.get(m),
                                                    keep_name=name if keep else None)
            per_query.append(row)
            say(f"[{qi + 1}/{len(query_names)}] {name}  " + "  ".join(
                f"{m}: " + (f"{100 * r['t_m']:.1f}cm {r['r_deg']:.2f}° {r['latency_ms']:.0f}ms"
                            if r["localized"] else f"failed ({r['reason']})")
                for m, r in row["methods"].items()))
    for m in runnable:
        dense = parse_method(m.split("@")[0]).matcher == "dense"   # sparse makes no coordinate map: "—"
        summary[m] = summarize(acc[m]["errors"], acc[m]["lat"], acc[m]["coord"] if dense else None,
                               acc[m]["reach"] if dense else None, acc[m]["confident"] if dense else None,
                               acc[m]["before"] if dense else None)
    summary = {m: summary[m] for m in methods}  # the order asked for
    config = {"data_dir": str(data_dir), "split": str(split_path), "methods": list(methods),
              "keypoints": keypoints, "map_points": map_points,
              "rgb_intrinsics": image_k.as_dict(),
              "depth_intrinsics": depth_intrinsics.as_dict() if depth_intrinsics else None,
              "depth_scale": scale, "poses": str(poses) if poses is not None else None, "every": every,
              "limit_queries": limit_queries, "query_blur": query_blur, "n_map": len(map_names),
              "n_queries": len(query_names), "threads": threads, "models_manifest": models.manifest,
              "git_commit": _git_commit()}
    arrays = {"coord_errors": {m: acc[m]["coord"] for m in runnable}}
    if keep_maps:
        arrays["coord_maps"] = {m: acc[m]["maps"] for m in runnable}
        arrays["true_coords"] = true_maps
    return {"config": config, "registration": registration, "summary": summary, "queries": per_query,
            "peak_rss_mb": peak_rss_mb(), "_arrays": arrays}


def json_ready(result: dict) -> dict:
    """``result`` without its in-memory-only entries (keys starting with ``_``), non-finite floats as
    None: what ``--json`` writes."""
    return _finite_or_none({k: v for k, v in result.items() if not k.startswith("_")})


def read_poses(folder: Path, names: list[str]) -> dict[str, np.ndarray]:
    """``folder/<name>.pose.txt`` (4x4 camera-to-world) for every name."""
    out = {}
    for name in names:
        path = folder / f"{name}.pose.txt"
        try:
            pose = np.loadtxt(path, dtype=np.float64)
        except (OSError, ValueError) as e:
            raise ValueError(f"--poses {folder}: cannot read {path.name}: {e}") from None
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"--poses {folder}: {path.name} is not a finite 4x4 matrix")
        out[name] = pose
    return out


def _register(store: SceneStore, scene_id: str, layout, names: list[str], index: dict, image_k: Intrinsics,
              depth_k: Intrinsics | None, scale: float, models: Models, say, poses: dict | None = None,
              map_points: str = "triangulated") -> dict:
    """The service's import path (``register_frames``: the next frame read and its features computed
    while this one is stored, then the pass that triangulates every frame against both sides;
    ``map_points`` as the ``--map-points`` option), timed per step and end to end; ``poses`` replaces
    the layout's poses by name. Reading the files is outside the timing, as an import's archive is
    on disk before it starts."""
    raw = [layout.frames[index[name]] for name in names]
    makers = [lambda lf=lf, name=name: make_frame(lf.image, lf.depth, (poses or {}).get(name, lf.pose), image_k,
                                                  depth_k, scale, name=name) for lf, name in zip(raw, names)]
    steps, ids = [], []
    t0, cpu0 = time.perf_counter(), time.process_time()
    one_sided = map_points == "both-passes"      # each frame also against the ones before it, as it is stored
    for i, (fid, ms) in enumerate(register_frames(store, models.register_backbone, scene_id, makers, one_sided)):
        if isinstance(fid, Exception):
            raise fid
        ids.append(fid)
        steps.append(ms)
        if (i + 1) % 25 == 0 or i + 1 == len(names):
            say(f"registered {i + 1}/{len(names)} map frames ({(i + 1) / (time.perf_counter() - t0):.2f} frames/s)")
    t_frames, cpu_frames = time.perf_counter() - t0, time.process_time() - cpu0
    if map_points != "depth":   # as an import ends: every frame against its neighbours on both sides
        retriangulate(store, scene_id, ids, workers=IMPORT_WORKERS)
    t_again = time.perf_counter() - t0 - t_frames
    total, cpu = t_frames + t_again, time.process_time() - cpu0   # all threads' CPU: how busy the cores were
    mean = lambda key: float(np.mean([s[key] for s in steps]))
    return {"frames": len(names), "total_s": total, "frames_per_s": len(names) / total if total else None,
            "retriangulate_s": t_again, "cpu_s": cpu, "frames_cpu_s": cpu_frames, "frames_s": t_frames,
            "frame_ids": ids,     # in map order: what `retrieved` names
            "mean_ms": {"make_frame": mean("make_frame"), "frame_record": mean("features"),
                        "triangulate": mean("triangulate"), "add_frame": mean("store"),
                        "total": 1e3 * t_frames / len(names)}
            if names else {}}


CONFIDENT = METHODS["dsm"].min_confidence
"""The confidence from which a cell counts as confident: the cells `dsm`'s PnP uses."""


def _localize_one(rgb, image_k, store, scene_id, models, method, true_pose, true_xyz, acc,
                  sequences: Sequences | None = None, keep_name: str | None = None) -> dict:
    """Localize one query with ``method``, score it, append to ``acc`` (and its predicted coordinate map
    to ``acc["maps"][keep_name]`` when ``keep_name`` is given); returns the per-query record."""
    spec, _, mode = method.partition("@")
    conf = method_config(spec, models)
    t0 = time.perf_counter()
    try:
        if sequences is not None:
            res = localize_video(rgb, image_k, store, scene_id, models, sequences, "bench", None,
                                 spec.split("+")[0], conf, policy="both" if mode == "video-both" else "fallback")
        else:
            res = localize(rgb, image_k, store, scene_id, models, method=spec.split("+")[0], conf=conf)
        error = None
    except DsmlocError as e:  # a user-facing refusal (e.g. damaged scene): a failed query, not a crash
        res, error = None, f"{type(e).__name__}: {e}"
    # the pose's latency, what a request without return_coordinates waits: the coordinate map (scored
    # below) is finished after the pose is known, in the MAP_STAGES
    after = sum(res.timings_ms.get(s, 0.0) for s in MAP_STAGES) if res is not None else 0.0
    latency = time.perf_counter() - t0 - 1e-3 * after
    pose = res.pose_c2w if res is not None and res.localized else None
    t_m, r_deg = pose_errors(pose, true_pose)
    known = np.isfinite(true_xyz).all(axis=-1)
    if res is not None and res.dense is not None:
        cerr = coordinate_accuracy(res.dense.coords_world, true_xyz)
        before = (cerr if res.dense.network_coords is None
                  else coordinate_accuracy(res.dense.network_coords, true_xyz))
        if keep_name is not None:
            acc["maps"][keep_name] = res.dense.coords_world
        reach = reachable_errors(true_xyz, store.load_views(scene_id, [fid for fid, _ in res.retrieved]))
        confident = cerr[res.dense.confidence[known] >= CONFIDENT]
    else:  # nothing predicted: every cell with known truth is a miss
        cerr = reach = before = np.full(int(known.sum()), math.inf)
        confident = np.zeros(0)
    acc["errors"].append((t_m, r_deg))
    acc["lat"].append(latency)
    acc["coord"].append(cerr)
    acc["reach"].append(reach)
    acc["confident"].append(confident)
    acc["before"].append(before)
    rec = {"localized": pose is not None, "t_m": t_m, "r_deg": r_deg, "latency_ms": 1e3 * latency,
           "cpu_ms": res.extra.get("pose_cpu_ms") if res is not None else None,   # all threads, to the pose
           "thread_cpu_ms": res.extra.get("pose_thread_cpu_ms") if res is not None else None,   # the caller's
           "reason": error or (res.reason if res is not None else ""),
           "inliers": res.inliers if res is not None else 0,
           "retrieved": [int(fid) for fid, _ in res.retrieved] if res is not None else [],
           "timings_ms": res.timings_ms if res is not None else {}, "n_coord_cells": int(cerr.size),
           "position": pose[:3, 3].tolist() if pose is not None else None,       # estimated camera centre, m
           # ... and orientation, so that a result can be scored again without running it again
           "rotation_wxyz": quaternion_wxyz(pose[:3, :3]) if pose is not None else None,
           "true_position": np.asarray(true_pose)[:3, 3].tolist(),
           "temporal": res.extra.get("temporal") if res is not None else None,
           "retrieval": res.extra.get("retrieval", "appearance") if res is not None else None,
           "whole_image_check": res.extra.get("whole_image_check") if res is not None else None,
           # the median reprojection error at the map's pose that set the refinement's threshold (of the
           # map's RANSAC inliers, or of the keypoints where they stand alone)
           "refine_noise_px": res.extra.get("refine_noise_px") if res is not None else None,
           "refine_matches": res.extra.get("refine_matches") if res is not None else None}
    for thr in COORD_THRESHOLDS_M:
        rec[coord_key(thr)] = share_within(cerr, thr)
    rec[REACHABLE_KEY] = share_within(reach, 0.10)
    rec[CONFIDENT_SHARE_KEY] = 100.0 * confident.size / cerr.size if cerr.size else None
    rec[CONFIDENT_KEY] = share_within(confident, 0.10)
    return rec


def report(result: dict) -> str:
    """The printed summary: the method table and the registration rate."""
    reg, cfg = result["registration"], result["config"]
    lines = [f"{cfg['data_dir']}: {cfg['n_map']} map frames, {cfg['n_queries']} queries, "
             f"{cfg.get('keypoints', DEFAULT_KEYPOINTS)} keypoints", "",
             format_table(result["summary"]), ""]
    if reg.get("frames"):
        ms = reg["mean_ms"]
        lines.append(f"registration: {reg['frames_per_s']:.2f} frames/s ({reg['frames']} frames in "
                     f"{reg['total_s']:.1f} s; {ms['total']:.0f} ms a frame, of which, overlapping, "
                     f"{ms['make_frame']:.0f} ms make_frame + {ms['frame_record']:.0f} ms frame_record "
                     f"(read ahead) and {ms['triangulate']:.0f} ms triangulate + {ms['add_frame']:.0f} ms "
                     f"add_frame; then {reg.get('retriangulate_s', 0):.1f} s re-triangulating)")
        if reg.get("cpu_s") is not None:     # runs before this figure was recorded have none
            lines.append(f"registration CPU: {1e3 * reg['cpu_s'] / reg['frames']:.0f} ms a frame, "
                         f"{reg['cpu_s'] / reg['total_s']:.2f} of {os.cpu_count()} cores busy; the pipelined "
                         f"pass alone {1e3 * reg['frames_cpu_s'] / reg['frames']:.0f} ms a frame, "
                         f"{reg['frames_cpu_s'] / reg['frames_s']:.2f} cores")
    return "\n".join(lines)


def build_parser(prog: str = "python -m evaluation.bench", description: str | None = None,
                 with_methods: bool = True) -> argparse.ArgumentParser:
    """The benchmark's options; :mod:`evaluation.ablations` reuses them (``with_methods=False``: it
    chooses the methods itself)."""
    p = argparse.ArgumentParser(prog=prog, description=description or __doc__.split("\n\n")[0])
    p.add_argument("data_dir", type=Path, help="scene folder in 7-Scenes (or TUM) layout with split.json")
    if with_methods:
        p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                       help=f"comma-separated, from {', '.join(METHODS)} (default: %(default)s)")
    p.add_argument("--rgb-intrinsics", metavar="FX,FY,CX,CY",
                   help="image camera, pixels (default: the folder's intrinsics file, depth registered)")
    p.add_argument("--depth-intrinsics", metavar="FX,FY,CX,CY",
                   help="depth camera, pixels, if the depth is not registered to the image")
    p.add_argument("--distortion", metavar="K1,K2,P1,P2[,K3[,K4,K5,K6]]",
                   help="OpenCV lens distortion of the image camera (needs --rgb-intrinsics); images are "
                        "undistorted to the pinhole with the same fx, fy, cx, cy")
    p.add_argument("--depth-distortion", metavar="K1,K2,P1,P2[,K3...]",
                   help="lens distortion of a separate depth camera (needs --depth-intrinsics)")
    p.add_argument("--depth-scale", type=float, help="depth units per metre (default: the layout's, 1000)")
    p.add_argument("--split", type=Path, help="split file (default: DATA_DIR/split.json)")
    p.add_argument("--poses", type=Path, metavar="DIR",
                   help="read every frame's pose from DIR/<name>.pose.txt instead (e.g. the kitchen's sfm_poses: "
                        "kitchen-revisit-sfm)")
    p.add_argument("--limit-queries", type=int, metavar="N", help="use only the first N queries (after --every)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th query (default: all)")
    p.add_argument("--map-points", choices=("triangulated", "both-passes", "depth"), default="triangulated",
                   help="the map's keypoints triangulated across its frames by the import's last step, against "
                        "both sides (the service's import, default), also against the frames before each one as "
                        "it is stored (both-passes: imports before the one-pass release), or all lifted from "
                        "depth (the ablation)")
    p.add_argument("--keypoints", choices=tuple(KEYPOINT_KINDS), default=DEFAULT_KEYPOINTS,
                   help="the scene's keypoint layer, its map frames' and its queries' (default: %(default)s)")
    p.add_argument("--query-blur", type=float, default=0.0, metavar="PX",
                   help="blur each query along a line PX pixels long, in a direction of its own (the map stays "
                        "sharp): how a scene fares with photos taken while moving (evaluation/degrade.py)")
    p.add_argument("--store-dir", type=Path, help="register into this store instead of a temporary one")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default: %(default)s)")
    p.add_argument("--artifacts", type=Path, help="models folder (default: model_export/artifacts), e.g. an "
                                                  "export of other heads for an ablation")
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write every number, per query too")
    p.add_argument("--plots", type=Path, metavar="DIR",
                   help="write coordinate_cdf.png and coordinate_map.png into DIR (needs matplotlib)")
    p.add_argument("--plot-query", metavar="NAME",
                   help="query shown in coordinate_map.png (default: the median-error query of the first "
                        "dense method)")
    p.add_argument("--quiet", action="store_true", help="no per-frame progress on stderr")
    return p


def run_from_args(args: argparse.Namespace, methods: Sequence[str]) -> dict:
    """:func:`run_benchmark` with the options of :func:`build_parser`. Raises ``ValueError``, ``OSError``,
    :class:`DsmlocError`, or :class:`evaluation.plots.PlotsUnavailable` (``--plots`` without matplotlib:
    checked before any work)."""
    if args.plots is not None:
        from .plots import require_matplotlib

        require_matplotlib()
    elif args.plot_query is not None:
        raise ValueError("--plot-query needs --plots DIR")
    rgb_k = parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics", args.distortion, "--distortion")
    depth_k = parse_intrinsics(args.depth_intrinsics, "--depth-intrinsics", args.depth_distortion,
                               "--depth-distortion")
    keep_maps: bool | str = False if args.plots is None else (args.plot_query or True)
    models = None
    if args.artifacts is not None:
        if not (args.artifacts / "manifest.json").is_file():
            raise ValueError(f"--artifacts {args.artifacts}: no manifest.json there (make one with "
                             "python -m model_export.export --out DIR)")
        models = load_models(args.artifacts, threads=args.threads)
    return run_benchmark(
        args.data_dir, methods, rgb_intrinsics=rgb_k, depth_intrinsics=depth_k, depth_scale=args.depth_scale,
        split=args.split, poses=args.poses, limit_queries=args.limit_queries, every=args.every, store_dir=args.store_dir,
        threads=args.threads, keep_maps=keep_maps, models=models, map_points=args.map_points,
        keypoints=args.keypoints, query_blur=args.query_blur,
        log=None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))


def write_outputs(args: argparse.Namespace, result: dict) -> None:
    """``--json`` and ``--plots``, each file announced on stdout."""
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_ready(result), indent=1, allow_nan=False))
        print(f"wrote {args.json}")
    if args.plots is not None:
        from .plots import make_plots

        for path in make_plots(result, args.plots, query=args.plot_query):
            print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    parser.add_argument("--profile", action="store_true",
                        help="also print p50/p90 of every stage per method, the ratio to sparse, the "
                             "registration rate and the peak RSS (evaluation/profile.py)")
    args = parser.parse_args(argv)
    render = (lambda r: report(r) + "\n\n" + format_profile(r)) if args.profile else report
    return run_cli(args, [m.strip() for m in args.methods.split(",") if m.strip()], render)


def run_cli(args: argparse.Namespace, methods: Sequence[str], render: Callable[[dict], str],
            out: Path | None = None) -> int:
    """Run, print ``render(result)`` (and write it to ``out``), then ``--json`` / ``--plots``; a user
    error is one line on stderr and exit code 2 (shared by the bench and the ablations)."""
    from .plots import PlotsUnavailable  # plots imports matplotlib only when it draws

    try:
        result = run_from_args(args, methods)
    except (ValueError, OSError, DsmlocError, PlotsUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = render(result)
    print(text)
    try:
        if out:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
            print(f"wrote {out}")
        write_outputs(args, result)
    except (OSError, PlotsUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
