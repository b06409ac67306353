"""The ``aliked`` keypoint layer: ALIKED-t16's keypoints and descriptors (BSD-3; ``model_export/aliked.py``
says where the weights come from and why t16).

The dense network runs in onnxruntime (``aliked_t16.onnx``: a score map and four feature branches at
1, 1/2, 1/8 and 1/32 of the image); the detection (the authors' DKD) and the descriptor head (their
SDDH) run here, in numpy, on the keypoints only. Why not in the graph: the descriptor head reads
full-resolution features, which the authors make for every pixel (64 channels at 480 x 640, most of
their time on the CPU); here they are made only at the pixels the head reads, a few dozen around
each keypoint. ``model_export.aliked`` keeps the authors' computation in torch, which
tests/test_aliked.py holds this module to.

Descriptors are stored as uint8 (``round(127.5 d + 127.5)``, 64 of them): the matchers compare L2
distances by ratio (:func:`pipeline.sparse.best_mutual`), which the scale leaves alone.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from model_export import ARTIFACTS   # importing model_export does not import torch

from .sparse import KEYPOINT_KINDS, MAX_KEYPOINTS, Keypoints

ONNX_FILE = "aliked_t16.onnx"
HEAD_FILE = "aliked_t16_head.npz"   # the descriptor head's weights, as matrices (model_export.aliked.head_matrices)
NMS_RADIUS = 2
SCORE_THRESHOLD = 0.2
TEMPERATURE = 0.1       # of the soft-argmax that places each keypoint inside its 5x5 scores
PATCH = 3               # the descriptor head's offsets are predicted from the 3x3 features at a keypoint
POSITIONS = 16          # ... and it samples the features at that many offsets
FEATURES = 64           # channels of the full-resolution feature map (four branches of 16)
_SELU_ALPHA, _SELU_SCALE = 1.6732632423543772, 1.0507009873554805

_lock = threading.Lock()
_model: dict = {}


def _loaded() -> dict:
    """The session and the head's weights, read once, on the first scene that asks for them: a server
    whose scenes are all ``sift`` never loads them."""
    with _lock:
        if not _model:
            from .models import _session

            _model["session"] = _session(ARTIFACTS / ONNX_FILE, threads=2)
            head = np.load(ARTIFACTS / HEAD_FILE)
            _model.update({k: head[k].astype(np.float32) for k in head.files})
    return _model


def extract(rgb: np.ndarray) -> Keypoints:
    """ALIKED-t16's keypoints of an RGB image at the backbone resolution (480 x 640 uint8)."""
    m = _loaded()
    image = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
    scores, *branches = m["session"].run(None, {"image": image})
    xy = detect(scores[0, 0])
    if not len(xy):
        return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, KEYPOINT_KINDS["aliked"]), np.uint8))
    desc = describe(xy, [b[0] for b in branches], m)
    return Keypoints(xy.astype(np.float32), np.clip(np.rint(desc * 127.5 + 127.5), 0, 255).astype(np.uint8))


def _max5(a: np.ndarray) -> np.ndarray:
    """max_pool2d(kernel 5, stride 1, padding 2): OpenCV's dilation leaves out what lies outside."""
    return cv2.dilate(a, np.ones((2 * NMS_RADIUS + 1,) * 2, np.uint8))


def detect(scores: np.ndarray, max_keypoints: int = MAX_KEYPOINTS) -> np.ndarray:
    """The authors' DKD: local maxima that survive two rounds of suppression within 2 px, above 0.2
    (above the map's mean where none is), the ``max_keypoints`` best, each moved by the soft-argmax of
    its 5x5 scores. Pixels (n, 2) float64, x then y."""
    r = NMS_RADIUS
    scores = np.ascontiguousarray(scores, np.float32)
    keep = scores == _max5(scores)
    for _ in range(2):
        suppressed = _max5(keep.astype(np.float32)) > 0
        rest = np.where(suppressed, 0, scores).astype(np.float32)
        keep |= (rest == _max5(rest)) & ~suppressed
    nms = np.where(keep, scores, 0)
    nms[:r], nms[-r:], nms[:, :r], nms[:, -r:] = 0, 0, 0, 0
    mask = nms > SCORE_THRESHOLD
    if not mask.any():
        mask = nms > scores.mean()
    idx = np.flatnonzero(mask)
    flat = scores.reshape(-1)
    if len(idx) > max_keypoints:
        idx = idx[np.argsort(-flat[idx], kind="stable")[:max_keypoints]]
    if not len(idx):
        return np.zeros((0, 2))
    h, w = scores.shape
    y, x = np.divmod(idx, w)
    d = np.arange(-r, r + 1)
    patch = scores[y[:, None, None] + d[None, :, None], x[:, None, None] + d[None, None, :]].reshape(len(idx), -1)
    e = np.exp((patch - patch.max(axis=1, keepdims=True)) / TEMPERATURE)
    e /= e.sum(axis=1, keepdims=True)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    return np.stack([x + e @ dx.reshape(-1), y + e @ dy.reshape(-1)], axis=1)


def _selu(x: np.ndarray) -> np.ndarray:
    return _SELU_SCALE * np.where(x > 0, x, _SELU_ALPHA * np.expm1(np.minimum(x, 0)))


