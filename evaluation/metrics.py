"""The scoring, written once: the benchmark, the tests and any report use these functions.

Protocol (``shared/data/README.md``, "Scoring"):

* a query's error is ``(translation metres, rotation degrees)`` as :func:`pipeline.camera.pose_errors`
  returns it: camera-centre distance and the angle of R_est R_true^T;
* a query that returned no pose counts as an **infinite** error: it stays in the denominator of every
  "share within" figure and in the medians (so a median is ``inf`` once half the queries fail), and it
  is counted as a failure. Only the *means* are over localized queries (a mean with an infinite term
  says nothing);
* "within (5 cm, 5°)" means translation < 5 cm **and** rotation < 5° (strict, as DSAC*/hloc count).

Units in the returned dicts are in the key names: ``_cm``, ``_deg``, ``_ms``, ``pct_`` (percent, 0-100).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

POSE_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.01, 1.0), (0.02, 2.0), (0.05, 5.0), (0.10, 10.0))
"""(metres, degrees) pairs reported as shares of queries, tightest first: on a consistent truth
(kitchen-revisit-sfm) the (1 cm, 1°) share is the one that separates methods."""

COORD_THRESHOLDS_M: tuple[float, ...] = (0.05, 0.10)
"""Scene-coordinate error thresholds in metres for the share of query cells predicted that well."""


def pose_key(t_m: float, r_deg: float) -> str:
    """Dict key of the share within ``(t_m metres, r_deg degrees)``, e.g. ``pct_5cm_5deg``."""
    return f"pct_{_num(100 * t_m)}cm_{_num(r_deg)}deg"


def coord_key(t_m: float) -> str:
    """Dict key of the share of cells whose coordinate error is below ``t_m`` metres, e.g. ``coord_pct_5cm``."""
    return f"coord_pct_{_num(100 * t_m)}cm"


REACHABLE_KEY = "coord_reachable_pct_10cm"
"""Dict key of the share of cells that some retrieved frame holds a point within 10 cm for
(:mod:`evaluation.reachable`): the ceiling of top-1's ``coord_pct_10cm``."""

BEFORE_POSE_KEY = "coord_before_pose_pct_10cm"
"""Dict key of the share of cells within 10 cm in the map as the dense stage left it, before it was
matched again from the pose (:mod:`pipeline.posed_map`): what the heads (or top-1) achieved alone."""

CONFIDENT_SHARE_KEY, CONFIDENT_KEY = "confident_cells_pct", "coord_confident_pct_10cm"
"""Dict keys of the share of cells the method is confident of, and of those the share within 10 cm:
what a user who keeps only the confident part of the coordinate map gets."""


def _num(x: float) -> str:
    return f"{x:g}"


def _percentile_ms(latencies_s: np.ndarray, q: float) -> float | None:
    return float(1e3 * np.percentile(latencies_s, q)) if latencies_s.size else None


