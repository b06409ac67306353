"""Real photographs as textures for generated training rooms: the ones scikit-image ships in its wheel
whose licence is CC0 or public domain (checked in each function's docstring, listed below).

Why: procedural patterns alone teach the heads a world of noise, stripes and printed text; real
photographs bring the statistics of real surfaces (bricks, gravel, a cat's fur, porcelain, crowds of
galaxies). They are used only for *training* rooms (``generate_scene(..., photos=True)``); the demo
scene stays procedural, so the server needs no scikit-image.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

# name in skimage.data -> (licence, source), as the docstrings of scikit-image 0.26 state them
PHOTOS = {
    "brick": ("CC0", "CC0Textures, Bricks25"),
    "gravel": ("CC0", "CC0Textures, Gravel04"),
    "grass": ("CC0", "DeviantArt, linolafett, Grass-01"),
    "coffee": ("CC0", "Rachel Michetti, Pikolo Espresso Bar"),
    "chelsea": ("CC0", "Stefan van der Walt"),
    "camera": ("CC0", "Lav Varshney"),
    "astronaut": ("public domain (NASA, no known copyright restrictions)", "NASA Great Images"),
    "rocket": ("public domain (SpaceX)", "SpaceX Photos"),
    "hubble_deep_field": ("public domain (NASA)", "HubbleSite"),
}


class PhotosUnavailable(RuntimeError):
    pass


@lru_cache(maxsize=1)
def load_photos() -> tuple[np.ndarray, ...]:
    """The photographs as uint8 RGB arrays (grey ones replicated to three channels)."""
    try:
        import skimage.data
    except ImportError as e:
        raise PhotosUnavailable("photo textures need scikit-image: pip install -e '.[train]'") from e
    out = []
    for name in PHOTOS:
        img = np.asarray(getattr(skimage.data, name)())
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        out.append(np.ascontiguousarray(img[..., :3], np.uint8))
    return tuple(out)


def photo_patch(rng: np.random.Generator, photos: tuple[np.ndarray, ...], h: int, w: int) -> np.ndarray:
    """An ``h x w`` float32 RGB patch: a random crop of a random photograph (random scale, flip,
    colour tint and gain), resized to the patch. Never tiled."""
    img = photos[int(rng.integers(len(photos)))]
    ph, pw = img.shape[:2]
    aspect = w / max(h, 1)
    scale = rng.uniform(0.4, 1.0)
    ch = int(max(8, min(ph, pw / aspect) * scale))
    cw = int(max(8, min(pw, ch * aspect)))
    y0, x0 = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
    crop = img[y0:y0 + ch, x0:x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if ch > h else cv2.INTER_LINEAR
    patch = cv2.resize(np.ascontiguousarray(crop), (max(w, 1), max(h, 1)), interpolation=interp).astype(np.float32)
    tint = rng.uniform(0.75, 1.25, 3).astype(np.float32) * rng.uniform(0.7, 1.2)
    return patch * tint
