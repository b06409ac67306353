"""A tuning benchmark that is not the evaluation scene: a generated room in 7-Scenes layout with a
``split.json`` built by the kitchen-revisit rule (map = first half of the walk, queries = frames of
the second half within 0.5 m and 30 degrees of some map frame).

    python -m evaluation.synthetic --seed 200001 --frames 160 --out /tmp/synth-bench
    dsmloc bench /tmp/synth-bench --methods top1,dsm,sparse

Seeds >= 200000 are never used for training (``model_export.train`` draws from 1..999 and validates
on 100001..100003), so method settings can be tuned here honestly.

``--depth-baseline M`` records the depth as a Kinect v1 does when its depth is used unregistered, as
7-Scenes' is ("treat the depth map as a second pinhole camera at the same place"): each frame's depth is
rendered from a camera ``M`` metres to the side (the IR camera sits about 2.5 cm from the RGB one)
and stored as if it were the RGB camera's. The depth then disagrees with the poses by a shift that
depends on the geometry, not by a scale. The poses, the scoring truth, stay exact:

    python -m evaluation.synthetic --seed 200003 --frames 160 --depth-baseline 0.025 --out /tmp/synth-kinect

``--changes N`` makes the second pass find the room changed, as the kitchen's did (objects on the
table moved between its passes): the queries' half is rendered with ``N`` of the room's movable
objects (items, crates, benches) taken away or turned where they stand, the map's half as it was.
The truth stays exact; what changes is what there is to match:

    python -m evaluation.synthetic --seed 200009 --frames 240 --changes 3 --out /tmp/synth-changed
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .protocols import revisit_split


def displace_depth(scene, baseline_m: float) -> None:
    """Replace each frame's depth, in place, by what a camera ``baseline_m`` along the frame's x axis
    sees (same intrinsics, same Kinect-like noise), as an unregistered depth camera would record it."""
    fx, fy, cx, cy = scene.intrinsics
    shift = np.eye(4)
    shift[0, 3] = baseline_m
    for i, f in enumerate(scene.frames):
        h, w = f.depth_m.shape
        rng = np.random.default_rng(np.random.SeedSequence([scene.seed, 5, i]))
        _, f.depth_m = scene.room_of(i).render(f.pose @ shift, scene.intrinsics, w, h, rng=rng, kinect_noise=True)


def write_room(seed: int, frames: int, out: Path, depth_baseline: float = 0.0, changes: int = 0,
               map_every: int = 1) -> tuple[dict, list[str]]:
    """Generate room ``seed`` and write it to ``out`` in 7-Scenes layout with its revisit ``split.json``;
    returns the split and the names of the objects the queries' half finds changed."""
    from scenegen import generate_scene, write_7scenes_layout

    if seed < 200000:
        raise ValueError("use seeds >= 200000: lower ones are training or validation rooms")
    if changes < 0:
        raise ValueError("--changes must be >= 0")
    scene = generate_scene(seed, n_frames=frames, kinect_noise=True, changes=changes, changed_from=frames // 2)
    if depth_baseline:
        displace_depth(scene, depth_baseline)
    write_7scenes_layout(scene, out)
    split = revisit_split([f.pose for f in scene.frames], frames // 2, map_every=map_every)
    (out / "split.json").write_text(json.dumps(split, indent=1))
    return split, list(scene.changes)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=200001)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--map-every", type=int, default=1, help="register every k-th frame of the first half")
    ap.add_argument("--depth-baseline", type=float, default=0.0, metavar="M",
                    help="record the depth from a camera this far to the side, as if co-located (default: 0)")
    ap.add_argument("--changes", type=int, default=0, metavar="N",
                    help="the queries' half sees N movable objects taken away or turned (default: 0)")
    args = ap.parse_args(argv)
    try:
        split, changed = write_room(args.seed, args.frames, args.out, args.depth_baseline, args.changes,
                                    args.map_every)
    except ValueError as e:
        ap.error(str(e))
    print(f"{args.out}: {len(split['map'])} map frames, {len(split['query'])} queries"
          + (f"; the queries' half changed: {', '.join(changed) or 'nothing movable in this room'}"
             if args.changes else ""))


if __name__ == "__main__":
    main()
