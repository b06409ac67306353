"""Retrieval: which registered frames a query is matched against.

Two rules, one per situation:

* **appearance** (the paper): the N frames whose global descriptor (VLAD, FAISS) is closest to the
  query's. It needs nothing but the image, so it is the first step of every query;
* **co-visibility**: the N frames that see most of a set of world points, with a viewpoint close
  enough to match (ray angle and distance ratio bounded), or that together see them best. The
  points come from a first, cheap pose estimate of the same query (or, in a video, from the
  previous frame). Appearance retrieval only needs one good frame among its N for that estimate to
  land; the frames it then brings are the ones a pose oracle would pick, not the ones that merely
  look alike: on the kitchen notes, oracle retrieval lifted dense top-1 from 78 % to 84 % within
  5 cm / 5 degrees (REFERENCE_NOTES).
"""
from __future__ import annotations

import numpy as np

from scene_store.store import SceneStore

from .errors import ConflictError
from .features import INPUT_HW

MAX_RAY_ANGLE_DEG = 30.0        # the revisit rule's angle: beyond it dense matching degrades
MAX_DISTANCE_RATIO = 1.6        # scale change between the two views of a point
MAX_POINTS = 256
MAX_CANDIDATES = 512            # frames nearest the camera centre that are scored at all


def best_scene(store: SceneStore, descriptor: np.ndarray, n: int) -> tuple[str, list]:
    """Appearance retrieval over every scene: the scene whose best frames are most similar wins."""
    best = None
    for info in store.list_scenes():
        if info.frames == 0 or info.damaged:
            continue
        hits = store.search(info.id, descriptor, n)
        score = float(np.mean([s for _, s in hits[:3]])) if hits else -1.0
        if best is None or score > best[0]:
            best = (score, info.id, hits)
    if best is None:
        raise ConflictError("no scene with frames is registered: create a scene and upload frames first")
    return best[1], best[2]


def subsample(points: np.ndarray) -> np.ndarray:
    """At most MAX_POINTS of ``points``, evenly and deterministically chosen, as float32."""
    if len(points) > MAX_POINTS:
        points = points[np.linspace(0, len(points) - 1, MAX_POINTS).astype(int)]
    return np.asarray(points, np.float32)


def covisible(ids: np.ndarray, poses_c2w: np.ndarray, ks: np.ndarray, points: np.ndarray, centre: np.ndarray,
              n: int, soft: bool = True, cover: bool = False) -> list[tuple[int, float]]:
    """The ``n`` frames (ids with their camera-to-world poses and fx, fy, cx, cy at the backbone
    resolution) that see the largest share of ``points`` (world, m x 3) from a viewpoint like the one at
    ``centre``: in front of the camera, inside the image, ray angle and distance ratio bounded.

    With ``soft`` each point a frame sees counts by how alike the two views of it are: 1 for the
    query's own ray, falling linearly to 0 at the bounds, in the ray angle and in the log of the
    distance ratio (the product of the two). Why: with all-or-nothing counting a frame a metre behind
    the query, which sees all of it from afar, beats the frames beside it that see most of it as the
    query does; the kitchen's second pass was matched to such frames (56-110 cm away while frames
    24-41 cm away were registered) and every method missed those queries by 3-17 cm. The bounds stay
    the only constants.

    With ``cover`` the frames are chosen greedily instead of ranked: each next one for the most it
    adds, per point, over the best view of that point among the frames already chosen. Why: ranked
    by share, the first places go to near-twins of the best frame, which add candidates for the same
    cells and none for the rest of the view; on the kitchen 15 % of the query cells have no point
    within 10 cm in any of the 5 (``reachable`` in the benchmark). Returns (frame id, weighted share
    seen), in the order chosen; frames that see none are left out."""
    if len(points) == 0 or len(ids) == 0:
        return []
    points = subsample(points).astype(np.float64)
    centres = poses_c2w[:, :3, 3]
    if len(ids) > MAX_CANDIDATES:
        near = np.argsort(np.linalg.norm(centres - centre, axis=1), kind="stable")[:MAX_CANDIDATES]
        ids, poses_c2w, ks, centres = ids[near], poses_c2w[near], ks[near], centres[near]
    rot = poses_c2w[:, :3, :3]                                            # (F, 3, 3)
    rel = points[None, :, :] - centres[:, None, :]                        # (F, m, 3) frame -> point
    cam = rel @ rot                                                       # R^T (p - c); 7x einsum's speed
    z = cam[..., 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = ks[:, None, 0] * cam[..., 0] / zs + ks[:, None, 2]
    v = ks[:, None, 1] * cam[..., 1] / zs + ks[:, None, 3]
    h, w = INPUT_HW
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    q = points - centre                                                   # (m, 3) query -> point
    dq = np.linalg.norm(q, axis=1)
    df = np.sqrt(np.einsum("fmi,fmi->fm", rel, rel))
    cos = np.einsum("fmi,mi->fm", rel, q) / np.maximum(df * dq[None], 1e-9)
    ratio = df / np.maximum(dq[None], 1e-9)
    if soft:
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        alike = np.clip(1 - angle / MAX_RAY_ANGLE_DEG, 0, 1) \
            * np.clip(1 - np.abs(np.log(np.maximum(ratio, 1e-9))) / np.log(MAX_DISTANCE_RATIO), 0, 1)
    else:
        alike = (cos >= np.cos(np.radians(MAX_RAY_ANGLE_DEG))) & (ratio <= MAX_DISTANCE_RATIO) \
            & (ratio >= 1 / MAX_DISTANCE_RATIO)
    seen = inside * alike                                                 # (F, m)
    share = seen.mean(axis=1)
    if not cover:
        order = np.argsort(-share, kind="stable")[:n]
    else:
        order, best = [], np.zeros(seen.shape[1])
        for _ in range(min(n, len(ids))):
            gain = np.maximum(seen - best, 0).sum(axis=1)
            gain[order] = -1.0
            i = int(np.argmax(gain))
            if gain[i] <= 0:     # nothing adds any more: the rest by share
                order += [j for j in np.argsort(-share, kind="stable") if j not in order][:n - len(order)]
                break
            order.append(i)
            best = np.maximum(best, seen[i])
    return [(int(ids[i]), float(share[i])) for i in order if share[i] > 0]
