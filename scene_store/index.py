"""Retrieval index over a scene's global descriptors (FAISS, inner product on unit vectors).

``spec`` is a FAISS ``index_factory`` string, so the index type is a setting: ``"Flat"`` (exact,
right for the hundreds of frames of a room) or e.g. ``"HNSW32"`` / ``"IVF256,PQ64"`` for very large
scenes. Frame ids travel inside the index (IndexIDMap2), so a persisted index is self-describing and
the store can check it against its database and rebuild it if they disagree.
"""
from __future__ import annotations

import os
from pathlib import Path

import faiss
import numpy as np


def build_index(descriptors: np.ndarray, ids: np.ndarray, spec: str = "Flat") -> faiss.Index:
    d = descriptors.shape[1]
    x = np.ascontiguousarray(descriptors, np.float32)
    index = faiss.IndexIDMap2(faiss.index_factory(d, spec, faiss.METRIC_INNER_PRODUCT))
    if not index.is_trained:
        try:
            index.train(x)
        except RuntimeError:   # too few frames to train e.g. IVF: exact search until there are enough
            index = faiss.IndexIDMap2(faiss.index_factory(d, "Flat", faiss.METRIC_INNER_PRODUCT))
    if len(x):
        index.add_with_ids(x, np.ascontiguousarray(ids, np.int64))
    return index


def index_ids(index: faiss.Index) -> np.ndarray:
    return faiss.vector_to_array(faiss.downcast_index(index).id_map).astype(np.int64)


def search(index: faiss.Index, query: np.ndarray, n: int) -> list[tuple[int, float]]:
    """The ``n`` nearest frames as (frame id, cosine similarity), best first."""
    if index.ntotal == 0:
        return []
    scores, ids = index.search(np.ascontiguousarray(query[None], np.float32), min(n, index.ntotal))
    return [(int(i), float(s)) for i, s in zip(ids[0], scores[0]) if i >= 0]


def save_index(index: faiss.Index, path: Path) -> None:
    """Atomic: write a temp file beside the target, fsync, rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    faiss.write_index(index, str(tmp))
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_index(path: Path) -> faiss.Index:
    return faiss.read_index(str(path))
