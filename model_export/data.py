"""Training samples: a query frame, its N retrieved scene frames and the query's true coordinates.

Scenes come from the trainable real folders (``datasets.TRAINABLE``) and from the procedural
generator (``scenegen``). Every frame goes through the *serving* code once: the ONNX backbone, the
coordinate pyramid, the VLAD descriptor, so training sees exactly what the service computes.
Retrieval follows the paper's rule: frames of the same sequence, ranked by the global descriptor,
excluding those within ``min_gap`` frames of the query (too easy, nearly the same image).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.camera import Intrinsics
from pipeline.correlation import SceneView
from pipeline.features import Backbone
from pipeline.scene_coords import coordinate_pyramid


@dataclass
class EncodedFrame:
    view: SceneView              # as a registered scene frame (float16 features)
    query_feats: list            # float32 features, as a query
    descriptor: np.ndarray
    intrinsics: Intrinsics       # at the backbone resolution


@dataclass
class EncodedScene:
    name: str
    frames: list[EncodedFrame]
    min_gap: int


def encode_scene(name: str, frames, backbone: Backbone, min_gap: int) -> EncodedScene:
    """``frames``: iterable of (rgb uint8, depth metres registered to rgb, pose c2w, Intrinsics)."""
    out = []
    for rgb, depth, pose, k in frames:
        pyr = backbone(rgb, k)
        xyz = coordinate_pyramid(depth, k, pose)
        view = SceneView([f.astype(np.float16) for f in pyr.feats], xyz, pose, pyr.intrinsics)
        out.append(EncodedFrame(view, pyr.feats, pyr.descriptor, pyr.intrinsics))
    return EncodedScene(name, out, min_gap)


@dataclass
class Sample:
    query: EncodedFrame
    views: list[SceneView]


def make_sample(scene: EncodedScene, q: int, n: int, rng: np.random.Generator | None = None) -> Sample | None:
    desc = np.stack([f.descriptor for f in scene.frames])
    idx = np.arange(len(scene.frames))
    allowed = np.abs(idx - q) >= scene.min_gap
    if allowed.sum() < n:
        return None
    scores = np.where(allowed, desc @ scene.frames[q].descriptor, -np.inf)
    order = np.argsort(-scores)[:n]
    if rng is not None and rng.random() < 0.2:  # sometimes a worse reference first: robustness
        order = np.roll(order, -1)
    return Sample(scene.frames[q], [scene.frames[i].view for i in order])
