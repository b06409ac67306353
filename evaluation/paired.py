"""Is one method's lead real? A paired comparison of two methods of one benchmark run.

Two methods scored on the same queries differ only on the *discordant* ones: those one method gets
within the thresholds and the other does not. Under "no difference", each discordant query is a fair
coin, so the exact two-sided sign test (McNemar's, exact) says how often a split at least this uneven
comes from chance. A lead of a few queries out of 212 is usually noise; this says how much.
The same pairing says how much faster one method is: the median over queries of its latency (and
CPU until the pose) less the other's, and of its latency over the other's, which the machine's drift
from one query to the next moves far less than the two medians and their ratio (two kitchen runs of
the same poses: 0.707x and 0.716x as a ratio of medians, 0.707x and 0.708x paired).

    python -m evaluation.paired docs/results/kitchen-revisit.json dsm sparse
"""
from __future__ import annotations

import argparse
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, help="a dsmloc bench --json file")
    p.add_argument("a", help="a method of that run")
    p.add_argument("b", help="another method of that run")
    args = p.parse_args(argv)
    try:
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
