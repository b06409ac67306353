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
    heads: Heads | None        # None when no trained heads ship: method=dsm then answers 409
    manifest: dict
    fine: FineMatcher | None = None   # XFeat's fine matcher (pipeline/refine.py); cell-level without it


def _session(path: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def load_models(artifacts: Path = ARTIFACTS, threads: int = 2) -> Models:
    artifacts = Path(artifacts)
    manifest_path = artifacts / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    backbone = Backbone(_session(artifacts / "xfeat.onnx", threads), np.load(artifacts / "vlad_codebook.npy"))
    coord_files = [artifacts / f"coords_l{level}.onnx" for level in range(len(STRIDES))]
    heads = None
    if all(p.exists() for p in coord_files) and (artifacts / "conf.onnx").exists():
        heads = Heads([_session(p, threads) for p in coord_files], _session(artifacts / "conf.onnx", threads))
    fine_path = artifacts / "fine.onnx"
    fine = FineMatcher(_session(fine_path, threads)) if fine_path.exists() else None
    return Models(backbone, heads, manifest, fine)
