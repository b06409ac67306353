"""Pose correspondences from DSM's coordinate map: one per query cell and retrieved frame, sub-cell.

Why a stage between the map and PnP:
* **Every retrieved frame's own geometry.** The regressed coordinate is one blend of the candidates
  of all N frames. Real maps are not exactly consistent (poses from tracking or motion capture
  disagree by centimetres between frames), and a blend inherits the inconsistency as a bias. Here
  each query cell's estimate is projected into every retrieved frame, the best-correlated cell of a
  small window there (d x d, around the projection) is taken, and that frame's own depth gives the
  3D point. PnP then sees N versions of the map and averages their disagreement, as sparse matching
  to several frames does.
* **Below the 8-pixel cell.** XFeat*'s fine matcher (pretrained MLP of the backbone's wheel,
  Apache-2.0, ``model_export/backbone.py: XFeatFine``) says where inside the matched scene cell the
  query cell's centre lies: given the true query coordinates, its points are a median 1.27 cm from
  the truth on ICL against 1.87 cm for the matched cell's own point (``tests/test_refine.py``).
  The 3D point there is interpolated bilinearly in the frame's coordinate grid; where the four cells
  around it disagree in depth (an edge, where interpolation would invent geometry) the
  correspondence is dropped.

The query keeps its exact cell-centre pixels, so PnP is unchanged; ``docs/history/accuracy.md`` measures
the stage on the tuning scenes (``refine=false`` is the paper's PnP on the coordinate map).
"""
from __future__ import annotations

import numpy as np

from .camera import invert_pose
from .correlation import SceneView, window_cells
from .features import STRIDES, as_float32
from .pnp import no_correspondences

CELL = STRIDES[-1]          # pixels per finest cell
DEPTH_SPREAD = 1.1          # max / min depth of the four cells a point is interpolated from
# The matcher was trained with bin = the integer pixel of the point inside the cell (0..7 from the
# cell's top-left pixel), so the point's centre is half a pixel further: with +0.5 the check of
# tests/test_refine.py (ICL, a tuning scene; `pytest tests/test_refine.py -k places -s` prints it)
# gives a median 1.27 cm, and 1.33 / 1.29 cm with this constant set to 0 / 1.0.
OFFSET_BIAS = 0.5


class FineMatcher:
    """Runs ``fine.onnx`` in onnxruntime."""

    def __init__(self, session):
        self.session = session

    def __call__(self, cell_a: np.ndarray, cell_b: np.ndarray) -> np.ndarray:
        """(P, 2) pixel position (x, y) inside A's 8x8 cell, from its top-left pixel, of the point that
        B's cell describes; unit descriptors ``cell_a``, ``cell_b`` (P, 64)."""
        if len(cell_a) == 0:
            return np.zeros((0, 2), np.float32)
        pairs = np.ascontiguousarray(np.concatenate([cell_a, cell_b], axis=1), dtype=np.float32)
        return self.session.run(["offset"], {"pairs": pairs})[0] + OFFSET_BIAS


def spread(cells: np.ndarray, budget: int) -> np.ndarray:
    """At most ``budget`` of the True cells of the (h, w) mask, every k-th in raster order: a subset
    that covers the image as the full set does (PnP's precision needs spread, not a cluster)."""
    idx = np.flatnonzero(cells.reshape(-1))
    if len(idx) <= budget:
        return cells
    keep = np.zeros(cells.size, bool)
    keep[idx[np.linspace(0, len(idx) - 1, budget).round().astype(np.int64)]] = True
    return keep.reshape(cells.shape)


def interpolate(xyz: np.ndarray, w2c: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points at pixel positions ``px`` (P, 2) of one frame, bilinear in its (hs, ws, 3) cell grid
    ``xyz`` (cell centres at CELL * c + (CELL - 1) / 2), and whether the four cells agree in depth
    (``w2c``: the frame's world-to-camera)."""
    hs, ws = xyz.shape[:2]
    grid = (px - (CELL - 1) / 2) / CELL
    x0 = np.clip(np.floor(grid[:, 0]).astype(np.int64), 0, ws - 2)
    y0 = np.clip(np.floor(grid[:, 1]).astype(np.int64), 0, hs - 2)
    fx = np.clip(grid[:, 0] - x0, 0, 1)[:, None]
    fy = np.clip(grid[:, 1] - y0, 0, 1)[:, None]
    corners = [xyz[y0, x0], xyz[y0, x0 + 1], xyz[y0 + 1, x0], xyz[y0 + 1, x0 + 1]]
    out = (1 - fy) * ((1 - fx) * corners[0] + fx * corners[1]) + fy * ((1 - fx) * corners[2] + fx * corners[3])
    z = np.stack([c @ w2c[2, :3] + w2c[2, 3] for c in corners], axis=1)
    ok = np.isfinite(z).all(axis=1)
    z = np.where(ok[:, None], z, 1.0)
    ok &= (z.min(axis=1) > 0) & (z.max(axis=1) <= DEPTH_SPREAD * z.min(axis=1))
    return out.astype(np.float64), ok


def correspondences(coords_world: np.ndarray, query: np.ndarray, views: list[SceneView], fine: FineMatcher | None,
                    use: np.ndarray, pixels: np.ndarray, window: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences for PnP: (M, 2) query pixels and (M, 3) world points, up to one per used
    cell and retrieved frame.

    ``coords_world`` (h, w, 3) the finest coordinate map, ``query`` (h, w, C) the query's unit
    descriptors of that level, ``use`` (h, w) the cells to use, ``pixels`` (h, w, 2) their centres;
    without ``fine`` the matched cell's own coordinate is used (no sub-cell position)."""
    level = len(STRIDES) - 1
    cells = np.flatnonzero(use.reshape(-1))
    x = coords_world.reshape(-1, 3)[cells]
    q = query.reshape(-1, query.shape[-1])[cells].astype(np.float32)
    pix = pixels.reshape(-1, 2)[cells]
    out_pix, out_pts = [], []
    for v in views:
        xyz = np.asarray(v.xyz[level])
        hs, ws = xyz.shape[:2]
        feats = as_float32(np.asarray(v.feats[level]).reshape(hs * ws, -1))   # once, not per gathered window
        w2c = invert_pose(v.pose)
        idx, inside = window_cells(x, v, level, window)                         # (P, d^2)
        inside &= np.isfinite(xyz.reshape(-1, 3)[idx, 0])
        corr = np.einsum("pc,pmc->pm", q, feats[idx])
        corr = np.where(inside, corr, -np.inf)
        best = np.argmax(corr, axis=1)
        found = np.isfinite(corr[np.arange(len(best)), best])
        cell = idx[np.arange(len(best)), best][found]
        if fine is None:
            pts, ok = xyz.reshape(-1, 3)[cell].astype(np.float64), np.ones(len(cell), bool)
        else:
            at = fine(feats[cell], q[found])
            pts, ok = interpolate(xyz, w2c, np.stack([CELL * (cell % ws), CELL * (cell // ws)], axis=1) + at)
        out_pix.append(pix[found][ok])
        out_pts.append(pts[ok])
    if not out_pix:
        return no_correspondences()
    return np.concatenate(out_pix).astype(np.float64), np.concatenate(out_pts)
