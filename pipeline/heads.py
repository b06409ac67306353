"""The learned heads, run by onnxruntime: Net_coords (one per level) and Net_conf (finest level).

Tensor contract (shared with ``model_export/nets.py``, NCHW float32):
* ``coords_l{level}.onnx``: ``volume`` (1, 4K, h, w) = K correlations then K x 3 candidate
  coordinates; ``query`` (1, 64, h, w) query features; ``prev`` (1, 3, h, w) the upsampled estimate
  of the level above in this level's absolute normalised units (zeros at level 0)
  -> ``pred`` (1, 3, h, w): absolute normalised coordinates at level 0, else the normalised residual
  relative to ``prev``.
* ``conf.onnx``: ``coords`` (1, 3, h, w) absolute normalised prediction, ``pixels`` (1, 2, h, w)
  pixel coordinates scaled to [-1, 1], ``corr`` (1, K, h, w) -> ``conf`` (1, 1, h, w) in [0, 1].
"""
from __future__ import annotations

import numpy as np

from .correlation import CostVolume


def _nchw(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a.transpose(2, 0, 1)[None], dtype=np.float32)


def volume_tensor(vol: CostVolume) -> np.ndarray:
    h, w, k = vol.corr.shape
    return np.concatenate([vol.corr, vol.coords.reshape(h, w, 3 * k)], axis=-1)


def pixel_grid(h: int, w: int) -> np.ndarray:
    """(h, w, 2) cell centres scaled to [-1, 1] (x, y)."""
    x = (np.arange(w, dtype=np.float32) + 0.5) / w * 2 - 1
    y = (np.arange(h, dtype=np.float32) + 0.5) / h * 2 - 1
    return np.stack(np.meshgrid(x, y), axis=-1)


class Heads:
    def __init__(self, coord_sessions: list, conf_session):
        self.coord_sessions = coord_sessions
        self.conf_session = conf_session

    def coords(self, vol: CostVolume, query: np.ndarray, prev_abs: np.ndarray) -> np.ndarray:
        """Normalised prediction (h, w, 3) for one level."""
        out = self.coord_sessions[vol.level].run(
            None, {"volume": _nchw(volume_tensor(vol)), "query": _nchw(query), "prev": _nchw(prev_abs)})[0]
        return out[0].transpose(1, 2, 0)

    def confidence(self, coords_abs: np.ndarray, corr: np.ndarray) -> np.ndarray:
        h, w = coords_abs.shape[:2]
        out = self.conf_session.run(None, {"coords": _nchw(coords_abs), "pixels": _nchw(pixel_grid(h, w)),
                                           "corr": _nchw(corr)})[0]
        return out[0, 0]
