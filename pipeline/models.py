"""Loading the exported models (ONNX files in ``model_export/artifacts``) into onnxruntime, once."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export import ARTIFACTS   # the one definition; importing model_export does not import torch

from .features import STRIDES, Backbone
from .heads import Heads
from .refine import FineMatcher


@dataclass
class Models:
    backbone: Backbone
    # The backbone again, on one onnxruntime thread, for registration (frames uploaded or imported):
    # the same features to the bit, with less CPU where SIFT's threads run beside it. The registration
    # is CPU-bound on two cores, and two intra-op threads there only compete with SIFT's: kitchen map,
    # 200 frames, alternating in one process, the frames' phase 8 of 10 rounds faster, its median
    # 1.16x and 1.08x in two runs (docs/results/registration-backbone-one-thread.txt). A query keeps
    # the two-thread one (one thread there gained within noise: docs/history/speed.md).
    register_backbone: Backbone
    heads: Heads | None        # None when no trained heads ship: method=dsm then answers 409
    manifest: dict
    fine: FineMatcher | None = None   # XFeat's fine matcher (pipeline/refine.py), int8; cell-level without it
    fine_float: FineMatcher | None = None   # the same in float32, which the int8 one is checked against

    def fine_matcher(self, int8: bool = True) -> FineMatcher | None:
        """The fine matcher a query runs (``MethodConfig.refine_int8``): the one asked for, or the other
        where only that ships (an export folder made before the int8 one existed)."""
        return (self.fine or self.fine_float) if int8 else (self.fine_float or self.fine)


def _session(path: Path, threads: int):
    """An onnxruntime session whose worker threads sleep between runs instead of spinning: a query
    alternates short model runs with numpy and poselib work, and on 2 cores the spinning threads
    took the CPU from that work (a kitchen dsm query 2.0x slower, every stage, in an A/B in one
    process: docs/history/speed.md)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def single_threaded_libraries() -> None:
    """One OpenBLAS thread and one FAISS (OpenMP) thread for the whole process. The pipeline's matrix
    products are small (the largest, 300 x 64 x 1500, takes 0.3 ms on one core), the correlation
    stage runs its own parallel blocks (pipeline/correlation.py) and a retrieval is one query
    vector: extra threads there only wait for each other, and on 2 shared cores the wait is long
    (a 0.3 ms product took 15-20 ms with two BLAS threads; a FAISS search of 200 frames 10-20 ms
    with two OpenMP threads, 0.1 ms with one)."""
    import faiss
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
    faiss.omp_set_num_threads(1)


def load_backbone(artifacts: Path = ARTIFACTS, threads: int = 2) -> Backbone:
    """The backbone alone, leaving the process's BLAS and FAISS threads as they are: what training needs
    (``model_export.train``), which runs no retrieval and wants its cores for torch."""
    artifacts = Path(artifacts)
    return Backbone(_session(artifacts / "xfeat.onnx", threads), np.load(artifacts / "vlad_codebook.npy"))


def load_models(artifacts: Path = ARTIFACTS, threads: int = 2) -> Models:
    single_threaded_libraries()
    artifacts = Path(artifacts)
    manifest_path = artifacts / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    backbone = load_backbone(artifacts, threads)
    register_backbone = Backbone(_session(artifacts / "xfeat.onnx", 1), backbone.codebook)
    coord_files = [artifacts / f"coords_l{level}.onnx" for level in range(len(STRIDES))]
    heads = None
    if all(p.exists() for p in coord_files) and (artifacts / "conf.onnx").exists():
        heads = Heads([_session(p, threads) for p in coord_files], _session(artifacts / "conf.onnx", threads))
    fine, fine_float = (FineMatcher(_session(artifacts / name, threads)) if (artifacts / name).exists() else None
                        for name in ("fine_int8.onnx", "fine.onnx"))
    return Models(backbone, register_backbone, heads, manifest, fine, fine_float)
