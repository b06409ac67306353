"""Figures of a benchmark run: scene-coordinate accuracy as in the DSM paper, and one query's maps.

    python -m evaluation.bench /tmp/synth1 --methods top1,dsm --every 3 --plots bench-out/plots

* ``coordinate_cdf.png``: for every method with dense coordinates, the share of query cells (finest
  level, cells whose true coordinate is known, pooled over all queries) whose scene-coordinate error is
  below x, for x from 0 to 30 cm. A cell the method left unknown, and every cell of a query whose
  localize call failed, stays in the denominator as a miss (:func:`evaluation.metrics.coordinate_accuracy`),
  so the curve at 5 cm is the summary's ``coord_pct_5cm`` / 100.
* ``coordinate_map.png``: one query (``--plot-query NAME``, else the median query of the first dense
  method, ranked by the median error over its cells): the image, the true finest coordinate map and each
  dense method's prediction, world xyz -> RGB with one normalisation for all panels (the truth's 1-99 %
  range per axis, NaN = black); below, each method's per-cell error in cm.

Input is :func:`evaluation.bench.run_benchmark`'s result, whose ``_arrays`` entry (kept in memory, never
written to JSON) holds the per-cell errors and, with ``keep_maps``, the maps. matplotlib is imported only
here and only when drawing (Agg canvas, no pyplot state); without it :class:`PlotsUnavailable` is raised.
"""
from __future__ import annotations

import argparse
import math
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .results import read_result

CDF_MAX_CM = 30.0
COLOR_PERCENTILES = (1.0, 99.0)
MAP_METHODS_PER_ROW = 4


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed (it is optional: only the plots need it)."""


def require_matplotlib() -> None:
    """Raise :class:`PlotsUnavailable` with the fix if matplotlib cannot be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as e:
        raise PlotsUnavailable("--plots needs matplotlib, which is not installed here: "
                               "pip install 'dsmloc[plots]' (or matplotlib)") from e


