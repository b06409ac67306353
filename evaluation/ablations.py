"""Ablations of one method in ONE benchmark run: sorted vs unsorted top-K, and the number of retrieved
scene frames. Writes a markdown table headed by the command line that reproduces it.

    python -m evaluation.ablations /tmp/synth1 --base top1 --every 3 --out /tmp/ablations-top1.md
    python -m evaluation.ablations ../shared/data/7scenes_redkitchen \\
        --rgb-intrinsics 525,525,320,240 --depth-intrinsics 585,585,320,240 --out docs/ablations.md

Variants of ``--base B`` (``dsm`` or ``top1``): ``B``, ``B+sort=false``, ``B+covisible=false``, ``B+refine=false``, ``B+pose_map=false``, ``B+early_levels=0``, ``dsm+heads_from=0`` (``dsm`` only), ``B+retrieve=1``,
``B+retrieve=3``, ``B+retrieve=5``, ``B+retrieve=10`` (:func:`pipeline.methods.parse_method`); they are
scored by :func:`evaluation.bench.run_benchmark` on the same registered scene, query by query, so the rows
differ only in the method. Every benchmark option applies (``--every``, ``--limit-queries``,
intrinsics, ``--json``, ``--plots``). The kitchen is evaluation-only: report ablations on it, never pick
settings from them (tune on ``evaluation.synthetic`` rooms).
"""
from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

from pipeline.methods import parse_method

from . import bench
from .metrics import coord_key, format_cell, pose_key

BASES = ("dsm", "top1")
RETRIEVE = (1, 3, 5, 10)


def variants(base: str) -> list[str]:
    """The method specs of one ablation run, baseline first."""
    dense = parse_method(base).dense
    paper_heads = [f"{base}+heads_from=0"] if dense.learned and dense.heads_from else []   # Net_coords on every level
    return [base, f"{base}+sort=false", f"{base}+covisible=false", f"{base}+refine=false",
            f"{base}+pose_map=false", f"{base}+early_levels=0", *paper_heads,
            *(f"{base}+retrieve={n}" for n in RETRIEVE)]


def describe(spec: str, base: str) -> str:
    """What a variant changes, in words (and whether it is the baseline's own configuration)."""
    conf, ref = parse_method(spec), parse_method(base)
    if spec == base:
        return f"baseline: {'sorted' if ref.dense.sort else 'unsorted'} top-{ref.dense.top_k}, " \
               f"{ref.retrieve} {'co-visible' if ref.covisible else 'retrieved'} frames"
    parts = []
    if conf.dense.sort != ref.dense.sort:
        parts.append(f"{'sorted' if conf.dense.sort else 'unsorted (the same top-K, in storage order)'} candidates"
                     + ("" if conf.dense.learned or conf.dense.sort else
                        " (without Net_coords the 'top-1' is then the first existing candidate, not the best)"))
    if conf.covisible != ref.covisible:
        parts.append("appearance retrieval only (no co-visible frames)" if not conf.covisible
                     else "co-visible retrieval")
    if conf.refine != ref.refine:
        parts.append("PnP on the coordinate map only (the paper; no per-frame sub-cell refinement)" if not conf.refine
                     else "per-frame sub-cell pose refinement")
    if conf.pose_map != ref.pose_map:
        parts.append("the coordinate map as the dense stage leaves it (not matched again from the pose)"
                     if not conf.pose_map else "the coordinate map matched again from the pose")
    if conf.early_levels != ref.early_levels:
        parts.append("the pose always from the finest level (no first stop for keypoints)" if not conf.early_levels
                     else f"a first stop at {conf.early_levels} levels where keypoints can make the pose")
    if conf.dense.heads_from != ref.dense.heads_from and conf.dense.learned:
        parts.append("Net_coords on every level (the paper)" if not conf.dense.heads_from
                     else f"Net_coords from level {conf.dense.heads_from} on, top-1 above it")
    if conf.retrieve != ref.retrieve:
        parts.append(f"{conf.retrieve} retrieved frame{'s' if conf.retrieve != 1 else ''}")
    if conf == ref:
        return "same configuration as the baseline"
    return ", ".join(parts) or "other settings changed"


COLUMNS = (("median cm", "median_t_cm", ".2f"), ("median °", "median_r_deg", ".2f"),
           ("% (5cm,5°)", pose_key(0.05, 5.0), ".1f"), ("% (2cm,2°)", pose_key(0.02, 2.0), ".1f"),
           ("coords <5cm %", coord_key(0.05), ".1f"), ("failures", "failures", "d"),
           ("p50 ms", "latency_p50_ms", ".0f"))


def markdown(result: dict, base: str, command: str) -> str:
    """The ablation report: reproducing command, what was run, the table, skipped variants."""
    cfg, summary = result["config"], result["summary"]
    header = ["variant", "what changes", *(c[0] for c in COLUMNS)]
    rows = [[f"`{m}`", describe(m, base), *(format_cell(s.get(key), fmt) for _, key, fmt in COLUMNS)]
            for m, s in summary.items() if "skipped" not in s]
    lines = [f"# Ablations of `{base}` on {Path(cfg['data_dir']).name}", "",
             "Reproduce (from the repository root):", "", "```", command, "```", "",
             f"- {cfg['n_map']} map frames, {cfg['n_queries']} queries (every {cfg['every']}"
             + (f", first {cfg['limit_queries']}" if cfg.get("limit_queries") else "") + "); one run, one "
             f"registered scene ({cfg.get('keypoints', 'sift')} keypoints), every variant on every query.",
             f"- git commit `{cfg.get('git_commit') or 'unknown'}`, run {datetime.now(timezone.utc):%Y-%m-%d %H:%M} "
             f"UTC, {cfg['threads']} onnxruntime threads; latency = wall time of one `localize` call "
             "(it depends on the machine and its load).",
             "- Errors: median over all queries (a failure counts as infinite); % = share of all queries "
             "within both thresholds (strict); coords <5cm % = share of finest-level query cells with known "
             "truth whose scene coordinate is within 5 cm (strict), pooled over queries.", ""]
    if rows:
        lines += ["| " + " | ".join(header) + " |",
                  "|" + "|".join(["---", "---", *(["---:"] * len(COLUMNS))]) + "|",
                  *("| " + " | ".join(r) + " |" for r in rows)]
    skipped = [(m, s["skipped"]) for m, s in summary.items() if "skipped" in s]
    if skipped:
        lines += ["", *(f"- skipped `{m}`: {why}" for m, why in skipped)]
    return "\n".join(lines) + "\n"


def build_parser():
    p = bench.build_parser(prog="python -m evaluation.ablations", description=__doc__.split("\n\n")[0],
                           with_methods=False)
    p.add_argument("--base", choices=BASES, default="dsm", help="method to ablate (default: %(default)s)")
    p.add_argument("--out", type=Path, metavar="OUT.md", help="write the markdown here (default: stdout only)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    command = "python -m evaluation.ablations " + shlex.join(argv)
    return bench.run_cli(args, variants(args.base), lambda result: markdown(result, args.base, command), args.out)


if __name__ == "__main__":
    sys.exit(main())
