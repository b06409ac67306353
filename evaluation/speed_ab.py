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
packages), run with that revision's onnxruntime options (``--baseline-spinning``: worker threads
spin between runs, the default before this branch) and its OpenBLAS and FAISS (OpenMP) threads
(``--baseline-threads``; one each in the working tree's arm). ``--baseline-sparse`` adds that
revision's disc matching (``pipeline/sparse.py``: ``disc_matches``, ``pairs_within`` and
``ProjectionMatcher``, or for a revision without it each matching by its ``matches_by_projection``) and
``--baseline-store`` its SQLite connections (``scene_store/embedded.py``: ``SqliteMetadata._db``),
``--baseline-pose`` its order of the dense pose's steps (``pipeline/localize.py``: ``_dense_pose``, with
the helpers it calls as of that revision), ``--baseline-refine`` its sub-cell refinement and
coordinate-map rematch (``pipeline/refine.py``, ``pipeline/posed_map.py``). Everything else (backbone,
retrieval, PnP, the keypoints) is this tree's code in both arms.
``--pose-only`` times what a request without ``return_coordinates`` waits for (the benchmark's p50),
and the table then says how many queries got the same pose in both arms, to the bit and within 1 nm.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
import types
from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np

from .paired import median_difference

REPO = Path(__file__).resolve().parents[1]
STAGES = ("backbone", "retrieval", "covisible_retrieval", "matching", "correlation", "heads", "pnp", "refine", "query")


def baseline_module(rev: str, path: str) -> types.ModuleType:
    """``path`` (e.g. ``pipeline/dense.py``) as of ``rev``, imported as ``baseline_<name>``; its relative
    imports point at this tree's package, but at the modules already imported from ``rev`` (dense's
    correlation)."""
    package, name = Path(path).parent.name, Path(path).stem
    src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=REPO, check=True, capture_output=True, text=True).stdout
    src = re.sub(r"from \.(\w+) import",
                 lambda m: f"from baseline_{m[1]} import" if f"baseline_{m[1]}" in sys.modules
                 else f"from {package}.{m[1]} import", src)
    src = src.replace("from . import", f"from {package} import")
    mod = types.ModuleType(f"baseline_{name}")
    sys.modules[mod.__name__] = mod
    exec(compile(src, f"{rev}:{path}", "exec"), mod.__dict__)
    return mod


def baseline_regress(rev: str):
    """``pipeline.dense.regress`` as of ``rev``, with that revision's correlation module."""
    baseline_module(rev, "pipeline/correlation.py")
    return baseline_module(rev, "pipeline/dense.py").regress


def _sparse_swaps(rev: str) -> list:
    from pipeline import sparse

    old = baseline_module(rev, "pipeline/sparse.py")
    matcher = getattr(old, "ProjectionMatcher", None) or _matching_afresh(old.matches_by_projection)
    return [(sparse, "disc_matches", old.disc_matches), (sparse, "pairs_within", old.pairs_within),
            (sparse, "ProjectionMatcher", matcher)]


def _store_swaps(rev: str) -> list:
    from scene_store.embedded import SqliteMetadata

    return [(SqliteMetadata, "_db", baseline_module(rev, "scene_store/embedded.py").SqliteMetadata._db)]


def _pose_swaps(rev: str) -> list:
    from pipeline import localize

    return [(localize, "_dense_pose", baseline_module(rev, "pipeline/localize.py")._dense_pose)]


def _refine_swaps(rev: str) -> list:       # localize calls them as refine.correspondences and posed_map.rematch
    from pipeline import localize

    return [(localize, "refine", baseline_module(rev, "pipeline/refine.py")),
            (localize, "posed_map", baseline_module(rev, "pipeline/posed_map.py"))]