def _figure(**kwargs):
    """A matplotlib Figure on an Agg canvas (no pyplot: no global backend or figure state)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _arrays(result: dict) -> dict:
    arrays = result.get("_arrays")
    if arrays is None:
        raise ValueError("this result has no '_arrays' (plots need run_benchmark's in-memory result, "
                         "not its JSON)")
    return arrays


def _pooled(errors: Sequence[np.ndarray]) -> np.ndarray:
    parts = [np.asarray(e, np.float64).reshape(-1) for e in errors]
    return np.concatenate(parts) if parts else np.zeros(0)


def coordinate_cdf(errors_m: np.ndarray, thresholds_cm: np.ndarray) -> np.ndarray:
    """Share (0-1) of ``errors_m`` (metres, inf = miss) strictly below each threshold (cm), as
    :func:`evaluation.metrics.share_within` counts; NaN for an empty array."""
    e = np.sort(np.asarray(errors_m, np.float64).reshape(-1))
    if e.size == 0:
        return np.full(len(thresholds_cm), np.nan)
    return np.searchsorted(e, np.asarray(thresholds_cm, np.float64) / 100.0, side="left") / e.size


def _scene_label(result: dict) -> str:
    cfg = result.get("config", {})
    name = Path(str(cfg.get("data_dir", ""))).name or "benchmark"
    n = cfg.get("n_queries", len(result.get("queries", [])))
    every = cfg.get("every", 1)
    return f"{name}, {n} queries" + (f" (every {_ordinal(every)})" if every and every > 1 else "")


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def plot_coordinate_cdf(result: dict, path: Path | str, max_cm: float = CDF_MAX_CM) -> Path:
    """``coordinate_cdf.png``: one curve per method with dense coordinates (see the module docstring)."""
    errors = _arrays(result)["coord_errors"]
    x = np.linspace(0.0, max_cm, 601)
    fig = _figure(figsize=(7.0, 4.8), dpi=120, layout="constrained")
    ax = fig.add_subplot()
    without, n_cells, curves = [], None, 0
    for m, per_query in errors.items():
        pooled = _pooled(per_query)
        if pooled.size == 0 or not np.isfinite(pooled).any():
            without.append(m)  # e.g. sparse: no dense map, so no curve (it would lie on 0)
            continue
        n_cells = pooled.size
        at5 = 100 * coordinate_cdf(pooled, [5.0])[0]
        med = float(np.median(pooled))
        med_text = f"{100 * med:.1f} cm" if math.isfinite(med) else "inf"
        ax.plot(x, coordinate_cdf(pooled, x), lw=2, label=f"{m}  ({at5:.1f} % < 5 cm, median {med_text})")
        curves += 1
    for thr in (5.0, 10.0):
        ax.axvline(thr, color="0.6", lw=0.8, ls=":")
    ax.set_xlim(0, max_cm)
    ax.set_ylim(0, 1)
    ax.set_xlabel("scene-coordinate error threshold (cm)")
    ax.set_ylabel("share of query cells with known truth")
    ax.set_title(f"Scene-coordinate accuracy, finest level\n{_scene_label(result)}"
                 + (f", {n_cells} cells per method" if n_cells else ""), fontsize=11)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(loc="lower right", fontsize=9, title="method (cells < 5 cm, median error)",
                  title_fontsize=9)
    else:
        ax.text(0.5, 0.5, "no method predicted dense coordinates", ha="center", va="center",
                transform=ax.transAxes)
    notes = []
    if without:
        notes.append("no dense coordinates: " + ", ".join(without))
    skipped = [m for m, s in result.get("summary", {}).items() if isinstance(s, dict) and "skipped" in s]
    if skipped:
        notes.append("skipped: " + ", ".join(skipped))
    if notes:
        ax.text(0.01, 0.98, "; ".join(notes), ha="left", va="top", fontsize=8, color="0.3",
                transform=ax.transAxes)
    path = Path(path)
    fig.savefig(path)
    return path


def _median_error(errors: np.ndarray) -> float:
    e = np.asarray(errors, np.float64)
    return float(np.median(e)) if e.size else math.inf


def choose_query(result: dict) -> tuple[str, str]:
    """(query name, method): the median query of the first dense method with kept maps, ranked by the
    median error over the query's cells (ties: query order; even counts: the lower middle)."""
    arrays = _arrays(result)
    maps = arrays.get("coord_maps") or {}
    names = [q["name"] for q in result["queries"]]
    for m, kept in maps.items():
        ranked = sorted((_median_error(arrays["coord_errors"][m][i]), i) for i, n in enumerate(names) if n in kept)
        if ranked:
            return names[ranked[(len(ranked) - 1) // 2][1]], m
    raise ValueError("no dense method kept a coordinate map (run the benchmark with keep_maps / --plots, "
                     "and a dense method such as top1 or dsm)")


def xyz_to_rgb(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """World coordinates (h, w, 3) -> RGB in [0, 1] (x->R, y->G, z->B over [lo, hi]); non-finite -> black."""
    xyz = np.asarray(xyz, np.float64)
    rgb = np.clip((xyz - lo) / np.maximum(hi - lo, 1e-6), 0.0, 1.0)
    rgb[~np.isfinite(xyz).all(axis=-1)] = 0.0
    return rgb


def _color_range(truth: np.ndarray, preds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    pts = truth[np.isfinite(truth).all(axis=-1)]
    if len(pts) == 0:  # no truth at all: normalise over the predictions instead
        pts = np.concatenate([p[np.isfinite(p).all(axis=-1)] for p in preds] or [np.zeros((0, 3))])
    if len(pts) == 0:
        return np.zeros(3), np.ones(3)
    lo, hi = np.percentile(pts, COLOR_PERCENTILES, axis=0)
    return lo, hi


def _error_map_cm(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-cell error in cm; NaN where the truth is unknown, inf where only the prediction is."""
    known = np.isfinite(truth).all(axis=-1)
    err = 100.0 * np.linalg.norm(np.asarray(pred, np.float64) - truth, axis=-1)
    err[known & ~np.isfinite(pred).all(axis=-1)] = math.inf
    err[~known] = np.nan
    return err


def _m(v: float) -> str:
    """Metres to 2 decimals, without a "-0.00"."""
    return f"{0.0 if abs(v) < 0.005 else v:.2f}"


def _query_image(result: dict, name: str) -> np.ndarray | None:
    """The query's RGB image: ``_arrays["images"][name]`` if given, else read again from the data folder."""
    img = _arrays(result).get("images", {}).get(name)
    if img is not None:
        return np.asarray(img)
    try:
        from pipeline.frames import decode_image
        from scene_store.layouts import read_layout

        layout = read_layout(Path(result["config"]["data_dir"]))
        return decode_image(layout.frames[layout.frames.names.index(name)].image)
    except Exception:  # a figure without its photo beats no figure
        return None


def _pose_text(rec: dict | None) -> str:
    if not rec:
        return "no result"
    if not rec.get("localized"):
        return "not localized"
    return f"pose {100 * rec['t_m']:.1f} cm, {rec['r_deg']:.2f}°"


def plot_coordinate_map(result: dict, path: Path | str, query: str | None = None,
                        image: np.ndarray | None = None) -> Path:
    """``coordinate_map.png`` for ``query`` (default :func:`choose_query`); ``image``: the query's RGB
    (default: :func:`_query_image`)."""
    arrays = _arrays(result)
    maps, truths = arrays.get("coord_maps") or {}, arrays.get("true_coords") or {}
    if query is None:
        query, by = choose_query(result)
        how = f"median-error query of {by}"
    else:
        how = "chosen by name"
    if query not in truths:
        raise ValueError(f"no coordinate maps kept for query {query!r}")
    truth = np.asarray(truths[query], np.float64)
    methods = [m for m, kept in maps.items() if query in kept]
    preds = [np.asarray(maps[m][query], np.float64) for m in methods]
    row = next(q for q in result["queries"] if q["name"] == query)
    qi = result["queries"].index(row)
    if image is None:
        image = _query_image(result, query)
    lo, hi = _color_range(truth, preds)

    import matplotlib

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="black", over="white")
    per_row = max(1, min(len(methods), MAP_METHODS_PER_ROW))
    chunks = max(1, math.ceil(len(methods) / per_row))
    fig = _figure(figsize=(3.1 * (1 + per_row) + 0.9, 2.7 * 2 * chunks + 0.9), dpi=120, layout="constrained")
    axes = fig.subplots(2 * chunks, 1 + per_row, squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    ax = axes[0, 0]
    if image is not None:
        ax.imshow(image)
    else:
        ax.text(0.5, 0.5, "image not available", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(f"query {query}", fontsize=10)
    known = np.isfinite(truth).all(axis=-1)
    axes[1, 0].imshow(xyz_to_rgb(truth, lo, hi), interpolation="nearest")
    axes[1, 0].set_title(f"truth (depth + pose)\n{int(known.sum())} of {known.size} cells known", fontsize=10)
    for r in range(2, 2 * chunks):
        axes[r, 0].remove()
    err_axes, im = [], None
    for j, (m, pred) in enumerate(zip(methods, preds)):
        r, c = 2 * (j // per_row), 1 + j % per_row
        axes[r, c].imshow(xyz_to_rgb(pred, lo, hi), interpolation="nearest")
        axes[r, c].set_title(f"{m}: predicted\n{_pose_text(row['methods'].get(m))}", fontsize=10)
        err = _error_map_cm(pred, truth)
        cell_err = np.asarray(arrays["coord_errors"][m][qi], np.float64)
        med = _median_error(cell_err)
        pct5 = 100 * coordinate_cdf(cell_err, [5.0])[0]
        im = axes[r + 1, c].imshow(np.where(np.isinf(err), 1e9, err), cmap=cmap, vmin=0, vmax=CDF_MAX_CM,
                                   interpolation="nearest")
        med_text = f"{100 * med:.1f} cm" if math.isfinite(med) else "inf"
        axes[r + 1, c].set_title(f"{m}: error, median {med_text}\n{pct5:.0f} % of cells < 5 cm", fontsize=10)
        err_axes.append(axes[r + 1, c])
    for j in range(len(methods), per_row * chunks):  # the unused places of the last row of methods
        axes[2 * (j // per_row), 1 + j % per_row].remove()
        axes[2 * (j // per_row) + 1, 1 + j % per_row].remove()
    if im is not None:
        cb = fig.colorbar(im, ax=err_axes, extend="max", shrink=0.9 if chunks == 1 else 0.5)
        cb.set_label("scene-coordinate error (cm)")
    ranges = ", ".join(f"{a} {_m(lo[i])} to {_m(hi[i])}" for i, a in enumerate("xyz"))
    note = (f"Coordinate maps (finest level, {truth.shape[0]}×{truth.shape[1]} cells): world xyz as colour, "
            "x → red, y → green, z → blue, one normalisation for all panels (the truth's "
            f"{COLOR_PERCENTILES[0]:g}-{COLOR_PERCENTILES[1]:g} % range per axis: {ranges} m); black = unknown "
            f"(no depth / no prediction). Error maps: black = truth unknown, white = ≥ {CDF_MAX_CM:g} cm or "
            "no prediction.")
    fig.supxlabel(textwrap.fill(note, width=int(15 * fig.get_figwidth())), fontsize=9)
    fig.suptitle(f"Scene coordinates of one query ({how}) — {_scene_label(result)}", fontsize=11)
    path = Path(path)
    fig.savefig(path)
    return path


def plot_trajectories(result: dict, path: Path | str, methods: Sequence[str] | None = None) -> Path:
    """Top view (the two horizontal axes of largest spread) of the estimated camera centres of each
    method (default: all of the run's) against the truth, queries in order, as in the DSM paper's
    trajectory figure. Needs only what ``--json`` keeps."""
    from matplotlib.figure import Figure

    queries = result["queries"]
    truth = np.array([q["methods"][next(iter(q["methods"]))]["true_position"] for q in queries])
    axes = np.argsort(-truth.std(axis=0))[:2]
    available = list(queries[0]["methods"]) if queries else []
    methods = available if methods is None else list(methods)
    unknown = [m for m in methods if m not in available]
    if unknown:
        raise ValueError(f"the result has no method {unknown[0]!r}; it has {', '.join(available)}")
    fig = Figure(figsize=(6.5 * len(methods), 6), dpi=110)
    for i, m in enumerate(methods):
        ax = fig.add_subplot(1, len(methods), i + 1)
        ax.plot(truth[:, axes[0]], truth[:, axes[1]], "-", color="0.3", lw=1.5, label="ground truth")
        est = np.array([q["methods"][m]["position"] if q["methods"][m]["position"] is not None
                        else [np.nan] * 3 for q in queries])
        ax.plot(est[:, axes[0]], est[:, axes[1]], ".-", ms=3, lw=0.8, color="tab:red", label=m)
        s = result["summary"].get(m, {})
        ax.set_title(f"{m}: median {s.get('median_t_cm', float('nan')):.1f} cm, mean {s.get('mean_t_cm', float('nan')):.1f} cm, "
                     f"{s.get('failures', 0)} failures", fontsize=9)
        ax.set_xlabel(f"world {'xyz'[axes[0]]} (m)")
        ax.set_ylabel(f"world {'xyz'[axes[1]]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"Camera trajectories, {_scene_label(result)}", fontsize=11)
    fig.savefig(path, bbox_inches="tight")
    return Path(path)


def make_plots(result: dict, out_dir: Path | str, query: str | None = None) -> list[Path]:
    """Both figures into ``out_dir`` (created); the map only if some dense method kept maps. Returns the
    paths written."""
    require_matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [plot_coordinate_cdf(result, out / "coordinate_cdf.png")]
    if any((_arrays(result).get("coord_maps") or {}).values()):
        written.append(plot_coordinate_map(result, out / "coordinate_map.png", query=query))
    if any("@video" in m for m in result.get("summary", {})):
        written.append(plot_trajectories(result, out / "trajectories.png"))
    return written


def main(argv=None) -> int:
    """``python -m evaluation.plots RESULT.json --methods dsm,sparse,dsm@video --out trajectories.png``:
    the trajectory figure of some of a saved run's methods (the other figures need the run's arrays,
    which only ``dsmloc bench --plots`` has)."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("result", type=Path, help="a dsmloc bench --json file")
    p.add_argument("--methods", help="comma-separated methods of that run (default: all)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = p.parse_args(argv)
    try:
        require_matplotlib()
        result = read_result(args.result)
        methods = [m for m in args.methods.split(",") if m] if args.methods else None
        print(f"wrote {plot_trajectories(result, args.out, methods)}")
    except (OSError, ValueError, KeyError, PlotsUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