def share_within(errors: np.ndarray | Sequence[float], threshold: float) -> float | None:
    """Percent (0-100) of ``errors`` strictly below ``threshold`` (same unit); None if there are none.

    Non-finite errors (``inf`` = failed / unknown) count as misses, never as hits."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return None
    return float(100.0 * np.count_nonzero(e < threshold) / e.size)


def summarize(errors: Sequence[tuple[float, float]], latencies_s: Sequence[float],
              coord_errors: np.ndarray | Iterable[np.ndarray] | None = None,
              reachable_errors: Iterable[np.ndarray] | None = None,
              confident_errors: Iterable[np.ndarray] | None = None,
              before_pose_errors: Iterable[np.ndarray] | None = None) -> dict:
    """Score one method over a query set.

    ``errors``: one ``(translation metres, rotation degrees)`` per query; ``(inf, inf)`` (or anything
    non-finite) = no pose. ``latencies_s``: one wall time in seconds per query (failures included, they
    cost time too), or empty if not measured. ``coord_errors``: optional scene-coordinate errors in
    metres, pooled over all queries (one array, or one array per query, concatenated here), e.g. from
    :func:`coordinate_accuracy`; ``reachable_errors`` likewise, from
    :func:`evaluation.reachable.reachable_errors`; ``confident_errors`` the coordinate errors of the
    cells the method was confident of, a subset of ``coord_errors``; ``before_pose_errors`` those of
    the map before it was matched again from the pose.

    Returns ``n_queries``, ``n_localized``, ``failures``, ``median_t_cm`` / ``median_r_deg`` (over all
    queries, failures as inf), ``mean_t_cm`` / ``mean_r_deg`` (over localized queries; None if none),
    one ``pct_<t>cm_<r>deg`` per :data:`POSE_THRESHOLDS` (over all queries), ``latency_p50_ms`` /
    ``latency_p90_ms`` (linear-interpolated percentiles), and with ``coord_errors`` also ``n_coord_cells``
    and one ``coord_pct_<t>cm`` per :data:`COORD_THRESHOLDS_M`, and with ``reachable_errors``
    :data:`REACHABLE_KEY`, and with ``confident_errors`` :data:`CONFIDENT_SHARE_KEY` and
    :data:`CONFIDENT_KEY`, and with ``before_pose_errors`` :data:`BEFORE_POSE_KEY`. Undefined figures (no queries) are None.
    """
    lat = np.asarray(list(latencies_s), dtype=np.float64).reshape(-1)
    if lat.size and lat.size != len(errors):
        raise ValueError(f"{lat.size} latencies for {len(errors)} queries; give one per query or none")
    e = np.asarray(list(errors), dtype=np.float64).reshape(-1, 2)
    ok = np.isfinite(e).all(axis=1)
    e[~ok] = math.inf  # a half-finite error is still a query without a usable pose
    t_m, r_deg = e[:, 0], e[:, 1]
    n = len(e)
    out: dict = {
        "n_queries": n,
        "n_localized": int(ok.sum()),
        "failures": int(n - ok.sum()),
        "median_t_cm": float(100 * np.median(t_m)) if n else None,
        "median_r_deg": float(np.median(r_deg)) if n else None,
        "mean_t_cm": float(100 * t_m[ok].mean()) if ok.any() else None,
        "mean_r_deg": float(r_deg[ok].mean()) if ok.any() else None,
    }
    for t_thr, r_thr in POSE_THRESHOLDS:
        out[pose_key(t_thr, r_thr)] = float(100.0 * np.mean((t_m < t_thr) & (r_deg < r_thr))) if n else None
    out["latency_p50_ms"] = _percentile_ms(lat, 50)
    out["latency_p90_ms"] = _percentile_ms(lat, 90)
    if coord_errors is not None:
        pooled = _pooled(coord_errors)
        out["n_coord_cells"] = int(pooled.size)
        for thr in COORD_THRESHOLDS_M:
            out[coord_key(thr)] = share_within(pooled, thr)
    if reachable_errors is not None:
        out[REACHABLE_KEY] = share_within(_pooled(reachable_errors), 0.10)
    if before_pose_errors is not None:
        out[BEFORE_POSE_KEY] = share_within(_pooled(before_pose_errors), 0.10)
    if confident_errors is not None and coord_errors is not None:
        confident = _pooled(confident_errors)
        out[CONFIDENT_SHARE_KEY] = 100.0 * confident.size / pooled.size if pooled.size else None
        out[CONFIDENT_KEY] = share_within(confident, 0.10)
    return out


def _pooled(errors: np.ndarray | Iterable[np.ndarray]) -> np.ndarray:
    if isinstance(errors, np.ndarray):
        return errors.reshape(-1)
    parts = [np.asarray(c, np.float64).reshape(-1) for c in errors]
    return np.concatenate(parts) if parts else np.zeros(0)


def query_records(query: dict, methods: Sequence[str]) -> list[dict]:
    """The per-method records of one query of a ``dsmloc bench --json`` result, in ``methods``' order;
    ValueError naming the first method the run lacks."""
    missing = [m for m in methods if m not in query["methods"]]
    if missing:
        raise ValueError(f"query {query['name']}: the result has no {missing[0]!r}")
    return [query["methods"][m] for m in methods]


def coordinate_accuracy(pred_world: np.ndarray, true_world: np.ndarray) -> np.ndarray:
    """Per-cell scene-coordinate errors in metres, over the cells whose truth is known.

    ``pred_world``, ``true_world``: ``(h, w, 3)`` world coordinates in metres (NaN = unknown), e.g.
    ``LocalizeResult.dense.coords_world`` and the finest level of
    :func:`pipeline.scene_coords.coordinate_pyramid` from the query's depth and true pose. Returns a 1-D
    float64 array, one entry per cell with finite truth (row-major); a cell the method left unknown
    (non-finite prediction) gets ``inf``, so it counts as a miss rather than vanishing from the
    denominator.
    """
    pred = np.asarray(pred_world, dtype=np.float64)
    true = np.asarray(true_world, dtype=np.float64)
    if pred.shape != true.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"expected two (h, w, 3) maps of the same shape, got {pred.shape} and {true.shape}")
    known = np.isfinite(true).all(axis=-1)
    p, t = pred[known], true[known]
    err = np.linalg.norm(p - t, axis=-1)
    err[~np.isfinite(p).all(axis=-1)] = math.inf
    return err


# --------------------------------------------------------------------------------------------------
# Printing
# --------------------------------------------------------------------------------------------------

def _columns() -> list[tuple[str, str, str]]:
    """(header, key, format) of the table, in print order."""
    cols = [("median cm", "median_t_cm", ".2f"), ("median °", "median_r_deg", ".2f"),
            ("mean cm", "mean_t_cm", ".2f"), ("mean °", "mean_r_deg", ".2f")]
    cols += [(f"% ({_num(100 * t)}cm,{_num(r)}°)", pose_key(t, r), ".1f") for t, r in POSE_THRESHOLDS]
    cols += [("failures", "failures", "d"), ("p50 ms", "latency_p50_ms", ".0f"),
             ("p90 ms", "latency_p90_ms", ".0f")]
    cols += [(f"coords <{_num(100 * t)}cm %", coord_key(t), ".1f") for t in COORD_THRESHOLDS_M]
    cols += [("before pose <10cm %", BEFORE_POSE_KEY, ".1f"), ("reachable <10cm %", REACHABLE_KEY, ".1f"), ("confident cells %", CONFIDENT_SHARE_KEY, ".1f"),
             ("confident <10cm %", CONFIDENT_KEY, ".1f")]
    return cols


def format_cell(value, fmt: str) -> str:
    """One table cell: '-' for missing, 'inf' for a failed median, else the format."""
    if value is None:
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return format(value, fmt)


def format_table(rows: dict[str, dict]) -> str:
    """A markdown table, one row per method (dict key = method name, value = :func:`summarize` output).

    A value with a ``"skipped"`` entry (the reason) is listed under the table instead of as a row, so a
    method the installation cannot run is visible without a row of blanks. Missing figures print ``-``,
    infinite ones ``inf``.
    """
    cols = _columns()
    scored = {m: r for m, r in rows.items() if "skipped" not in r}
    header = ["method", *[c[0] for c in cols]]
    body = [[m, *[format_cell(r.get(key), fmt) for _, key, fmt in cols]] for m, r in scored.items()]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"

    out = []
    if scored:
        out += [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, body)]
    for m, r in rows.items():
        if "skipped" in r:
            out.append(f"skipped {m}: {r['skipped']}")
    return "\n".join(out)
