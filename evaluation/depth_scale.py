"""Do a scene's depth maps and its poses agree in scale? Measured from the map's own frames only.

    python -m evaluation.depth_scale ../shared/data/7scenes_redkitchen --rgb-intrinsics 525,525,320,240 \\
        --depth-intrinsics 585,585,320,240 --poses ../shared/data/7scenes_redkitchen/sfm_poses

Why: a map is lifted from depth maps but placed by poses, and the two often come from different
sources (Kinect depth; poses from SfM, or from tracking scaled by another sensor). If the depth's
metric scale is off by 1 % against the poses', every lifted point sits 1 % of its depth away from
where the poses would triangulate it — about 2 cm at 2 m, which no matcher can undo.

How: consecutive map frames ``--gap`` apart are matched with RootSIFT (mutual, ratio 0.8); each match's
keypoint is lifted with its frame's depth times a candidate factor ``s`` and projected into the other
frame with the poses; the factor whose median reprojection error (both directions, over all pairs) is
lowest is the scale that makes depth and poses agree. Queries are never read, so the answer can be used
on an evaluation scene: it is a property of the registered data. ``s`` > 1 means the depth reads short;
register with ``depth_scale / s`` (units per metre) to make them agree.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import invert_pose
from pipeline.frames import make_frame
from pipeline.sparse import camera_points, extract
from scene_store.layouts import read_layout

from .bench import read_poses, load_split, parse_intrinsics


def pair_matches(a, b):
    """RootSIFT matches between two frames: (pixels in a, camera points in a, pixels in b, camera points
    in b, the intrinsics of those pixels), lifted with each frame's own depth (3x3 median, no depth
    edges) at scale 1; pixels at the backbone resolution, as the store keeps keypoints."""
    kpa, ka = extract(a.rgb, a.intrinsics)
    kpb, kb = extract(b.rgb, b.intrinsics)
    oka, pa = camera_points(kpa, a.depth_m, ka)
    okb, pb = camera_points(kpb, b.depth_m, kb)
    xa, xb = kpa.xy[oka].astype(np.float64), kpb.xy[okb].astype(np.float64)
    fa, fb = kpa.desc[oka].astype(np.float32), kpb.desc[okb].astype(np.float32)
    if len(fa) < 8 or len(fb) < 8:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3)), ka
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(fa, fb, k=2)
    back = cv2.BFMatcher(cv2.NORM_L2).match(fb, fa)
    best_back = {m.queryIdx: m.trainIdx for m in back}
    ia, ib = [], []
    for pair in knn:
        if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance and best_back.get(pair[0].trainIdx) == pair[0].queryIdx:
            ia.append(pair[0].queryIdx)
            ib.append(pair[0].trainIdx)
    ia, ib = np.array(ia, int), np.array(ib, int)
    return xa[ia], pa[ia].astype(np.float64), xb[ib], pb[ib].astype(np.float64), ka


def reprojection(points_cam: np.ndarray, a_c2w: np.ndarray, b_c2w: np.ndarray, k, pix_b: np.ndarray,
                 scales: np.ndarray) -> np.ndarray:
    """(len(scales), n) pixel errors in b of a's camera points scaled by each factor."""
    rel = invert_pose(b_c2w) @ a_c2w
    out = []
    for s in scales:
        p = (s * points_cam) @ rel[:3, :3].T + rel[:3, 3]
        z = np.where(p[:, 2] > 1e-6, p[:, 2], np.nan)
        u = k.fx * p[:, 0] / z + k.cx
        v = k.fy * p[:, 1] / z + k.cy
        out.append(np.hypot(u - pix_b[:, 0], v - pix_b[:, 1]))
    return np.array(out)


def estimate(frames, gap: int, scales: np.ndarray, cap_px: float = 8.0) -> dict:
    """Over every pair (i, i + gap): the median error per candidate scale, and the best scale."""
    errors = []
    pairs = 0
    for i in range(len(frames) - gap):
        a, b = frames[i], frames[i + gap]
        xa, pa, xb, pb, k = pair_matches(a, b)
        if len(xa) < 20:
            continue
        e = np.concatenate([reprojection(pa, a.pose, b.pose, k, xb, scales),
                            reprojection(pb, b.pose, a.pose, k, xa, scales)], axis=1)
        keep = np.nanmin(e, axis=0) < cap_px          # matches some scale explains: not outliers
        errors.append(e[:, keep])
        pairs += 1
    if not errors:
        raise ValueError("no frame pair had enough matches; try a smaller --gap")
    e = np.concatenate(errors, axis=1)
    median = np.nanmedian(e, axis=1)
    best = int(np.argmin(median))
    return {"pairs": pairs, "matches": int(e.shape[1]), "scales": scales.tolist(), "median_px": median.tolist(),
            "best_scale": float(scales[best]), "best_median_px": float(median[best]),
            "median_px_at_1": float(median[int(np.argmin(np.abs(scales - 1.0)))])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--rgb-intrinsics")
    ap.add_argument("--depth-intrinsics")
    ap.add_argument("--depth-scale", type=float, help="depth units per metre (default: the layout's)")
    ap.add_argument("--poses", type=Path, help="read the map's poses from DIR/<name>.pose.txt")
    ap.add_argument("--split", type=Path, help="default DATA_DIR/split.json; only its map frames are read")
    ap.add_argument("--gap", type=int, default=5, help="pair each map frame with the one this many later")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    try:
        layout = read_layout(args.data_dir)
        image_k = parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics") or layout.intrinsics
        depth_k = parse_intrinsics(args.depth_intrinsics, "--depth-intrinsics")
        scale = args.depth_scale or layout.depth_scale or 1000.0
        names, _ = load_split(args.split or args.data_dir / "split.json")
        poses = read_poses(args.poses, names) if args.poses else {}
        index = {n: i for i, n in enumerate(layout.frames.names)}
        frames = []
        for n in names:
            lf = layout.frames[index[n]]
            frames.append(make_frame(lf.image, lf.depth, poses.get(n, lf.pose), image_k, depth_k, scale, name=n))
        out = estimate(frames, args.gap, np.round(np.arange(0.95, 1.0501, 0.0025), 4))
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for s, m in zip(out["scales"], out["median_px"]):
        print(f"scale {s:.4f}: median reprojection {m:.3f} px")
    print(f"{out['pairs']} pairs, {out['matches']} matches: depth and poses agree best at scale "
          f"{out['best_scale']:.4f} ({out['best_median_px']:.3f} px against {out['median_px_at_1']:.3f} px at 1); "
          f"register with depth_scale {scale / out['best_scale']:.1f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
