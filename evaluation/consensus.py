"""Where the methods agree with each other but not with the ground truth: a benchmark's noise floor.

When independent methods (dense heads, dense top-1, sparse SIFT) put a query's camera within a
couple of centimetres of each other and all of them several centimetres from its ground-truth pose,
the likeliest error is in the truth (or in the map's poses, which come from the same tracker), not in
all the methods at once. Counting those queries bounds what any localizer can score on the protocol.

    python -m evaluation.consensus docs/results/kitchen-revisit.json --methods dsm,top1,sparse
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .metrics import query_records
from .results import read_result

AGREE_M = 0.02      # the methods' camera centres all within this of each other
OFF_M = 0.05        # ... and their mean this far from the truth


def consensus(result: dict, methods: list[str], agree_m: float = AGREE_M, off_m: float = OFF_M) -> dict:
    """Queries whose ``methods`` agree within ``agree_m`` and whose agreed centre is more than ``off_m``
    from the true one; and what a perfect choice among the methods would score, query by query (the
    share within ``off_m``, the median centre error); from a ``dsmloc bench --json`` result."""
    agreed, disputed, best = [], [], []
    for q in result["queries"]:
        got = query_records(q, methods)
        best.append(min((np.linalg.norm(np.subtract(g["position"], g["true_position"])) for g in got
                         if g["position"] is not None), default=np.inf))
        if any(g["position"] is None for g in got):
            continue
        pos = np.array([g["position"] for g in got])
        spread = max(np.linalg.norm(a - b) for a in pos for b in pos)
        if spread <= agree_m:
            agreed.append(q["name"])
            if np.linalg.norm(pos.mean(axis=0) - np.array(got[0]["true_position"])) > off_m:
                disputed.append(q["name"])
    n = len(result["queries"])
    return {"methods": methods, "queries": n, "agree_m": agree_m, "off_m": off_m, "agreeing": len(agreed),
            "disputed": disputed, "ceiling_pct": 100.0 * (n - len(disputed)) / n if n else None,
            "any_within_pct": 100.0 * float(np.mean(np.array(best) <= off_m)) if n else None,
            "best_median_cm": 100.0 * float(np.median(best)) if n else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, help="a dsmloc bench --json file")
    p.add_argument("--methods", default="dsm,top1,sparse", help="comma-separated methods of that run")
    p.add_argument("--agree-cm", type=float, default=100 * AGREE_M)
    p.add_argument("--off-cm", type=float, default=100 * OFF_M)
    args = p.parse_args(argv)
    try:
        result = read_result(args.result)
        c = consensus(result, [m for m in args.methods.split(",") if m], args.agree_cm / 100, args.off_cm / 100)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{c['agreeing']} of {c['queries']} queries: {', '.join(c['methods'])} agree within "
          f"{args.agree_cm:g} cm; {len(c['disputed'])} of those are more than {args.off_cm:g} cm from the truth "
          f"-> no method that agrees with them can exceed {c['ceiling_pct']:.1f} % within {args.off_cm:g} cm")
    if c["disputed"]:
        print("disputed:", " ".join(c["disputed"]))
    print(f"a perfect choice among them, query by query: {c['any_within_pct']:.1f} % within {args.off_cm:g} cm, "
          f"median {c['best_median_cm']:.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
