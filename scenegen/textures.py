"""Procedural textures, made here from a seeded RNG (no downloaded images; training rooms may mix in
the CC0 / public-domain photographs of :mod:`scenegen.photos`).

Why: the demo scene and the training data must be matchable by a feature network across views, so
every surface needs rich, *non-repetitive* structure at several scales (a plain painted wall or a
perfect checkerboard gives ambiguous matches). Each generator below starts from a distinct material
(plaster, planks, tiles, marble, cardboard, ...) and then always adds multi-scale detail (noise,
stains, random shapes, printed text) so that no region of a few centimetres looks like another.

Conventions: a texture is an ``(h, w, 3)`` uint8 **RGB** image; row 0 is the face's ``v = 0`` edge,
column 0 its ``u = 0`` edge. Sizes are in texels; the caller picks them from the face size in metres
times a texels-per-metre density, so a texture is never tiled (tiling would repeat it).
All randomness comes from the ``rng`` argument (``np.random.Generator``) so output is deterministic.
"""
from __future__ import annotations

import string

import cv2
import numpy as np

from .photos import photo_patch

_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)
_CHARS = string.ascii_letters + string.digits + "  -+#%&"


# --------------------------------------------------------------------------- noise primitives
def fbm(rng: np.random.Generator, h: int, w: int, channels: int = 1, base_cells: float = 4.0,
        octaves: int = 5, persistence: float = 0.55, texels_per_cell: float | None = None) -> np.ndarray:
    """Fractal value noise in roughly [-1, 1], shape ``(h, w)`` or ``(h, w, channels)`` float32.

    Built like a Laplacian-pyramid synthesis: start from a small grid of uniform random values,
    repeatedly upsample (bicubic) to twice the resolution and add fresh random values with amplitude
    times ``persistence``, then upsample once to ``(h, w)``. Only the last resize touches the full
    texture, so this is cheap. ``base_cells`` is the number of cells of the coarsest octave along the
    longer side, or give ``texels_per_cell`` to fix its size in texels (so noise has the same
    physical scale on faces of different size).
    """
    if texels_per_cell is not None:
        base_cells = max(max(h, w) / texels_per_cell, 1.0)
    longer = max(h, w)

    def dims(cells):
        return (max(int(np.ceil(cells * h / longer)) + 3, 3), max(int(np.ceil(cells * w / longer)) + 3, 3))

    gh, gw = dims(base_cells)
    acc = rng.random((gh, gw, channels), dtype=np.float32) * 2 - 1
    amp, total, cells = 1.0, 1.0, base_cells
    for _ in range(octaves - 1):
        cells *= 2.0
        nh, nw = dims(cells)
        if nh > h or nw > w:  # finer than a texel: stop
            break
        acc = cv2.resize(acc, (nw, nh), interpolation=cv2.INTER_CUBIC).reshape(nh, nw, channels)
        amp *= persistence
        acc += amp * (rng.random((nh, nw, channels), dtype=np.float32) * 2 - 1)
        total += amp
    acc *= 2.0 / total  # value-noise sums are narrower than [-1, 1]; stretch a bit
    out = cv2.resize(acc, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, channels)
    return out[..., 0] if channels == 1 else out


