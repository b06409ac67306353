"""Is one method's lead real, or one run's? Paired comparisons of benchmark runs.

Two methods scored on the same queries differ only on the *discordant* ones: those one method gets
within the thresholds and the other does not. Under "no difference", each discordant query is a fair
coin, so the exact two-sided sign test (McNemar's, exact) says how often a split at least this uneven
comes from chance. A lead of a few queries out of 212 is usually noise; this says how much.
The same pairing says how much faster one method is: the median over queries of its latency (and
CPU until the pose) less the other's, and of its latency over the other's, which the machine's drift
from one query to the next moves far less than the two medians and their ratio (two kitchen runs of
the same poses: 0.707x and 0.716x as a ratio of medians, 0.707x and 0.708x paired).

    python -m evaluation.paired docs/results/kitchen-revisit.json dsm sparse
    python -m evaluation.paired --runs OLD.json NEW.json [--methods dsm,sparse]

``--runs`` pairs two runs of the same queries (by name), method by method: what a change of the code
or the map did, each run's shares, the queries only one run gets within each threshold (the same
sign test), and how many poses came closer to the truth or went further, with the largest change of
a translation error (none either way and 0.000 mm: the same poses, as an exact change must give).
``evaluation.tuning --compare`` makes the same table set by set.
"""
from __future__ import annotations

import argparse
import math
import sys
from math import comb
from pathlib import Path

import numpy as np

from .metrics import POSE_THRESHOLDS, query_records
from .results import read_result


def sign_test(k: int, n: int) -> float:
    """Two-sided exact p-value of k successes in n fair coin flips."""
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(k, n - k) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def within(rec: dict, t_m: float, r_deg: float) -> bool:
    return bool(rec["localized"]) and rec["t_m"] is not None and rec["t_m"] < t_m and rec["r_deg"] < r_deg


def paired(result: dict, a: str, b: str, thresholds=POSE_THRESHOLDS) -> list[dict]:
    """Per threshold: queries only ``a`` gets, only ``b`` gets, and the sign test's p-value; from a
    ``dsmloc bench --json`` result."""
    rows = []
    for t_m, r_deg in thresholds:
        only_a = only_b = 0
        for q in result["queries"]:
            ga, gb = (within(rec, t_m, r_deg) for rec in query_records(q, (a, b)))
            only_a += ga and not gb
            only_b += gb and not ga
        rows.append({"t_cm": 100 * t_m, "r_deg": r_deg, "only_a": only_a, "only_b": only_b,
                     "p": sign_test(only_a, only_a + only_b)})
    return rows


def median_difference(a: list[float], b: list[float]) -> float:
    """The median of ``a[i] - b[i]``: two measures of the same items, paired."""
    return float(np.median(np.subtract(a, b))) if len(a) else float("nan")


def paired_times(result: dict, a: str, b: str) -> dict:
    """``a``'s latency and CPU until the pose less ``b``'s, the median over the queries both timed (ms),
    and ``latency_ratio``: the median over those queries of ``a``'s latency over ``b``'s."""
    recs = [query_records(q, (a, b)) for q in result["queries"]]

    def timed(key: str) -> tuple[list[float], list[float]]:
        pairs = [(ra[key], rb[key]) for ra, rb in recs if ra.get(key) is not None and rb.get(key) is not None]
        return [x for x, _ in pairs], [y for _, y in pairs]

    lat_a, lat_b = timed("latency_ms")
    return {"latency_ms": median_difference(lat_a, lat_b), "cpu_ms": median_difference(*timed("cpu_ms")),
            "latency_ratio": float(np.median(np.divide(lat_a, lat_b))) if lat_a else float("nan")}


def _t(rec: dict) -> float:
    """A query's translation error in metres, a query without a pose as infinitely far."""
    return rec["t_m"] if rec["localized"] and rec["t_m"] is not None else float("inf")