PARTS = {
    "sparse": _sparse_swaps,    # pipeline/sparse.py: disc_matches, pairs_within, ProjectionMatcher
    "store": _store_swaps,      # scene_store/embedded.py: SqliteMetadata._db, its SQLite connections
    "pose": _pose_swaps,        # pipeline/localize.py: _dense_pose, the order of the dense pose's steps
    "refine": _refine_swaps,    # pipeline/refine.py and pipeline/posed_map.py
}
"""What the baseline arm may take from its revision besides the dense stage, by name, in the order
they are swapped in (``--baseline-sparse``, ``--baseline-store``, ``--baseline-pose``, ``--baseline-refine``)."""


def baseline_swaps(rev: str, parts: Collection[str] = ()) -> list[tuple[object, str, object]]:
    """(owner, attribute, the baseline's value) for everything the baseline arm takes from ``rev``: the
    dense stage always, and each of :data:`PARTS` named in ``parts``."""
    from pipeline import localize

    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"unknown baseline parts {sorted(unknown)}; known: {', '.join(PARTS)}")
    swaps = [(localize, "regress", baseline_regress(rev))]      # the dense stage, first estimate included
    for name, make in PARTS.items():
        if name in parts:
            swaps += make(rev)
    return swaps


def _matching_afresh(matches_by_projection):
    """A baseline from before ``ProjectionMatcher`` behind its interface: every matching by projection
    made afresh by the baseline's own function, as that revision made it."""
    class Afresh:
        def __init__(self, kp, views, k):
            self.kp, self.views, self.k = kp, views, k

        def match(self, pose_c2w, radius_px, ratio=0.9):
            return matches_by_projection(self.kp, self.views, pose_c2w, self.k, radius_px, ratio)

    Afresh.__module__ = matches_by_projection.__module__
    return Afresh


