"""How much of a benchmark's error is one rigid motion between the map's world and the queries' truth.

A tracker that drifts (KinectFusion on 7-Scenes) writes the map's poses and the later queries' poses
in slightly different worlds. A localizer places each query in the *map's* world, so every query then
shows nearly the same error as its neighbours, changing smoothly over the room. One rotation and
translation fitted from the estimated to the true camera centres (least squares, over the localized
queries within ``max_m``) measures the smooth part: on a consistent benchmark the fit is near the
identity and removes nothing; where the worlds differ the share within 5 cm jumps. The fit's rotation
need not be a turn of the cameras (a field of offsets is not a rigid motion); with the true poses the
command checks whether it is. It uses the truth, so it is a diagnosis of the benchmark, never a
correction a localizer could apply.

    python -m evaluation.drift docs/results/kitchen-revisit.json --methods dsm,top1,sparse
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pipeline.camera import nearest_rotation, rotation_angle_deg, rotation_from_quaternion_wxyz
from pipeline.errors import DsmlocError

from .metrics import query_records
from .results import read_result

MAX_M = 0.25        # queries further off than this are gross failures, left out of the fit
WITHIN_M = 0.05


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum |R src_i + t - dst_i|^2 over (n, 3) point sets (Kabsch), n >= 3."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    r = nearest_rotation((dst - cd).T @ (src - cs))
    return r, cd - r @ cs


def drift(result: dict, method: str, max_m: float = MAX_M, within_m: float = WITHIN_M,
          true_poses: dict[str, np.ndarray] | None = None) -> dict:
    """The rigid fit of ``method``'s camera centres onto the true ones in a ``dsmloc bench --json``
    result, and the centre errors before and after it (all queries; an unlocalized one stays a miss).
    ``extent_m``: the RMS spread of the fitted true centres along their principal axes; where the
    second and third are a few centimetres (queries along one short stretch), rotation and translation
    trade off and the fitted angle means little, though the errors after the fit still do.
    ``true_poses`` (query name -> 4x4 from the pose files), with estimates that record
    ``rotation_wxyz``: also whether the fitted motion turns the cameras, i.e. whether applying its
    rotation to the estimated orientations brings them nearer the truth, against the best single turn."""
    est, true, turns = [], [], []
    for q in result["queries"]:
        (rec,) = query_records(q, [method])
        est.append(rec["position"] if rec["position"] is not None else [np.nan] * 3)
        true.append(rec["true_position"])
        if rec.get("rotation_wxyz") is not None and true_poses is not None and q["name"] in true_poses:
            turns.append((rotation_from_quaternion_wxyz(rec["rotation_wxyz"]),
                          nearest_rotation(true_poses[q["name"]][:3, :3])))
    est, true = np.array(est, np.float64), np.array(true, np.float64)
    before = np.linalg.norm(est - true, axis=1)
    before[~np.isfinite(before)] = np.inf
    used = before <= max_m
    if used.sum() < 3:
        raise ValueError(f"{method}: only {int(used.sum())} queries within {max_m} m, too few to fit")
    r, t = fit_rigid(est[used], true[used])
    centred = true[used] - true[used].mean(axis=0)
    extent = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(centred))
    after = np.linalg.norm(est @ r.T + t - true, axis=1)
    after[~np.isfinite(after)] = np.inf
    out = {"method": method, "queries": len(est), "fitted_on": int(used.sum()), "extent_m": extent.tolist(),
           "rotation_deg": rotation_angle_deg(r), "translation_cm": 100 * float(np.linalg.norm(t)),
           "median_cm": (100 * float(np.median(before)), 100 * float(np.median(after))),
           "within_pct": (100 * float(np.mean(before <= within_m)), 100 * float(np.mean(after <= within_m)))}
    if turns:   # is the fitted motion a turn of the cameras too, or an offset that varies over the room?
        best = nearest_rotation(sum(r_true @ r_est.T for r_est, r_true in turns))
        out["orientations"] = {
            "best_turn_deg": rotation_angle_deg(best),
            "median_deg": [float(np.median([rotation_angle_deg(g @ r_est @ r_true.T) for r_est, r_true in turns]))
                           for g in (np.eye(3), best, r)]}   # as is, best turn, the centres' fitted rotation
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, help="a dsmloc bench --json file")
    p.add_argument("--methods", default="dsm,top1,sparse", help="comma-separated methods of that run")
    p.add_argument("--within-cm", type=float, default=100 * WITHIN_M)
    p.add_argument("--data-dir", type=Path, help="the scene folder, for the true orientations (default: the "
                                                 "result's own data_dir, if it exists here)")
    args = p.parse_args(argv)
    try:
        result = read_result(args.result)
        recorded = result.get("config", {}).get("data_dir")
        data_dir = args.data_dir or (Path(recorded) if recorded else None)
        true_poses = None
        if data_dir is not None and data_dir.is_dir():
            from scene_store.layouts import read_layout

            frames = read_layout(data_dir).frames
            true_poses = dict(zip(frames.names, frames.poses))
        fits = [drift(result, m, within_m=args.within_cm / 100, true_poses=true_poses)
                for m in args.methods.split(",") if m]
    except (DsmlocError, OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    w = f"{args.within_cm:g}"
    print(f"| method | fitted on | extent m | rotation ° | translation cm | median cm: as is -> after the fit "
          f"| centre within {w} cm %: as is -> after the fit |")
    print("|---|---:|---|---:|---:|---|---|")
    for f in fits:
        print(f"| {f['method']} | {f['fitted_on']} of {f['queries']} | "
              f"{' / '.join(f'{e:.2f}' for e in f['extent_m'])} | {f['rotation_deg']:.2f} | "
              f"{f['translation_cm']:.1f} | {f['median_cm'][0]:.2f} -> {f['median_cm'][1]:.2f} | "
              f"{f['within_pct'][0]:.1f} -> {f['within_pct'][1]:.1f} |")
    for f in fits:
        if "orientations" in f:
            o = f["orientations"]
            print(f"{f['method']}: orientation errors, median {o['median_deg'][0]:.2f}°; {o['median_deg'][1]:.2f}° "
                  f"after the best single turn ({o['best_turn_deg']:.2f}°); {o['median_deg'][2]:.2f}° after the "
                  f"centres' fitted rotation")
    return 0


if __name__ == "__main__":
    sys.exit(main())
