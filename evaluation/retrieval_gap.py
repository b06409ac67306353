"""How far from the query were the frames it was matched to? A diagnosis of retrieval in a bench run.

For each query of a ``dsmloc bench --json`` run: the camera-centre distance from its true pose to each
frame the method retrieved, against the nearest registered frame that looks the same way (rotation
within the revisit rule's 30 degrees). A query matched to frames much further away than the
nearest one is a retrieval failure, whatever the matcher does afterwards; this is how the kitchen's
second pass was found matched to frames a metre behind it (docs/history/accuracy.md).

    python -m evaluation.retrieval_gap docs/results/kitchen-revisit-sfm.json dsm \
        --data ../shared/data/7scenes_redkitchen --poses ../shared/data/7scenes_redkitchen/sfm_poses
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pipeline.camera import pose_errors

from .bench import load_split, read_poses
from .protocols import REVISIT_DEG
from .results import read_result


def gaps(query_pose: np.ndarray, map_poses: np.ndarray, retrieved: list[int]) -> tuple[np.ndarray, float]:
    """(distances in m from the query's camera centre to each retrieved map frame, given as indices into
    ``map_poses`` (m, 4, 4)), and the distance to the nearest map frame whose rotation is within the
    revisit rule's angle of the query's (inf if none), as :func:`evaluation.protocols.near_some` judges."""
    errors = np.array([pose_errors(m, query_pose) for m in map_poses]).reshape(-1, 2)
    alike = errors[:, 1] < REVISIT_DEG
    nearest = float(errors[alike, 0].min()) if alike.any() else float("inf")
    return errors[np.asarray(retrieved, int), 0], nearest


def report(result: dict, method: str, poses_dir: Path | None = None, data_dir: Path | None = None) -> list[dict]:
    """Per query: name, error (cm), retrieved frames' distances (cm), nearest registered frame (cm).
    ``data_dir`` replaces the run's scene folder (its split file then read from there, by name): a run
    measured on another machine."""
    cfg = result["config"]
    split = Path(cfg["split"]) if data_dir is None else Path(data_dir) / Path(cfg["split"]).name
    map_names, _ = load_split(split)
    ids = result["registration"].get("frame_ids") or list(range(1, len(map_names) + 1))  # older runs: a fresh store
    index = {int(fid): i for i, fid in enumerate(ids)}
    poses_dir = poses_dir or (Path(cfg["poses"]) if cfg.get("poses") else Path(data_dir or cfg["data_dir"]))
    names = map_names + [q["name"] for q in result["queries"]]
    poses = read_poses(poses_dir, names)
    map_poses = np.stack([poses[n] for n in map_names])
    rows = []
    for q in result["queries"]:
        rec = q["methods"].get(method)
        if rec is None:
            raise ValueError(f"method {method!r} is not in this run; it has {', '.join(q['methods'])}")
        d, nearest = gaps(poses[q["name"]], map_poses, [index[int(f)] for f in rec["retrieved"]])
        err = 100 * rec["t_m"] if rec["localized"] and rec["t_m"] is not None else float("inf")
        rows.append({"name": q["name"], "error_cm": err, "retrieved_cm": (100 * d).round(1).tolist(),
                     "nearest_cm": round(100 * nearest, 1)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a dsmloc bench --json result")
    ap.add_argument("method")
    ap.add_argument("--data", type=Path, help="the scene folder, if not where the run found it")
    ap.add_argument("--poses", type=Path, help="pose files (default: the run's --poses, else its data folder)")
    ap.add_argument("--beyond-cm", type=float, default=2.0, help="list the queries with a larger error")
    args = ap.parse_args(argv)
    try:
        rows = report(read_result(args.run), args.method, args.poses, args.data)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        if r["error_cm"] > args.beyond_cm:
            print(f"{r['name']}: {r['error_cm']:.1f} cm, retrieved {', '.join(f'{x:.0f}' for x in r['retrieved_cm'])}"
                  f" cm away, nearest registered frame {r['nearest_cm']:.0f} cm")
    for label, sel in (("within", [r for r in rows if r["error_cm"] <= args.beyond_cm]),
                       ("beyond", [r for r in rows if r["error_cm"] > args.beyond_cm])):
        sel = [r for r in sel if r["retrieved_cm"]]      # a query that failed before retrieval has none
        if sel:
            excess = [np.mean(r["retrieved_cm"]) - r["nearest_cm"] for r in sel]
            print(f"{len(sel)} queries {label} {args.beyond_cm:g} cm: retrieved frames a median "
                  f"{np.median(excess):.0f} cm further than the nearest registered one")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