def _upsampled(branch: np.ndarray, ys: np.ndarray, xs: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``branch`` (h, w, c), contiguous, bilinearly upsampled to ``hw`` (align_corners, as the authors'
    nn.Upsample), read at the integer pixels ``ys``, ``xs`` only: (n, c)."""
    h, w, c = branch.shape
    sy, sx = ys * ((h - 1) / (hw[0] - 1)), xs * ((w - 1) / (hw[1] - 1))
    y0, x0 = np.minimum(sy.astype(np.int64), h - 2), np.minimum(sx.astype(np.int64), w - 2)
    fy, fx = (sy - y0).astype(np.float32)[:, None], (sx - x0).astype(np.float32)[:, None]
    flat = branch.reshape(-1, c)
    i = y0 * w + x0
    # np.take, not flat[i]: the same rows, a fifth of the time (numpy's fancy indexing of rows is the
    # slow general path); this gather of a query's 70 000-odd sampled pixels was most of the head's time
    a, b = np.take(flat, i, axis=0), np.take(flat, i + 1, axis=0)
    top = a + (b - a) * fx
    a, b = np.take(flat, i + w, axis=0), np.take(flat, i + w + 1, axis=0)
    bottom = a + (b - a) * fx
    return top + (bottom - top) * fy


def _features(branches: list[np.ndarray], pixels: np.ndarray) -> np.ndarray:
    """The authors' unit full-resolution feature map (the four branches upsampled, concatenated and
    L2-normalised) at the flat pixel indices ``pixels``, each computed once: (n, 64), float32.
    ``branches[0]`` is (c, H, W) as the network returns it; the coarser ones (h, w, c)."""
    unique, back = np.unique(pixels, return_inverse=True)
    g1 = branches[0]
    hw = g1.shape[1:]
    ys, xs = np.divmod(unique, hw[1])
    parts = [g1.reshape(g1.shape[0], -1)[:, unique].T] + [_upsampled(b, ys, xs, hw) for b in branches[1:]]
    f = np.concatenate(parts, axis=1)
    f /= np.maximum(np.sqrt(np.einsum("ij,ij->i", f, f)), 1e-12)[:, None]
    return np.take(f, back.reshape(-1), axis=0)


HEAD_SPLIT_FROM = 512
"""From this many keypoints the descriptor head runs in two halves at once, one on a thread of its own
(its numpy steps on large arrays release the GIL): during an extraction the calling thread waits for
it alone (a query's whole wait on its keypoints, docs/benchmarks.md), so the second core was idle.
Each keypoint's descriptor is computed from its own pixels, so the halves give the one thread's
descriptors but for float32 rounding (BLAS sums a half's rows in another order: 7e-7 at most, and 1 of
670 000 stored values one step apart; docs/results/aliked-head-halves.txt), the same for a given image."""
_HEAD_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="aliked-head")


def describe(xy: np.ndarray, branches: list[np.ndarray], w: dict) -> np.ndarray:
    """The authors' SDDH at keypoints ``xy`` (n, 2): 16 offsets predicted from the 3x3 features at each,
    the features sampled there bilinearly (zero outside the image), mixed by 16 learned matrices;
    unit descriptors (n, 64)."""
    levels = head_levels(branches)
    if len(xy) < HEAD_SPLIT_FROM:
        return _describe(xy, levels, w)
    half = len(xy) // 2
    second = _HEAD_POOL.submit(_describe, xy[half:], levels, w)
    return np.concatenate([_describe(xy[:half], levels, w), second.result()])


def head_levels(branches: list[np.ndarray]) -> list[np.ndarray]:
    """The levels the head reads: the full-resolution branch as it is (c, H, W), the coarser ones made
    contiguous channel-last (h, w, c), once for both halves."""
    return [branches[0], *(np.ascontiguousarray(b.transpose(1, 2, 0)) for b in branches[1:])]


def _describe(xy: np.ndarray, levels: list[np.ndarray], w: dict) -> np.ndarray:
    """:func:`describe` on one set of keypoints; ``levels``: :func:`head_levels`."""
    h, wd = levels[0].shape[1:]
    n = len(xy)
    corner_x = np.clip(xy[:, 0].astype(np.int64) - 1, 0, wd - 1 - PATCH)
    corner_y = np.clip(xy[:, 1].astype(np.int64) - 1, 0, h - 1 - PATCH)
    d = np.arange(PATCH)
    py = (corner_y[:, None, None] + d[None, :, None]).repeat(PATCH, axis=2)
    px = (corner_x[:, None, None] + d[None, None, :]).repeat(PATCH, axis=1)
    # every pixel the head reads, made once: the patches', then the four neighbours of each sample
    patch = _features(levels, (py * wd + px).reshape(-1)).reshape(n, PATCH * PATCH * FEATURES)
    hidden = _selu(patch @ w["offset0"] + w["offset0_bias"])
    offset = np.clip(hidden @ w["offset1"] + w["offset1_bias"], -max(h, wd) / 4, max(h, wd) / 4)
    pos = xy[:, None, :] + offset.reshape(n, 2, POSITIONS).transpose(0, 2, 1)         # (n, M, 2)
    x0, y0 = np.floor(pos[..., 0]).astype(np.int64), np.floor(pos[..., 1]).astype(np.int64)
    corners = [(y0 + oy, x0 + ox) for oy in (0, 1) for ox in (0, 1)]
    flat = np.stack([np.clip(cy, 0, h - 1) * wd + np.clip(cx, 0, wd - 1) for cy, cx in corners])
    f = _features(levels, flat.reshape(-1)).reshape(4, n, POSITIONS, -1)
    sampled = 0.0
    for (cy, cx), fc in zip(corners, f):
        weight = (1 - np.abs(pos[..., 0] - cx)) * (1 - np.abs(pos[..., 1] - cy))
        inside = (cx >= 0) & (cx < wd) & (cy >= 0) & (cy < h)
        sampled = sampled + fc * (weight * inside).astype(np.float32)[..., None]
    mixed = _selu(sampled @ w["sf"].T)                                                 # (n, M, 64)
    desc = np.einsum("nmc,mcd->nd", mixed, w["agg"], optimize=True)
    return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
