"""Split rules: which frames are registered as the scene and which are localized against it.

* ``revisit_split`` is the kitchen-revisit rule of ``../shared/data/README.md`` (map = the first part
  of a walk, queries = later frames within 0.5 m and 30 degrees of some map frame), used to build
  the generated tuning rooms (``evaluation.synthetic``).
* ``self_check_split`` asks how well a scene's *map* agrees with itself, before any query is looked
  at: the map's later half is registered and its earlier half, a separate pass over the same places,
  is localized against it and scored against its own pose files. A localizer cannot be more
  consistent with the queries' truth than the map's poses are with each other, so this bounds what a
  benchmark on that map can show. It uses map frames only, so it is as legitimate on an evaluation
  scene as registering the scene is.

    python -m evaluation.protocols self-check ../shared/data/7scenes_redkitchen --out SPLIT.json
    dsmloc bench ../shared/data/7scenes_redkitchen --split SPLIT.json --methods top1,dsm,sparse ...

The revisit rule on a trainable scene makes a tuning protocol with a viewpoint gap, as the
kitchen's second pass has one: ``evaluation/splits/icl_livingroom1_revisit.json`` (ICL's walk does
not come back, so its queries are the frames after the map, 2-49 cm from it):

    python -m evaluation.protocols revisit ../shared/data/icl_livingroom1 --map-every 2 --out SPLIT.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pipeline.camera import pose_errors
from pipeline.errors import DsmlocError

REVISIT_M, REVISIT_DEG = 0.5, 30.0


def near_some(pose: np.ndarray, others: list[np.ndarray], max_dist: float = REVISIT_M,
              max_deg: float = REVISIT_DEG) -> bool:
    """Whether a camera lies within ``max_dist`` metres and ``max_deg`` degrees of any of ``others``."""
    return any((e := pose_errors(o, pose))[0] < max_dist and e[1] < max_deg for o in others)


def revisit_split(poses: list[np.ndarray], n_map: int, max_dist: float = REVISIT_M, max_deg: float = REVISIT_DEG,
                  map_every: int = 1) -> dict:
    """Frames named ``frame-XXXXXX`` by index: map = every ``map_every`` of the first ``n_map``."""
    names = [f"frame-{i:06d}" for i in range(len(poses))]
    map_idx = list(range(0, n_map, map_every))
    map_poses = [poses[i] for i in map_idx]
    queries = [names[j] for j in range(n_map, len(poses)) if near_some(poses[j], map_poses, max_dist, max_deg)]
    return {"description": f"revisit: map = every {map_every} of frames 0-{n_map - 1}, queries = later frames "
                           f"within {max_dist} m and {max_deg} deg of some map frame",
            "map": [names[i] for i in map_idx], "query": queries}


def self_check_split(map_names: list[str], poses: dict[str, np.ndarray], gap: int = 10,
                     max_dist: float = REVISIT_M) -> dict:
    """Register the later half of ``map_names`` (in walk order); query the earlier half's frames, less
    the last ``gap`` before the registered ones (they are the same moment of the walk), that lie
    within ``max_dist`` metres and the revisit angle of a registered frame."""
    half = len(map_names) // 2
    registered, earlier = map_names[half:], map_names[:max(half - gap, 0)]
    reg_poses = [poses[n] for n in registered]
    queries = [n for n in earlier if near_some(poses[n], reg_poses, max_dist)]
    return {"description": f"self-check of a map: registered = its last {len(registered)} frames, queries = "
                           f"its first {len(earlier)} frames within {max_dist} m and {REVISIT_DEG} deg "
                           f"of a registered frame, scored against their own pose files",
            "map": registered, "query": queries}


def main(argv=None) -> int:
    from .bench import load_split

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="rule", required=True)
    sc = sub.add_parser("self-check", help="split a scene's map frames into registered and held-out halves")
    sc.add_argument("data_dir", type=Path)
    sc.add_argument("--split", type=Path, help="whose map to check (default: DATA_DIR/split.json, or every "
                                               "frame of the folder in walk order if it has none)")
    sc.add_argument("--gap", type=int, default=10, help="map frames left out between the halves")
    sc.add_argument("--within", type=float, default=REVISIT_M, help="metres from a registered frame (default 0.5)")
    sc.add_argument("--out", type=Path, required=True)
    rv = sub.add_parser("revisit", help="the kitchen-revisit rule on any walk: map = its first part, queries = "
                                        "later frames near some map frame (a tuning protocol with a viewpoint gap)")
    rv.add_argument("data_dir", type=Path)
    rv.add_argument("--map-frames", type=int, help="frames of the first part (default: half the walk)")
    rv.add_argument("--map-every", type=int, default=1, help="register every k-th frame of the first part")
    rv.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.rule == "revisit":
        return _write_revisit(args)
    frames = _frames(args.data_dir)
    if frames is None:
        return 2
    try:
        split_path = args.split or args.data_dir / "split.json"
        map_names = load_split(split_path)[0] if args.split or split_path.is_file() else frames.names
    except (DsmlocError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    poses = dict(zip(frames.names, frames.poses))
    missing = [n for n in map_names if n not in poses]
    if missing:
        ap.error(f"{len(missing)} map frame(s) not in {args.data_dir} (first: {missing[0]})")
    split = self_check_split(map_names, poses, args.gap, args.within)
    args.out.write_text(json.dumps(split, indent=1) + "\n")
    print(f"{args.out}: {len(split['map'])} registered frames, {len(split['query'])} queries")
    if split["query"]:   # how far the queries are from what they are matched to (harder further off)
        reg = [poses[n] for n in split["map"]]
        dist = [min(pose_errors(r, poses[n])[0] for r in reg) for n in split["query"]]
        print(f"queries: a median {np.median(dist):.2f} m from the nearest registered frame")
    return 0


def _write_revisit(args) -> int:
    frames = _frames(args.data_dir)
    if frames is None:
        return 2
    expected = [f"frame-{i:06d}" for i in range(len(frames.names))]
    if list(frames.names) != expected:
        print(f"error: {args.data_dir}: frames are not named frame-000000 ... in walk order", file=sys.stderr)
        return 2
    n_map = len(expected) // 2 if args.map_frames is None else args.map_frames
    if not 0 < n_map < len(expected) or args.map_every < 1:
        print(f"error: --map-frames must be 1 to {len(expected) - 1} (the walk has {len(expected)} frames) and "
              f"--map-every at least 1", file=sys.stderr)
        return 2
    split = revisit_split(list(frames.poses), n_map, map_every=args.map_every)
    args.out.write_text(json.dumps(split, indent=1) + "\n")
    print(f"{args.out}: {len(split['map'])} map frames, {len(split['query'])} queries")
    return 0


def _frames(data_dir: Path):
    """The folder's frames, or None after saying on stderr why it has none."""
    from scene_store.layouts import read_layout

    try:
        return read_layout(data_dir).frames
    except (DsmlocError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return None


if __name__ == "__main__":
    raise SystemExit(main())