def run_changes(old: dict, new: dict, methods=None) -> list[dict]:
    """Two ``dsmloc bench --json`` results of the same queries (matched by name), per method both
    have (or of ``methods``): per threshold (the first three) each run's share, the queries only one gets and the sign
    test's p-value; the poses closer to the truth and further (by more than a micrometre) and the
    largest change of a translation error (mm; ``lost_or_found``: a pose one run has and not the other)."""
    qa = {q["name"]: q for q in old["queries"]}
    qb = {q["name"]: q for q in new["queries"]}
    names = [n for n in qb if n in qa]
    both = [m for m in new["summary"] if m in old["summary"]] if methods is None else list(methods)
    out = []
    for m in both:
        if not names or m not in qa[names[0]]["methods"] or m not in qb[names[0]]["methods"]:
            if methods is not None:
                raise ValueError(f"both runs must have method {m!r}")
            continue
        ra, rb = [qa[n]["methods"][m] for n in names], [qb[n]["methods"][m] for n in names]
        buckets = []
        for t_m, r_deg in POSE_THRESHOLDS[:3]:
            ga, gb = [within(r, t_m, r_deg) for r in ra], [within(r, t_m, r_deg) for r in rb]
            only_old = sum(a and not b for a, b in zip(ga, gb))
            only_new = sum(b and not a for a, b in zip(ga, gb))
            buckets.append({"t_cm": 100 * t_m, "r_deg": r_deg, "old_pct": 100 * sum(ga) / len(names),
                            "new_pct": 100 * sum(gb) / len(names), "only_old": only_old, "only_new": only_new,
                            "p": sign_test(only_old, only_old + only_new)})
        moved = [_t(b) - _t(a) for a, b in zip(ra, rb)]
        finite = [abs(d) for d in moved if math.isfinite(d)]
        out.append({"method": m, "queries": len(names), "buckets": buckets,
                    "closer": sum(d < -1e-6 for d in moved), "further": sum(d > 1e-6 for d in moved),
                    "largest_mm": 1e3 * max(finite) if finite else None,
                    "lost_or_found": any(math.isinf(d) for d in moved)})
    return out


def _change_cells(change: dict) -> list[str]:
    """One :func:`run_changes` entry as table cells: per threshold "old → new, only old / only new
    (p)", then "closer / further, largest change"."""
    cells = [f"{b['old_pct']:.1f} → {b['new_pct']:.1f}, {b['only_old']} / {b['only_new']} ({b['p']:.2f})"
             for b in change["buckets"]]
    largest = "-" if change["largest_mm"] is None else f"{change['largest_mm']:.3f} mm"
    if change["lost_or_found"]:
        largest += ", and a pose lost or found"
    return cells + [f"{change['closer']} / {change['further']}, {largest}"]


def changes_table(lead: list[str], rows: list[tuple[list[str], dict]]) -> str:
    """:func:`run_changes` entries as one markdown table, each row's own ``lead`` cells first
    (``lead`` names those columns): ``--runs`` and ``evaluation.tuning --compare``."""
    head = (lead + [f"({100 * t:g} cm, {r:g}°) old → new, only old / only new (p)" for t, r in POSE_THRESHOLDS[:3]]
            + ["closer / further (> 1 µm), largest change of the error"])
    lines = [head, ["---"] * len(head)] + [cells + _change_cells(change) for cells, change in rows]
    return "\n".join("| " + " | ".join(r) + " |" for r in lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, nargs="?", help="a dsmloc bench --json file")
    p.add_argument("a", nargs="?", help="a method of that run")
    p.add_argument("b", nargs="?", help="another method of that run")
    p.add_argument("--runs", nargs=2, type=Path, metavar=("OLD", "NEW"),
                   help="pair two runs of the same queries instead, method by method")
    p.add_argument("--methods", help="with --runs: comma-separated (default: every method both have)")
    args = p.parse_args(argv)
    if (args.runs is None) == (args.b is None) or (args.runs is not None and args.result is not None):
        p.error("give either RESULT A B or --runs OLD NEW")
    try:
        if args.runs is not None:
            methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
            changes = run_changes(*(read_result(f) for f in args.runs), methods)
            print(changes_table(["method", "queries"], [([c["method"], str(c["queries"])], c) for c in changes]))
            return 0
        result = read_result(args.result)
        rows, times = paired(result, args.a, args.b), paired_times(result, args.a, args.b)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        print(f"within {r['t_cm']:g} cm, {r['r_deg']:g}°: only {args.a} {r['only_a']}, only {args.b} {r['only_b']}"
              f" -> sign test p = {r['p']:.2f}")
    print(f"{args.a} less {args.b}, the median over queries: latency {times['latency_ms']:+.1f} ms, "
          f"CPU until the pose {times['cpu_ms']:+.1f} ms")
    print(f"{args.a} over {args.b}, the median over queries: latency {times['latency_ratio']:.3f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
