"""Reading a saved run (``dsmloc bench --json``): the one place that knows where a run may be kept.

Why gzip: every kitchen run's JSON is 1-2 MB, one per release and study, and the tracked tree has to
stay within what the device tool carries (64 MiB). Runs that no longer stand on the front page are
kept as ``x.json.gz`` beside the others; the docs and the tools name them ``x.json`` still, and
:func:`read_result` finds either.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path


def read_result(path: Path | str) -> dict:
    """The run saved at ``path``, or at ``path`` + ``.gz`` where only that exists (an older run)."""
    path = Path(path)
    packed = path.with_name(path.name + ".gz")
    if not path.exists() and packed.exists():
        path = packed
    if path.suffix == ".gz":
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    return json.loads(path.read_text())
