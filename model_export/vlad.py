"""Learn the 64-word VLAD codebook used for retrieval, from frames of the *trainable* scenes only.

    python -m model_export.vlad --out model_export/artifacts/vlad_codebook.npy

Spherical k-means (FAISS) over XFeat's 1/8 descriptors; seeded, so the codebook is reproducible.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def train_codebook(descriptors: np.ndarray, words: int = 64, seed: int = 0) -> np.ndarray:
    import faiss

    km = faiss.Kmeans(descriptors.shape[1], words, niter=30, spherical=True, seed=seed, verbose=False)
    km.train(np.ascontiguousarray(descriptors, np.float32))
    c = km.centroids
    return (c / np.linalg.norm(c, axis=1, keepdims=True)).astype(np.float32)


def main(argv=None):
    import cv2
    import onnxruntime as ort

    from model_export import ARTIFACTS
    from pipeline.features import INPUT_HW
    from model_export.datasets import trainable_image_paths

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ARTIFACTS / "vlad_codebook.npy")
    ap.add_argument("--per-image", type=int, default=400)
    args = ap.parse_args(argv)
    sess = ort.InferenceSession(str(ARTIFACTS / "xfeat.onnx"), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    chunks = []
    for path in trainable_image_paths():
        rgb = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        g = cv2.resize(rgb, INPUT_HW[::-1], interpolation=cv2.INTER_AREA).astype(np.float32) / 255
        d = sess.run(None, {"gray": g[None, None]})[0][0].reshape(64, -1).T
        chunks.append(d[rng.choice(len(d), args.per_image, replace=False)])
    desc = np.concatenate(chunks)
    np.save(args.out, train_codebook(desc))
    print(f"codebook from {len(chunks)} images, {len(desc)} descriptors -> {args.out}")


if __name__ == "__main__":
    main()