def warp(img: np.ndarray, rng: np.random.Generator, amount: float, cells: float = 3.0) -> np.ndarray:
    """Displace ``img`` by a smooth noise field of up to ~``amount`` texels (breaks regularity)."""
    h, w = img.shape[:2]
    dx = fbm(rng, h, w, 1, cells, 3) * amount
    dy = fbm(rng, h, w, 1, cells, 3) * amount
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(img, xs + dx, ys + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def random_colour(rng: np.random.Generator, sat: tuple[float, float] = (0.1, 0.7),
                  val: tuple[float, float] = (0.3, 0.95), hue: tuple[float, float] = (0, 180)) -> np.ndarray:
    """An RGB colour in [0, 255] (float) drawn in HSV so saturation/brightness ranges are meaningful.

    ``hue`` is in OpenCV's 0..180 scale (wood is about 8..22).
    """
    hsv = np.array([[[rng.uniform(*hue), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _tinted(base: np.ndarray, rng, h, w, strength: float, texels_per_cell: float) -> np.ndarray:
    """``base`` colour modulated by fbm: ``strength`` is the relative brightness swing.

    Mostly luminance noise with a little chroma: real materials vary in brightness more than hue.
    """
    lum = fbm(rng, h, w, 1, texels_per_cell=texels_per_cell, octaves=7)[..., None]
    chroma = fbm(rng, h, w, 3, texels_per_cell=texels_per_cell * 2, octaves=3)
    return base * (1 + strength * (lum + 0.12 * chroma))


# --------------------------------------------------------------------------- overlays (in place, float32 RGB)
def _rand_text(rng, n: int) -> str:
    return "".join(rng.choice(list(_CHARS), size=n))


def add_text(img: np.ndarray, rng, n_lines: int, region=None, colour=None,
             density: float | None = None, height_m: tuple[float, float] = (0.02, 0.08)) -> None:
    """Print random strings (Hershey fonts) inside ``region`` (x0, y0, x1, y1): dense, unique detail.

    With ``density`` (texels/m) letters are ``height_m`` tall (metres); otherwise they scale with
    the region (for posters and labels of any size).
    """
    h, w = img.shape[:2]
    x0, y0, x1, y1 = region if region is not None else (0, 0, w, h)
    if x1 - x0 < 12 or y1 - y0 < 12:
        return
    for _ in range(n_lines):
        if density is not None:
            scale = rng.uniform(*height_m) * density / 22.0  # Hershey capitals are ~22 px at scale 1
        else:
            scale = rng.uniform(0.3, 1.2) * min(1.0, (y1 - y0) / 60)
        font = int(rng.choice(_FONTS))
        txt = _rand_text(rng, int(rng.integers(3, 14)))
        col = colour if colour is not None else random_colour(rng, (0, 0.9), (0.0, 0.6))
        scale = max(scale, 0.25)
        thick = 1 if scale < 0.6 else int(rng.integers(1, 3))
        (tw, th), base = cv2.getTextSize(txt, font, scale, thick)
        ox = int(rng.integers(x0, max(x0 + 1, x1 - 20)))
        oy = int(rng.integers(y0 + 10, max(y0 + 11, y1)))
        # putText only draws on uint8: draw a coverage mask over the text's box, blend in float
        bx0, by0 = max(ox - 2, 0), max(oy - th - 4, 0)
        bx1, by1 = min(ox + tw + 4, w), min(oy + base + 4, h)
        if bx1 <= bx0 or by1 <= by0:
            continue
        mask = np.zeros((by1 - by0, bx1 - bx0), np.uint8)
        cv2.putText(mask, txt, (ox - bx0, oy - by0), font, scale, 255, thick, cv2.LINE_AA)
        m = (mask.astype(np.float32) / 255)[..., None]
        img[by0:by1, bx0:bx1] = img[by0:by1, bx0:bx1] * (1 - m) + col * m


def add_shapes(img: np.ndarray, rng, n: int, size_range: tuple[float, float], region=None,
               alpha_range=(0.5, 1.0)) -> None:
    """Scatter random circles, rectangles, lines, polygons (blobs), rings and scribbles.

    Each shape is drawn on a copy of its own bounding box only and alpha-blended back, so the cost
    does not grow with the texture size.
    """
    h, w = img.shape[:2]
    x0, y0, x1, y1 = region if region is not None else (0, 0, w, h)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return
    for _ in range(n):
        s = rng.uniform(*size_range)
        cx, cy = rng.uniform(x0, x1), rng.uniform(y0, y1)
        col = random_colour(rng, (0.0, 0.9), (0.05, 1.0)).tolist()
        kind = rng.integers(0, 6)
        alpha = rng.uniform(*alpha_range)
        r = int(1.2 * s) + 4
        ys, ye = max(int(cy) - r, 0), min(int(cy) + r, h)
        xs, xe = max(int(cx) - r, 0), min(int(cx) + r, w)
        if ye <= ys or xe <= xs:
            continue
        crop = img[ys:ye, xs:xe]
        layer = crop.copy()
        cx, cy = cx - xs, cy - ys  # crop coordinates
        if kind == 0:
            cv2.circle(layer, (int(cx), int(cy)), max(int(s / 2), 1), col, -1, cv2.LINE_AA)
        elif kind == 1:
            box = cv2.boxPoints(((cx, cy), (s, s * rng.uniform(0.2, 1.0)), rng.uniform(0, 180)))
            cv2.fillConvexPoly(layer, box.astype(np.int32), col, cv2.LINE_AA)
        elif kind == 2:
            a = rng.uniform(0, np.pi)
            p1 = (int(cx - s * np.cos(a)), int(cy - s * np.sin(a)))
            p2 = (int(cx + s * np.cos(a)), int(cy + s * np.sin(a)))
            cv2.line(layer, p1, p2, col, max(int(s * rng.uniform(0.03, 0.15)), 1), cv2.LINE_AA)
        elif kind == 3:  # irregular blob: star-shaped polygon with random radii
            k = int(rng.integers(5, 11))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = s / 2 * rng.uniform(0.4, 1.0, k)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(layer, [pts], col, cv2.LINE_AA)
        elif kind == 4:
            cv2.ellipse(layer, ((cx, cy), (s, s * rng.uniform(0.3, 1.0)), rng.uniform(0, 180)), col,
                        max(int(s * 0.08), 1), cv2.LINE_AA)
        else:  # scribble: random polyline
            k = int(rng.integers(3, 8))
            pts = np.stack([cx + np.cumsum(rng.normal(0, s / 3, k)), cy + np.cumsum(rng.normal(0, s / 3, k))], 1)
            cv2.polylines(layer, [pts.astype(np.int32)], False, col, max(int(s * 0.04), 1), cv2.LINE_AA)
        crop *= 1 - alpha
        crop += alpha * layer


def add_stains(img: np.ndarray, rng, amount: float) -> None:
    """Large soft dark/light patches (dirt, sun-fading) so big surfaces have low-frequency variation."""
    h, w = img.shape[:2]
    n = fbm(rng, h, w, 1, base_cells=rng.uniform(2, 5), octaves=4)
    img *= (1 + amount * np.clip(n, -1, 1))[..., None]


def poster(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A framed picture of random shapes and text on a coloured background (a highly textured patch)."""
    img = _tinted(random_colour(rng, (0.2, 0.9), (0.3, 1.0)), rng, h, w, 0.4, max(h, w) / 3)
    s = max(h, w)
    add_shapes(img, rng, int(rng.integers(6, 16)), (s * 0.15, s * 0.6), alpha_range=(0.7, 1.0))
    add_shapes(img, rng, int(rng.integers(10, 30)), (s * 0.03, s * 0.15))
    if rng.random() < 0.7:
        add_text(img, rng, int(rng.integers(1, 5)))
    frame = int(rng.integers(1, max(2, s // 25)))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), random_colour(rng, (0, 0.5), (0, 0.5)).tolist(), frame)
    return img


# --------------------------------------------------------------------------- materials (float32 RGB)
def plaster(rng, h, w, d):
    """Painted plaster / wallpaper: tinted noise, optional warped (non-periodic) pattern, stains."""
    img = _tinted(random_colour(rng, (0.05, 0.4), (0.55, 0.95)), rng, h, w, 0.15, 0.5 * d)
    img *= 1 + 0.06 * fbm(rng, h, w, 1, texels_per_cell=0.02 * d + 2, octaves=2)[..., None]  # grain
    if rng.random() < 0.75:  # wallpaper: noise-warped stripes or dots with a second colour
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        period = rng.uniform(0.06, 0.25) * d
        ang = rng.uniform(0, np.pi)
        coord = xs * np.cos(ang) + ys * np.sin(ang) + fbm(rng, h, w, 1, texels_per_cell=0.7 * d) * period * 2
        pat = 0.5 + 0.5 * np.sin(coord * 2 * np.pi / period)
        if rng.random() < 0.5:
            coord2 = -xs * np.sin(ang) + ys * np.cos(ang) + fbm(rng, h, w, 1, texels_per_cell=0.9 * d) * period
            pat = pat * (0.5 + 0.5 * np.sin(coord2 * 2 * np.pi / (period * rng.uniform(0.6, 1.6))))
        col2 = random_colour(rng, (0.1, 0.6), (0.3, 0.9))
        m = (np.clip(pat, 0, 1) ** rng.uniform(1, 4) * rng.uniform(0.2, 0.5))[..., None]
        img = img * (1 - m) + col2 * m * (1 + 0.2 * fbm(rng, h, w, 1, texels_per_cell=0.2 * d)[..., None])
    add_stains(img, rng, 0.12)
    area = h * w / d ** 2  # m^2
    add_shapes(img, rng, int(area * 6), (0.02 * d, 0.12 * d), alpha_range=(0.15, 0.6))
    return img


def planks(rng, h, w, d):
    """Wooden planks along ``u``: per-plank tint, grain from warped rings, dark gaps, staggered ends."""
    base = random_colour(rng, (0.3, 0.7), (0.35, 0.85), hue=(8, 22))
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pw = rng.uniform(0.1, 0.25) * d  # plank width in texels
    row = np.floor(ys / pw).astype(np.int32)
    n_rows = int(row.max()) + 1
    plank_len = rng.uniform(0.8, 2.0) * d
    shift = rng.uniform(0, plank_len, n_rows + 1).astype(np.float32)
    col_idx = np.floor((xs + shift[row]) / plank_len).astype(np.int32)
    pid = row * 1000 + col_idx
    tint = rng.uniform(0.7, 1.25, (n_rows + 1) * 1000 + 1000).astype(np.float32)
    grain_n = fbm(rng, h, w, 1, texels_per_cell=0.3 * d, octaves=4)
    grain = 0.5 + 0.5 * np.sin((ys + grain_n * 0.4 * d + xs * 0.02) * 2 * np.pi / (0.012 * d + 1.5)
                               + pid.astype(np.float32))
    img = base * (tint[pid] * (0.8 + 0.25 * grain))[..., None]
    img *= 1 + 0.15 * fbm(rng, h, w, 1, texels_per_cell=0.1 * d)[..., None]
    gap = (np.abs(ys - (row + 0.5) * pw) > pw * 0.5 - 1.2) | (np.abs(((xs + shift[row]) % plank_len)) < 1.5)
    img[gap] *= 0.35
    # knots
    for _ in range(int(h * w / d ** 2 * 3)):
        cv2.ellipse(img, ((float(rng.uniform(0, w)), float(rng.uniform(0, h))),
                          (float(rng.uniform(0.01, 0.04) * d), float(rng.uniform(0.01, 0.02) * d)), 0),
                    (base * 0.4).tolist(), -1, cv2.LINE_AA)
    add_stains(img, rng, 0.1)
    return img


def tiles(rng, h, w, d):
    """Tiles with jittered size, colour and grout; a few odd or patterned tiles; stains on top.

    Deliberately not a clean checkerboard: per-tile brightness, rare replacement tiles and a noise
    warp of the whole grid make every tile neighbourhood distinct.
    """
    size = rng.uniform(0.15, 0.5) * d
    c1 = random_colour(rng, (0.0, 0.4), (0.45, 0.95))
    c2 = random_colour(rng, (0.0, 0.5), (0.25, 0.9)) if rng.random() < 0.5 else c1 * rng.uniform(0.6, 0.9)
    two_tone = rng.random() < 0.5
    img = np.zeros((h, w, 3), np.float32)
    nty, ntx = int(np.ceil(h / size)), int(np.ceil(w / size))
    patterned = []
    jit = rng.uniform(0.8, 1.2, (nty, ntx, 1)).astype(np.float32) * rng.uniform(0.95, 1.05, (nty, ntx, 3))
    for ty in range(nty):
        for tx in range(ntx):
            ys, xs = int(ty * size), int(tx * size)
            ye, xe = min(int((ty + 1) * size), h), min(int((tx + 1) * size), w)
            odd = rng.random()
            col = c2 if (two_tone and (tx + ty) % 2) else c1
            if odd < 0.06:
                col = random_colour(rng, (0.1, 0.7), (0.2, 0.9))
            img[ys:ye, xs:xe] = col * jit[ty, tx]
            if odd > 0.85:
                patterned.append((xs, ys, xe, ye))
    for region in patterned:  # after all tiles are laid, so shapes may overlap the neighbours
        add_shapes(img, rng, int(rng.integers(1, 4)), (size * 0.2, size * 0.7), region)
    img *= 1 + 0.12 * fbm(rng, h, w, 1, texels_per_cell=0.1 * d, octaves=5)[..., None]
    grout = random_colour(rng, (0, 0.2), (0.15, 0.6))
    gw = max(1, int(0.006 * d))
    for ty in range(nty + 1):
        cv2.line(img, (0, int(ty * size)), (w, int(ty * size)), grout.tolist(), gw)
    for tx in range(ntx + 1):
        cv2.line(img, (int(tx * size), 0), (int(tx * size), h), grout.tolist(), gw)
    img = warp(img, rng, 0.01 * d)
    add_stains(img, rng, 0.2)
    add_shapes(img, rng, int(h * w / d ** 2 * 4), (0.01 * d, 0.06 * d), alpha_range=(0.2, 0.6))
    return img


def marble(rng, h, w, d):
    """Marble/stone: turbulent sine veins (noise-warped) over a tinted base."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    ang = rng.uniform(0, np.pi)
    turb = np.abs(fbm(rng, h, w, 1, texels_per_cell=0.8 * d, octaves=6))
    v = np.sin((xs * np.cos(ang) + ys * np.sin(ang)) / (rng.uniform(0.1, 0.3) * d) + turb * rng.uniform(3, 7))
    veins = np.abs(v) ** rng.uniform(0.2, 0.5)
    base = random_colour(rng, (0.0, 0.4), (0.5, 0.95))
    vein_col = random_colour(rng, (0.0, 0.6), (0.05, 0.5))
    m = (1 - veins)[..., None]
    img = base * (1 - m) + vein_col * m
    img *= 1 + 0.12 * fbm(rng, h, w, 1, texels_per_cell=0.05 * d, octaves=4)[..., None]
    add_shapes(img, rng, int(h * w / d ** 2 * 10), (0.005 * d, 0.03 * d), alpha_range=(0.3, 0.7))
    return img


def carpet(rng, h, w, d):
    """Carpet/rug: strong fine noise plus a large random pattern and a border."""
    img = _tinted(random_colour(rng, (0.1, 0.6), (0.25, 0.7)), rng, h, w, 0.35, 0.15 * d)
    add_shapes(img, rng, int(h * w / d ** 2 * 10), (0.05 * d, 0.5 * d), alpha_range=(0.25, 0.6))
    img *= 1 + 0.2 * fbm(rng, h, w, 1, texels_per_cell=0.01 * d + 2, octaves=2)[..., None]
    return img


def painted(rng, h, w, d):
    """Painted/laminated furniture: tinted noise, scratches, stickers, labels (random shapes + text)."""
    img = _tinted(random_colour(rng, (0.1, 0.8), (0.2, 0.9)), rng, h, w, 0.3, 0.3 * d)
    area = h * w / d ** 2
    add_shapes(img, rng, int(area * 25) + 3, (0.02 * d, 0.2 * d), alpha_range=(0.3, 0.9))
    add_text(img, rng, int(area * 4) + 1, density=d)
    add_stains(img, rng, 0.1)
    return img


def wood(rng, h, w, d):
    """Solid wood: warped ring grain along u, with knots and small marks."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    base = random_colour(rng, (0.3, 0.75), (0.3, 0.85), hue=(8, 22))
    n = fbm(rng, h, w, 1, texels_per_cell=0.4 * d, octaves=5)
    ang = rng.uniform(-0.1, 0.1)
    coord = ys * np.cos(ang) + xs * np.sin(ang) + n * rng.uniform(0.05, 0.15) * d
    rings = 0.5 + 0.5 * np.sin(coord * 2 * np.pi / (rng.uniform(0.02, 0.05) * d + 3))
    img = base * (0.7 + 0.4 * rings ** 3)[..., None]
    img *= 1 + 0.15 * fbm(rng, h, w, 1, texels_per_cell=0.06 * d, octaves=4)[..., None]
    add_shapes(img, rng, int(h * w / d ** 2 * 15) + 2, (0.01 * d, 0.08 * d), alpha_range=(0.2, 0.6))
    add_stains(img, rng, 0.1)
    return img


def cardboard(rng, h, w, d):
    """Cardboard box: brownish noise, tape stripe, printed labels and text."""
    base = np.array([185, 145, 100], np.float32) * rng.uniform(0.75, 1.15, 3)
    img = _tinted(base, rng, h, w, 0.2, 0.1 * d)
    if rng.random() < 0.7:
        y = int(rng.uniform(0.3, 0.7) * h)
        cv2.rectangle(img, (0, y - int(0.02 * d)), (w, y + int(0.02 * d)), (200, 190, 150), -1)
    for _ in range(int(rng.integers(1, 4))):
        lw, lh = int(rng.uniform(0.2, 0.6) * w), int(rng.uniform(0.15, 0.5) * h)
        x0, y0 = int(rng.uniform(0, w - lw)), int(rng.uniform(0, h - lh))
        img[y0:y0 + lh, x0:x0 + lw] = poster(rng, lh, lw) if rng.random() < 0.5 else \
            _tinted(random_colour(rng, (0, 0.2), (0.8, 1.0)), rng, lh, lw, 0.08, 0.05 * d)
        add_text(img, rng, int(rng.integers(1, 5)), (x0, y0, x0 + lw, y0 + lh))
    add_text(img, rng, int(rng.integers(1, 4)), density=d, height_m=(0.02, 0.1))
    return img


def books(rng, h, w, d):
    """A shelf front: vertical spines of random widths/colours with titles."""
    img = np.zeros((h, w, 3), np.float32)
    x = 0
    while x < w:
        bw = int(rng.uniform(0.015, 0.07) * d) + 2
        img[:, x:x + bw] = random_colour(rng, (0.2, 0.9), (0.15, 0.9))
        top = int(rng.uniform(0, 0.3) * h)
        img[:top, x:x + bw] *= 0.3
        x += bw
    img *= 1 + 0.15 * fbm(rng, h, w, 1, texels_per_cell=0.05 * d, octaves=4)[..., None]
    add_text(img, rng, int(w / d * 8) + 2, density=d, height_m=(0.015, 0.04))
    add_shapes(img, rng, int(w * h / d ** 2 * 20) + 2, (0.005 * d, 0.03 * d))
    return img


def ceiling(rng, h, w, d):
    """Suspended ceiling: panels with irregular perforation noise, fixtures and vents."""
    img = tiles(rng, h, w, d) * 0.3 + _tinted(random_colour(rng, (0, 0.1), (0.75, 0.95)), rng, h, w, 0.2, 0.1 * d) * 0.7
    area = h * w / d ** 2
    for _ in range(int(area * 0.6) + 2):
        fw, fh = int(rng.uniform(0.2, 1.2) * d), int(rng.uniform(0.1, 0.6) * d)
        x0, y0 = int(rng.uniform(0, max(1, w - fw))), int(rng.uniform(0, max(1, h - fh)))
        col = random_colour(rng, (0, 0.2), (0.2, 1.0))
        cv2.rectangle(img, (x0, y0), (x0 + fw, y0 + fh), col.tolist(), -1)
        for k in range(int(rng.integers(2, 8))):  # vent slats / lamp ribs
            yy = y0 + int((k + 0.5) * fh / 8)
            cv2.line(img, (x0, yy), (x0 + fw, yy), (col * 0.5).tolist(), max(1, int(0.01 * d)))
    add_shapes(img, rng, int(area * 8), (0.02 * d, 0.15 * d), alpha_range=(0.2, 0.6))
    return img


MATERIALS = {
    "plaster": plaster, "planks": planks, "tiles": tiles, "marble": marble, "carpet": carpet,
    "painted": painted, "wood": wood, "cardboard": cardboard, "books": books, "ceiling": ceiling,
}


def wall_texture(rng, h, w, d, photos=None) -> np.ndarray:
    """A wall: plaster/wallpaper plus posters (half of them photographs, given ``photos``), shelves of
    books, a door, sockets, writing."""
    img = plaster(rng, h, w, d)
    width_m = w / d
    placed = []
    for _ in range(int(width_m * rng.uniform(2.0, 3.5)) + 1):
        pw, ph = int(rng.uniform(0.25, 1.1) * d), int(rng.uniform(0.25, 0.9) * d)
        if pw >= w or ph >= h:
            continue
        for _try in range(10):
            x0, y0 = int(rng.uniform(0, w - pw)), int(rng.uniform(0, h - ph))
            if all(x0 + pw < a or a + c < x0 or y0 + ph < b or b + e < y0 for a, b, c, e in placed):
                break
        else:
            continue
        placed.append((x0, y0, pw, ph))
        if photos is not None and rng.random() < 0.5:
            img[y0:y0 + ph, x0:x0 + pw] = photo_patch(rng, photos, ph, pw)
            continue
        r = rng.random()
        patch = poster(rng, ph, pw) if r < 0.6 else books(rng, ph, pw, d) if r < 0.8 else marble(rng, ph, pw, d)
        img[y0:y0 + ph, x0:x0 + pw] = patch
    add_text(img, rng, int(width_m * 2), density=d, height_m=(0.03, 0.12))
    add_shapes(img, rng, int(width_m * 6), (0.03 * d, 0.08 * d), alpha_range=(0.6, 1.0))  # sockets, marks
    return img


def make_texture(kind: str, rng: np.random.Generator, h: int, w: int, density: float,
                 photos: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """Texture ``kind`` (``"wall"`` or a key of :data:`MATERIALS`) of ``h x w`` texels, uint8 RGB.

    ``density`` is texels per metre: generators use it so bricks, grain and text have physical
    sizes independent of the face size. With ``photos`` (:func:`scenegen.photos.load_photos`) half
    of a wall's pictures are photographs and a third of the other faces are one; without, the
    output is exactly the procedural one (the same random draws).
    """
    h, w = max(int(h), 4), max(int(w), 4)
    if kind == "wall":
        img = wall_texture(rng, h, w, density, photos)
    elif photos is not None and kind != "ceiling" and rng.random() < 1 / 3:
        img = photo_patch(rng, photos, h, w)
    else:
        img = MATERIALS[kind](rng, h, w, density)
    return np.clip(img, 0, 255).astype(np.uint8)
