"""Before/after speed in ONE process: a baseline revision's dense stage and runtime settings against the
working tree's, alternating per query on the same registered scene; medians of every stage.

Usage (a store kept by ``python -m evaluation.bench ... --store-dir STORE``)::

    python -m evaluation.speed_ab ../shared/data/7scenes_redkitchen --store STORE \\
        --rgb-intrinsics 525,525,320,240 --baseline 3a6e128 --queries 12

On a shared machine two benchmark runs minutes apart see different loads (this one's load average
went from 4 to 11 within the hour); alternating the two versions query by query in one process
gives both the same load, so their ratio means something when their absolute times do not.

The baseline is ``pipeline/correlation.py`` and ``pipeline/dense.py`` as of ``--baseline`` (read
with ``git show``, imported under other names, its relative imports pointed at this tree's
``pipeline``), run with that revision's onnxruntime options (``--baseline-spinning``: worker threads
spin between runs, the default before this branch) and its OpenBLAS and FAISS (OpenMP) threads
(``--baseline-threads``; one each in the working tree's arm).
Everything else (backbone, retrieval, PnP, refinement) is this tree's code in both arms.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
import types
from collections.abc import Sequence
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STAGES = ("backbone", "retrieval", "covisible_retrieval", "matching", "correlation", "heads", "pnp", "refine", "query")


def baseline_regress(rev: str):
    """``pipeline.dense.regress`` as of ``rev``, with that revision's correlation module."""
    mods = {}
    for name in ("correlation", "dense"):
        src = subprocess.run(["git", "show", f"{rev}:pipeline/{name}.py"], cwd=REPO, check=True,
                             capture_output=True, text=True).stdout
        src = src.replace("from .correlation import", "from baseline_correlation import")
        src = re.sub(r"from \.(\w+) import", r"from pipeline.\1 import", src)
        mod = types.ModuleType(f"baseline_{name}")
        sys.modules[mod.__name__] = mod
        exec(compile(src, f"{rev}:pipeline/{name}.py", "exec"), mod.__dict__)
        mods[name] = mod
    return mods["dense"].regress


def _spinning_session(path, threads):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run(data_dir: Path, store_dir: Path, rgb_k, rev: str, n_queries: int, methods: Sequence[str],
        spinning: bool, threads: int, rounds: int = 2) -> dict:
    import faiss
    from threadpoolctl import threadpool_limits

    from pipeline import localize as pl
    from pipeline import models as pm
    from pipeline.dense import regress
    from pipeline.frames import decode_image
    from scene_store.layouts import read_layout
    from scene_store.store import SceneStore

    from .bench import load_split

    store = SceneStore(store_dir)
    scene = next(s.id for s in store.list_scenes() if s.frames)
    layout = read_layout(data_dir)
    _, queries = load_split(data_dir / "split.json")
    names = queries[::max(1, len(queries) // n_queries)][:n_queries]
    index = {n: i for i, n in enumerate(layout.frames.names)}
    images = [decode_image(layout.frames[index[n]].image) for n in names]
    after = pm.load_models()
    if spinning:
        own, pm._session = pm._session, _spinning_session
        try:
            before = pm.load_models()
        finally:
            pm._session = own
    else:
        before = pm.load_models()
    arms = {"before": (before, threads, baseline_regress(rev)), "after": (after, 1, regress)}
    rows: dict = {}
    try:
        for r in range(rounds):
            for qi, rgb in enumerate(images):
                for arm in (("before", "after") if (r + qi) % 2 == 0 else ("after", "before")):
                    models, n_threads, fn = arms[arm]
                    pl.regress = fn                         # the dense stage of this arm, first estimate included
                    faiss.omp_set_num_threads(n_threads)
                    with threadpool_limits(n_threads, user_api="blas"):
                        for m in methods:
                            t = time.perf_counter()
                            res = pl.localize(rgb, rgb_k or layout.intrinsics, store, scene, models, m)
                            rec = {k: v for k, v in res.timings_ms.items() if k != "total"}
                            rec["query"] = 1e3 * (time.perf_counter() - t)
                            rows.setdefault((arm, m), []).append(rec)
    finally:
        pl.regress = regress
        faiss.omp_set_num_threads(1)
    return {f"{arm}|{m}": {s: float(np.median([x[s] for x in v if s in x])) for s in STAGES if any(s in x for x in v)}
            for (arm, m), v in rows.items()}


def format_ab(medians: dict, methods: Sequence[str]) -> str:
    lines = ["| stage (ms, p50) | " + " | ".join(f"{m} before | {m} after | ratio" for m in methods) + " |",
             "|---|" + "---|---|---|" * len(methods)]
    for s in STAGES:
        cells = []
        for m in methods:
            b, a = medians[f"before|{m}"].get(s), medians[f"after|{m}"].get(s)
            cells += ["-", "-", "-"] if b is None or a is None else [f"{b:.0f}", f"{a:.0f}", f"{b / max(a, 1e-9):.2f}x"]
        if any(c != "-" for c in cells):
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
    if "sparse" in methods:
        for arm in ("before", "after"):
            sp = medians[f"{arm}|sparse"]["query"]
            lines.append(f"{arm}: " + ", ".join(f"{m}/sparse {medians[f'{arm}|{m}']['query'] / sp:.2f}" for m in methods
                                                if m != "sparse"))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.speed_ab", description=__doc__.split("\n\n")[0])
    p.add_argument("data_dir", type=Path)
    p.add_argument("--store", type=Path, required=True, help="a store with the scene registered")
    p.add_argument("--rgb-intrinsics", metavar="FX,FY,CX,CY")
    p.add_argument("--baseline", required=True, help="git revision of the baseline's dense stage")
    p.add_argument("--baseline-spinning", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--baseline-threads", type=int, default=2, help="OpenBLAS and FAISS threads of the baseline arm")
    p.add_argument("--methods", default="sparse,top1,dsm")
    p.add_argument("--queries", type=int, default=12)
    args = p.parse_args(argv)
    from .bench import parse_intrinsics

    methods = [m for m in args.methods.split(",") if m]
    medians = run(args.data_dir, args.store, parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics"), args.baseline,
                  args.queries, methods, args.baseline_spinning, args.baseline_threads)
    print(format_ab(medians, methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
