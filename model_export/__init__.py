"""PyTorch side of dsmloc: network definitions, training and ONNX export.

Only this package imports torch. It ships the exported artefacts in ``model_export/artifacts``
(ONNX files, head checkpoint, VLAD codebook, manifest); the server reads those files and never
needs PyTorch. Importing this package itself is torch-free so the artefact path resolves anywhere.
"""
from pathlib import Path

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
