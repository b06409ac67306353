"""Evaluation: the scoring (:mod:`evaluation.metrics`, written once) and the benchmark
(:mod:`evaluation.bench`, ``python -m evaluation.bench DATA_DIR ...``).

The protocol is the one in ``shared/data/README.md``: translation error = camera-centre distance,
rotation error = angle of R_est R_true^T, a query without a pose counts as an infinite error.
"""
from .metrics import (COORD_THRESHOLDS_M, POSE_THRESHOLDS, coordinate_accuracy, format_table,
                      share_within, summarize)

__all__ = ["COORD_THRESHOLDS_M", "POSE_THRESHOLDS", "coordinate_accuracy", "format_table", "share_within",
           "summarize"]