def _spinning_session(path, threads):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run(data_dir: Path, store_dir: Path, rgb_k, rev: str, n_queries: int, methods: Sequence[str],
        spinning: bool, threads: int, rounds: int = 2, parts: Collection[str] = (),
        pose_only: bool = False, split: Path | None = None) -> dict:
    import faiss
    from threadpoolctl import threadpool_limits

    from pipeline import localize as pl
    from pipeline import models as pm
    from pipeline.frames import decode_image
    from scene_store.layouts import read_layout
    from scene_store.store import SceneStore

    from .bench import load_split

    store = SceneStore(store_dir)
    scene = next(s.id for s in store.list_scenes() if s.frames)
    layout = read_layout(data_dir)
    _, queries = load_split(split or data_dir / "split.json")
    names = queries if n_queries <= 0 else queries[::max(1, len(queries) // n_queries)][:n_queries]
    index = {n: i for i, n in enumerate(layout.frames.names)}
    images = [decode_image(layout.frames[index[n]].image) for n in names]
    after = pm.load_models()
    if spinning:
        own, pm._session = pm._session, _spinning_session
        try:
            before = pm.load_models()
        finally:
            pm._session = own
    else:       # the same onnxruntime sessions in both arms: two loads of one model read 42 against 45 ms
        before = after
    swaps = baseline_swaps(rev, parts)
    own = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in swaps]
    arms = {"before": (before, threads, swaps), "after": (after, 1, own)}
    rows: dict = {}
    poses: dict = {}
    try:
        for r in range(rounds):
            for qi, rgb in enumerate(images):
                for arm in (("before", "after") if (r + qi) % 2 == 0 else ("after", "before")):
                    models, n_threads, values = arms[arm]
                    for owner, attr, value in values:
                        setattr(owner, attr, value)
                    faiss.omp_set_num_threads(n_threads)
                    with threadpool_limits(n_threads, user_api="blas"):
                        for m in methods:
                            t = time.perf_counter()
                            res = pl.localize(rgb, rgb_k or layout.intrinsics, store, scene, models, m,
                                              coordinate_map=not pose_only)
                            rec = {k: v for k, v in res.timings_ms.items() if k != "total"}
                            rec["query"] = 1e3 * (time.perf_counter() - t)
                            rows.setdefault((arm, m), []).append(rec)
                            poses.setdefault((m, r, qi), {})[arm] = res.pose_c2w
    finally:
        for owner, attr, value in own:
            setattr(owner, attr, value)
        faiss.omp_set_num_threads(1)
    out = {f"{arm}|{m}": {s: float(np.median([x[s] for x in v if s in x])) for s in STAGES if any(s in x for x in v)}
           for (arm, m), v in rows.items()}
    for m in methods:
        pairs = [v for (mm, _, _), v in poses.items() if mm == m]
        out[f"same|{m}"] = sum(_same(v["before"], v["after"]) for v in pairs) / len(pairs)
        out[f"close|{m}"] = sum(_same(v["before"], v["after"], CLOSE) for v in pairs) / len(pairs)
        out[f"paired|{m}"] = paired_difference(rows[("before", m)], rows[("after", m)])
    return out


def paired_difference(before: list[dict], after: list[dict]) -> float:
    """The median over queries of after's query time less before's (ms), the two lists in the order the
    queries ran (each query's two arms back to back). Why beside the arms' medians: those move with
    the machine's state from one query to the next (the same `sparse` code 139 and 150 ms in one
    run's two arms), while a query's two arms ran seconds apart."""
    if len(before) != len(after):
        raise ValueError(f"{len(before)} queries before against {len(after)} after: not paired")
    return median_difference([a["query"] for a in after], [b["query"] for b in before])


CLOSE = 1e-9
"""Poses whose every entry agrees within this (metres; radians, near enough) count as "within 1 nm": a
float64 rounding apart. Two runs of the same code gave TUM queries poses that far apart, until a pose
stopped depending on which thread finished first (docs/history/speed.md, "The dense path's release");
a change that reorders a sum may still."""


def _same(a, b, tol: float = 0.0) -> bool:
    return (a is None and b is None) or (a is not None and b is not None
                                         and (np.array_equal(a, b) if tol == 0 else np.abs(a - b).max() <= tol))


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
    if all(f"same|{m}" in medians for m in methods):
        lines.append("same pose in both arms, to the bit: " + ", ".join(f"{m} {100 * medians[f'same|{m}']:.0f} %"
                                                                      for m in methods))
    if all(f"close|{m}" in medians for m in methods):
        lines.append("within 1 nm: " + ", ".join(f"{m} {100 * medians[f'close|{m}']:.0f} %" for m in methods))
    if all(f"paired|{m}" in medians for m in methods):
        lines.append("query, after less before, the median of the paired differences: "
                     + ", ".join(f"{m} {medians[f'paired|{m}']:+.1f} ms" for m in methods))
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
    p.add_argument("--queries", type=int, default=12, help="spread over the split's queries; 0: every one")
    p.add_argument("--rounds", type=int, default=2, help="passes over the queries")
    p.add_argument("--split", type=Path, help="split file (default: DATA_DIR/split.json)")
    p.add_argument("--baseline-sparse", action="store_true", help="the baseline's disc matching too (pipeline/sparse.py)")
    p.add_argument("--baseline-store", action="store_true",
                   help="the baseline's SQLite connections too (scene_store/embedded.py)")
    p.add_argument("--baseline-pose", action="store_true",
                   help="the baseline's order of the dense pose's steps too (pipeline/localize.py: _dense_pose)")
    p.add_argument("--baseline-refine", action="store_true",
                   help="the baseline's sub-cell refinement and coordinate-map rematch too (pipeline/refine.py, "
                        "pipeline/posed_map.py)")
    p.add_argument("--pose-only", action="store_true", help="no coordinate map: the pose's latency, as the benchmark's")
    args = p.parse_args(argv)
    from .bench import parse_intrinsics

    methods = [m for m in args.methods.split(",") if m]
    parts = {name for name in PARTS if getattr(args, f"baseline_{name}")}
    medians = run(args.data_dir, args.store, parse_intrinsics(args.rgb_intrinsics, "--rgb-intrinsics"), args.baseline,
                  args.queries, methods, args.baseline_spinning, args.baseline_threads, args.rounds, parts,
                  args.pose_only, args.split)
    print(format_ab(medians, methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
