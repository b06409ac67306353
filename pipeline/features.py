"""Backbone stage: an image becomes a coarse-to-fine feature pyramid and a global descriptor.

The ONNX backbone (XFeat, see ``model_export/backbone.py``) gives 64-d L2-normalised descriptors at
1/8 of its fixed 480x640 input. Coarser levels (1/16, 1/32) are made by average-pooling that map and
re-normalising: on our data pooled 1/8 features matched better at coarse levels than XFeat's own
deeper blocks (REFERENCE_NOTES), and one network pass serves all levels.

The global descriptor for retrieval is VLAD over the 1/8 descriptors with a fixed 64-word codebook
(``model_export/vlad.py``): on the kitchen it put a co-visible frame in the top 5 for 88 % of
queries against 74 % for a mean-pooled descriptor.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics

INPUT_HW = (480, 640)          # the backbone's fixed input (height, width)
STRIDES = (32, 16, 8)          # pyramid levels, coarse to fine
FEATURE_DIM = 64


@dataclass
class Pyramid:
    """Per-level L2-normalised features, coarse to fine: ``feats[l]`` is (h_l, w_l, 64) float32."""

    feats: list[np.ndarray]
    descriptor: np.ndarray      # (D,) float32, L2-normalised VLAD
    intrinsics: Intrinsics      # of the image at INPUT_HW (after resizing)


def to_model_resolution(rgb: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, Intrinsics]:
    """Resize an RGB image to the backbone's input and scale the intrinsics with it (x and y apart,
    so any aspect ratio stays a valid pinhole camera)."""
    h, w = rgb.shape[:2]
    th, tw = INPUT_HW
    if (h, w) == (th, tw):
        return rgb, k
    interp = cv2.INTER_AREA if (w > tw or h > th) else cv2.INTER_LINEAR
    return cv2.resize(rgb, (tw, th), interpolation=interp), k.scaled(tw / w, th / h)


def as_float32(feats: np.ndarray) -> np.ndarray:
    """Stored (float16) features as float32, the same values to the bit. Through OpenCV's conversion
    (a multiplication by 1.0, which every float16 value but a NaN's payload survives exactly:
    tests/test_correlation.py), since numpy converts float16 in software. A frame's 4 800 cells of
    1/8: 0.6-1.0 ms against 0.06 converted again and again in a loop; 0.7-1.5 against 0.2-0.7 where
    each conversion is of another frame, into fresh memory, as in a query (the coordinate map's ten
    frames, captured kitchen calls). Any shape; a float32 array comes back as it is."""
    feats = np.asarray(feats)
    if feats.dtype == np.float32:
        return feats
    if feats.dtype != np.float16 or feats.size == 0:
        return feats.astype(np.float32)
    flat = np.ascontiguousarray(feats).reshape(-1, feats.shape[-1] if feats.ndim > 1 else 1)
    return cv2.multiply(flat, 1.0, dtype=cv2.CV_32F).reshape(feats.shape)


def l2_normalise(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-8)


def pool2(x: np.ndarray) -> np.ndarray:
    """2x2 average pooling of an (h, w, c) map with even h, w."""
    h, w, c = x.shape
    return x.reshape(h // 2, 2, w // 2, 2, c).mean(axis=(1, 3))


def vlad(desc: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """VLAD of (n, d) unit descriptors over a (k, d) codebook: residual sums per word, intra-normalised,
    signed square root, L2 — the usual recipe that keeps bursty words from dominating. The residual
    sums are each word's descriptor sum less its count times the word, summed per run of the
    descriptors sorted by word: ``np.add.at`` over the 4 800 residuals took 7.5 of every backbone
    call's ms, this 2.4 (the same descriptor within 2e-8)."""
    assign = np.argmax(desc @ codebook.T, axis=1)
    k, d = codebook.shape
    order = np.argsort(assign, kind="stable")
    words = assign[order]
    starts = np.flatnonzero(np.r_[True, words[1:] != words[:-1]])
    counts = np.diff(np.r_[starts, len(words)])
    out = np.zeros((k, d), np.float32)
    out[words[starts]] = np.add.reduceat(desc[order], starts, axis=0) - counts[:, None] * codebook[words[starts]]
    out = l2_normalise(out, axis=1).reshape(-1)
    out = np.sign(out) * np.sqrt(np.abs(out))
    return l2_normalise(out).astype(np.float32)


class Backbone:
    """Runs the ONNX backbone; one instance per process, shared by every request."""

    def __init__(self, session, codebook: np.ndarray):
        self.session = session
        self.codebook = codebook.astype(np.float32)

    def __call__(self, rgb: np.ndarray, k: Intrinsics) -> Pyramid:
        rgb, k = to_model_resolution(rgb, k)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        desc = self.session.run(["descriptors"], {"gray": gray[None, None]})[0]
        fine = np.ascontiguousarray(desc[0].transpose(1, 2, 0))       # (60, 80, 64)
        levels = [fine]
        for _ in STRIDES[:-1]:
            levels.insert(0, l2_normalise(pool2(levels[0])))
        return Pyramid(levels, vlad(fine.reshape(-1, FEATURE_DIM), self.codebook), k)
