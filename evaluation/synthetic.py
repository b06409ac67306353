"""A tuning benchmark that is not the evaluation scene: a generated room in 7-Scenes layout with a
``split.json`` built by the kitchen-revisit rule (map = first half of the walk, queries = frames of
the second half within 0.5 m and 30 degrees of some map frame).

    python -m evaluation.synthetic --seed 200001 --frames 160 --out /tmp/synth-bench
    dsmloc bench /tmp/synth-bench --methods top1,dsm,sparse

Seeds >= 200000 are never used for training (``model_export.train`` draws from 1..999 and validates
on 100001..100003), so method settings can be tuned here honestly.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from .protocols import revisit_split


def main(argv=None):
    from scenegen import generate_scene, write_7scenes_layout

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=200001)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--map-every", type=int, default=1, help="register every k-th frame of the first half")
    args = ap.parse_args(argv)
    if args.seed < 200000:
        ap.error("use seeds >= 200000: lower ones are training or validation rooms")
    scene = generate_scene(args.seed, n_frames=args.frames, kinect_noise=True)
    write_7scenes_layout(scene, args.out)
    split = revisit_split([f.pose for f in scene.frames], args.frames // 2, map_every=args.map_every)
    (args.out / "split.json").write_text(json.dumps(split, indent=1))
    print(f"{args.out}: {len(split['map'])} map frames, {len(split['query'])} queries")


if __name__ == "__main__":
    main()
