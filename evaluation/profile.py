"""The speed profile of a benchmark run: p50 / p90 of every pipeline stage and of the whole query, per
method, each method's ratio to ``sparse``, the query's CPU time (all threads, and the calling thread's
alone) and how many cores it kept busy, the registration rate and the process's peak RSS. The CPU rows
are a query's floors: on two cores no overlap makes it faster than half the CPU, nor than its calling
thread's sequential share.

The stage times are the ``timings_ms`` each :class:`pipeline.localize.LocalizeResult` records (so the
profile names whatever stages the pipeline has, in the order it runs them); the query time is the
benchmark's wall time of the ``localize`` call. Percentiles are over the queries that report a stage
(a query whose co-visible retrieval found no pose still has a backbone time), linear-interpolated as in
:func:`evaluation.metrics.summarize`.

``dsmloc bench ... --profile`` prints it after the accuracy table; ``python -m evaluation.profile
RUN.json`` prints it for a saved ``--json`` result (older results lack the peak RSS: ``-``).
Absolute milliseconds depend on the machine's load; the ratios within one run are what compare.
"""
from __future__ import annotations

import argparse
import resource
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .metrics import format_cell
from .results import read_result

BASELINE = "sparse"
QUERY = "query"         # the row of the pose's localize call (wall time, as the benchmark's latency: without the
                        # pipeline.localize.MAP_STAGES, which only a request for the coordinate map waits for)
CPU = "query CPU"       # the process's CPU time, every thread's, until the pose: with two cores, half of it is
                        # the query's floor, whatever overlaps
THREAD_CPU = "query CPU, calling thread"   # the part of it no other core can take: a floor of its own


def peak_rss_mb() -> float:
    """This process's peak resident set size so far, MiB (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def stage_percentiles(records: Sequence[dict]) -> dict[str, dict]:
    """``{stage: {"p50", "p90", "n"}}`` (ms) over one method's per-query records (``timings_ms`` and
    ``latency_ms`` as :func:`evaluation.bench.run_benchmark` writes them); stages in first-seen order,
    the pipeline's own ``total`` left out (the query row is the wall time around it), the query last."""
    samples: dict[str, list[float]] = {}
    for rec in records:
        for stage, ms in (rec.get("timings_ms") or {}).items():
            if stage != "total" and ms is not None:
                samples.setdefault(stage, []).append(float(ms))
    samples[QUERY] = [float(r["latency_ms"]) for r in records if r.get("latency_ms") is not None]
    samples[CPU] = [float(r["cpu_ms"]) for r in records if r.get("cpu_ms") is not None]   # (older results: none)
    samples[THREAD_CPU] = [float(r["thread_cpu_ms"]) for r in records if r.get("thread_cpu_ms") is not None]
    return {s: {"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)), "n": len(v)}
            for s, v in samples.items() if v}


def cores_busy(records: Sequence[dict]) -> float | None:
    """The median over queries of CPU time / wall time until the pose: how many cores a query keeps busy."""
    r = [q["cpu_ms"] / q["latency_ms"] for q in records if q.get("cpu_ms") is not None and q.get("latency_ms")]
    return float(np.median(r)) if r else None


def profile(result: dict) -> dict:
    """The profile of a benchmark result: ``{"methods": {method: {stage: {p50, p90, n}}}, "ratio_to_sparse":
    {method: {"p50", "p90"}} (of the query row; absent without a sparse run), "registration_frames_per_s",
    "peak_rss_mb"}``."""
    methods = [m for m in result["config"]["methods"] if "skipped" not in result["summary"].get(m, {})]
    records = {m: [q["methods"][m] for q in result["queries"] if m in q["methods"]] for m in methods}
    stages = {m: stage_percentiles(records[m]) for m in methods}
    out = {"methods": stages, "ratio_to_sparse": {}, "cores_busy": {m: cores_busy(records[m]) for m in methods},
           "registration_frames_per_s": (result.get("registration") or {}).get("frames_per_s"),
           "peak_rss_mb": result.get("peak_rss_mb")}
    base = stages.get(BASELINE, {}).get(QUERY)
    if base:
        for m in methods:
            q = stages[m].get(QUERY)
            if q:
                out["ratio_to_sparse"][m] = {p: q[p] / base[p] if base[p] else None for p in ("p50", "p90")}
    return out


def format_profile(result: dict) -> str:
    """A markdown table, one row per stage (in pipeline order, the query last), two
    columns (p50, p90 ms) per method; then the ratio to sparse, the registration rate and the peak RSS."""
    prof = profile(result)
    methods = list(prof["methods"])
    stages: list[str] = []      # the method with the most stages sets the order; others' extras follow
    for m in sorted(methods, key=lambda m: -len(prof["methods"][m])):
        stages += [s for s in prof["methods"][m] if s not in (QUERY, CPU, THREAD_CPU) and s not in stages]
    stages.append(QUERY)
    stages += [s for s in (CPU, THREAD_CPU) if any(s in prof["methods"][m] for m in methods)]
    header = ["stage (ms)", *[f"{m} {p}" for m in methods for p in ("p50", "p90")]]
    body = [[s, *[format_cell(prof["methods"][m].get(s, {}).get(p), ".1f") for m in methods for p in ("p50", "p90")]]
            for s in stages]
    if prof["ratio_to_sparse"]:
        body.append([f"query / {BASELINE}", *[format_cell(prof["ratio_to_sparse"].get(m, {}).get(p), ".2f")
                                              for m in methods for p in ("p50", "p90")]])
    if any(v is not None for v in prof["cores_busy"].values()):
        body.append(["cores busy (CPU / query)", *[format_cell(prof["cores_busy"][m] if p == "p50" else None, ".2f")
                                                    for m in methods for p in ("p50", "p90")]])
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"

    lines = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, body), ""]
    rate = prof["registration_frames_per_s"]
    lines.append(f"registration: {format_cell(rate, '.2f')} frames/s; peak RSS: "
                 f"{format_cell(prof['peak_rss_mb'], '.0f')} MiB")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.profile", description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, help="a `dsmloc bench --json` result")
    args = p.parse_args(argv)
    try:
        result = read_result(args.result)
        text = format_profile(result)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {args.result}: {e!r}", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
