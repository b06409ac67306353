"""Ray-cast renderer: one exact ray per pixel against the room box and the object boxes.

Why ray casting: depth is then the exact z-depth of the first surface hit, so reprojection between
frames is consistent to float32 precision (what the training targets and the tests rely on), and a
vectorised numpy slab test over <= ~60 boxes is fast enough (objects are culled to their projected
screen rectangle first).

Conventions: pinhole intrinsics ``(fx, fy, cx, cy)`` in pixels with the pixel-centre convention
(the centre of the top-left pixel is (0, 0)); poses are camera-to-world 4x4, OpenCV camera axes
(x right, y down, z forward), metres, world z up (see :mod:`scenegen.layout`). Depth is z-depth
in metres (float32), 0 where there is none.

Textures of all faces live in one atlas with a 4-level mip pyramid per face and are sampled
trilinearly with ``cv2.remap`` (so far-away, minified surfaces do not alias differently from view
to view, which would hurt feature matching). Shading is Lambertian from point lights (no shadows)
plus ambient.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .layout import Layout, build_layout
from .textures import make_texture

N_LEVELS = 4          # mip levels per face texture (level L has density d / 2**L)
_GUTTER = 2           # replicated border around each texture in the atlas (bilinear safety)
_ATLAS_W = 4096
_NEAR = 1e-3          # metres; hits closer than this along z are ignored


@dataclass
class Hits:
    """Per-pixel result of :meth:`Room.raycast`; all arrays (H, W) float32 unless noted.

    Components are stored planar (``px, py, pz`` ...) because per-pixel maths on separate
    contiguous arrays is much faster in numpy than on a trailing axis of 3.
    """
    depth: np.ndarray          # z-depth in the camera frame, metres (> 0 everywhere: the room is closed)
    face: np.ndarray           # int32 global face index (6 * box + 2 * axis + side), see layout
    px: np.ndarray             # world coordinates of the hit, metres
    py: np.ndarray
    pz: np.ndarray
    attrs: np.ndarray          # (12, H, W) per-face attributes gathered: U, u0, V, v0, N, density
    cos_incidence: np.ndarray  # |cos| of the angle between ray and surface normal

    @property
    def points(self) -> np.ndarray:
        """(H, W, 3) world points of the hits."""
        return np.stack([self.px, self.py, self.pz], -1)

    @property
    def normals(self) -> np.ndarray:
        """(H, W, 3) world unit normals, pointing to the side the surface is seen from."""
        return np.moveaxis(self.attrs[8:11], 0, -1)


def _pack_atlas(images: list[np.ndarray]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Shelf-pack ``images`` (each already padded) into one RGB atlas; return it and (x, y) offsets."""
    order = sorted(range(len(images)), key=lambda i: -images[i].shape[0])
    pos = [None] * len(images)
    x = y = row_h = 0
    for i in order:
        h, w = images[i].shape[:2]
        if x + w > _ATLAS_W:
            x, y, row_h = 0, y + row_h, 0
        pos[i] = (x, y)
        x += w
        row_h = max(row_h, h)
    atlas = np.zeros((y + row_h, _ATLAS_W, 3), np.uint8)
    for img, (px, py) in zip(images, pos):
        atlas[py:py + img.shape[0], px:px + img.shape[1]] = img
    return atlas, pos


class Room:
    """A fully built room (geometry + textures + lights) that can render any pose.

    Build one with :meth:`Room.build` (deterministic in ``seed``); then :meth:`render` gives
    ``(rgb uint8 (H, W, 3), depth float32 (H, W) metres)`` for a camera-to-world ``pose``.
    """

    def __init__(self, layout: Layout, seed: int, photos: tuple[np.ndarray, ...] | None = None):
        self.layout = layout
        self.seed = seed
        self.photos = photos
        tex_seeds = np.random.SeedSequence([seed, 2]).spawn(6 * len(layout.boxes))
        frames, images, levels = [], [], []
        for b, box in enumerate(layout.boxes):
            for j, fr in enumerate(box.face_frames()):
                frames.append(fr)
                step = 2 ** (N_LEVELS - 1)
                if j in box.hidden:
                    img = np.full((step, step, 3), 90, np.uint8)
                else:
                    d = box.density
                    tw = int(np.ceil(fr["size_u"] * d / step)) * step
                    th = int(np.ceil(fr["size_v"] * d / step)) * step
                    img = make_texture(box.materials[j], np.random.default_rng(tex_seeds[6 * b + j]), th, tw, d, photos)
                pyr = [img]
                for _ in range(N_LEVELS - 1):
                    pyr.append(cv2.resize(pyr[-1], (pyr[-1].shape[1] // 2, pyr[-1].shape[0] // 2),
                                          interpolation=cv2.INTER_AREA))
                levels.append(pyr)
                images.extend(cv2.copyMakeBorder(p, _GUTTER, _GUTTER, _GUTTER, _GUTTER, cv2.BORDER_REPLICATE)
                              for p in pyr)
        self.atlas, pos = _pack_atlas(images)
        nf = len(frames)
        f32 = np.float32
        dens = np.repeat([box.density for box in layout.boxes], 6).astype(f32)
        # (12, F) table gathered per pixel in one go: U (3), P0.U, V (3), P0.V, N (3), density;
        # so that u = P.U - P0.U and v = P.V - P0.V (metres)
        self.face_table = np.array([[*f["U"], f["P0"] @ f["U"], *f["V"], f["P0"] @ f["V"], *f["N"], dens[i]]
                                    for i, f in enumerate(frames)], f32).T.copy()
        # per (face, level) tables, flattened as face * N_LEVELS + level
        self.lvl_scale = (dens[:, None] / (2.0 ** np.arange(N_LEVELS))[None]).reshape(-1).astype(f32)
        self.lvl_ox = np.array([p[0] + _GUTTER for p in pos], f32)
        self.lvl_oy = np.array([p[1] + _GUTTER for p in pos], f32)
        self.lvl_wmax = np.array([lv.shape[1] - 1 for pyr in levels for lv in pyr], f32)
        self.lvl_hmax = np.array([lv.shape[0] - 1 for pyr in levels for lv in pyr], f32)
        assert len(self.lvl_ox) == nf * N_LEVELS
        self._grid_cache: dict = {}

    @classmethod
    def build(cls, seed: int, photos: tuple[np.ndarray, ...] | None = None) -> "Room":
        """Random room for ``seed`` (layout and textures from independent, seeded streams); with
        ``photos``, some surfaces are photographs (:func:`scenegen.photos.load_photos`)."""
        layout = build_layout(np.random.default_rng(np.random.SeedSequence([seed, 1])))
        return cls(layout, seed, photos)

    # ------------------------------------------------------------------ geometry
    def _rays(self, intrinsics, width, height):
        """Normalised image coordinates ``(x/z, y/z)`` of every pixel centre, (H, W) float32 each.

        Cached for the last camera used (read-only arrays; replacing the cache is atomic, so
        concurrent renders from several threads stay correct).
        """
        key = (tuple(float(x) for x in intrinsics), int(width), int(height))
        cached = self._grid_cache.get(key)
        if cached is None:
            fx, fy, cx, cy = key[0]
            xn = ((np.arange(width, dtype=np.float64) - cx) / fx).astype(np.float32)
            yn = ((np.arange(height, dtype=np.float64) - cy) / fy).astype(np.float32)
            xn, yn = np.meshgrid(xn, yn)
            xn.flags.writeable = False
            yn.flags.writeable = False
            cached = (xn, yn)
            self._grid_cache = {key: cached}
        return cached

    def raycast(self, pose: np.ndarray, intrinsics, width: int, height: int) -> Hits:
        """First hit of every pixel's ray (geometry only, no colour).

        The camera centre must be strictly inside the room (else ``ValueError``); a centre inside
        an object sees through that object (trajectories keep clear of objects).
        """
        pose = np.asarray(pose, np.float64)
        r, c = pose[:3, :3], pose[:3, 3]
        xn, yn = self._rays(intrinsics, width, height)
        rf = r.astype(np.float32)
        # world ray directions with camera-frame z = 1, so the ray parameter t *is* the z-depth
        d = [rf[i, 0] * xn + rf[i, 1] * yn + rf[i, 2] for i in range(3)]
        for dk in d:  # exact zeros would make 0 * inf = NaN in the slab tests below
            dk[dk == 0] = np.float32(1e-12)
        size = self.layout.size
        if np.any(c <= 0) or np.any(c >= size):
            raise ValueError(f"camera centre {c} is outside the room [0, {size}]")
        # room: exit through the inner faces; per axis the plane ahead of the ray
        best = None
        for k in range(3):
            ahead = d[k] > 0
            tk = (np.where(ahead, np.float32(size[k] - c[k]), np.float32(-c[k]))) / d[k]
            fk = np.where(ahead, 2 * k + 1, 2 * k).astype(np.int32)
            if best is None:
                best, face = tk, fk
            else:
                closer = tk < best
                best = np.where(closer, tk, best)
                face = np.where(closer, fk, face)
        with np.errstate(divide="ignore", invalid="ignore"):
            for b, box in enumerate(self.layout.boxes[1:], start=1):
                win = self._screen_window(box, pose, intrinsics, width, height)
                if win is None:
                    continue
                y0, y1, x0, x1 = win
                self._hit_box(box, 6 * b, c, [dk[y0:y1, x0:x1] for dk in d],
                              best[y0:y1, x0:x1], face[y0:y1, x0:x1])
        attrs = np.take(self.face_table, face, axis=1)
        dn = d[0] * attrs[8] + d[1] * attrs[9] + d[2] * attrs[10]
        cos = np.abs(dn) / np.sqrt(xn * xn + yn * yn + 1)
        px, py, pz = (np.float32(c[k]) + best * d[k] for k in range(3))
        return Hits(depth=best, face=face, px=px, py=py, pz=pz, attrs=attrs, cos_incidence=cos)

    @staticmethod
    def _screen_window(box, pose, intrinsics, width, height):
        """Pixel rectangle (y0, y1, x0, x1) that contains the box's projection, or None if unseen.

        The box's 12 edges are clipped to the near plane first, so boxes the camera is partly
        behind still get a tight, conservative window.
        """
        fx, fy, cx, cy = intrinsics
        pc = (box.corners() - pose[:3, 3]) @ pose[:3, :3]  # (8, 3) camera frame
        z = pc[:, 2]
        near = 1e-2
        if np.all(z <= near):
            return None
        pts = [p for p in pc if p[2] > near]
        for i in range(8):
            for j in range(i + 1, 8):
                if bin(i ^ j).count("1") == 1 and (z[i] > near) != (z[j] > near):
                    a = (near - z[i]) / (z[j] - z[i])
                    pts.append(pc[i] + a * (pc[j] - pc[i]))
        pts = np.array(pts)
        u = fx * pts[:, 0] / pts[:, 2] + cx
        v = fy * pts[:, 1] / pts[:, 2] + cy
        x0, x1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, width)
        y0, y1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, height)
        if x1 <= x0 or y1 <= y0:
            return None
        return y0, y1, x0, x1

    @staticmethod
    def _hit_box(box, face_base, c, d, best, face):
        """Slab test of rays ``d`` (window views) against an (outside-seen) box; updates in place."""
        cs, sn = np.float32(np.cos(box.yaw)), np.float32(np.sin(box.yaw))
        o = box.rotation.T @ (c - box.centre)  # camera centre in box frame (float64 scalars)
        dl = [cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]]
        for dk in dl[:2]:
            dk[dk == 0] = np.float32(1e-12)
        tnear = tfar = axis = None
        for k in range(3):
            inv = np.float32(1.0) / dl[k]
            a = inv * np.float32(-o[k])
            b = np.abs(inv) * np.float32(box.half[k])
            tn, tf = a - b, a + b
            if tnear is None:
                tnear, tfar, axis = tn, tf, np.zeros(tn.shape, np.int32)
            else:
                bigger = tn > tnear
                tnear = np.where(bigger, tn, tnear)
                axis[bigger] = k
                tfar = np.minimum(tfar, tf)
        hit = (tnear <= tfar) & (tnear > _NEAR) & (tnear < best)
        if not hit.any():
            return
        # entering through the -half plane when the ray travels along +axis
        dax = np.where(axis == 0, dl[0], np.where(axis == 1, dl[1], dl[2]))
        fid = face_base + 2 * axis + (dax < 0)
        best[hit] = tnear[hit]
        face[hit] = fid[hit]

    # ------------------------------------------------------------------ appearance
    def _albedo(self, hits: Hits, fx: float) -> np.ndarray:
        """Trilinear texture lookup in the atlas; returns uint8 RGB (H, W, 3)."""
        a, f = hits.attrs, hits.face
        px, py, pz = hits.px, hits.py, hits.pz
        u = px * a[0] + py * a[1] + pz * a[2] - a[3]
        v = px * a[4] + py * a[5] + pz * a[6] - a[7]
        # texels per pixel at level 0: pixel footprint depth/fx (m) stretched by 1/sqrt(cos) when tilted
        fp = hits.depth * a[11] / (np.float32(fx) * np.sqrt(np.maximum(hits.cos_incidence, np.float32(0.02))))
        lod = np.clip(np.log2(np.maximum(fp, np.float32(1e-6))), 0, N_LEVELS - 1)
        l0 = np.minimum(lod.astype(np.int32), N_LEVELS - 2)
        frac = (lod - l0).astype(np.float32)
        samples = []
        for lv in (l0, l0 + 1):
            idx = f * N_LEVELS + lv
            sc = self.lvl_scale[idx]
            mx = np.clip(u * sc - np.float32(0.5), 0, self.lvl_wmax[idx]) + self.lvl_ox[idx]
            my = np.clip(v * sc - np.float32(0.5), 0, self.lvl_hmax[idx]) + self.lvl_oy[idx]
            samples.append(cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR))
        return cv2.blendLinear(samples[0], samples[1], 1 - frac, frac)

    def _shading(self, hits: Hits) -> list[np.ndarray]:
        """Lambertian irradiance per channel [R, G, B] (H, W): hemispherical ambient + point lights
        with a soft ``r0^2 / (r0^2 + d^2)`` falloff (no shadows), then a highlight roll-off."""
        a = hits.attrs
        nx, ny, nz = a[8], a[9], a[10]
        lay = self.layout
        # faces looking up get a bit more ambient (light bounced from the ceiling)
        amb = np.float32(lay.ambient) * (np.float32(0.85) + np.float32(0.15) * nz)
        shade = [amb.copy(), amb.copy(), amb]
        r0sq = np.float32(4.0)
        for light in lay.lights:
            lx = np.float32(light.position[0]) - hits.px
            ly = np.float32(light.position[1]) - hits.py
            lz = np.float32(light.position[2]) - hits.pz
            dist2 = lx * lx + ly * ly + lz * lz
            ndotl = (lx * nx + ly * ny + lz * nz) / np.sqrt(dist2)
            w = np.maximum(ndotl, 0) * (np.float32(1.3) * r0sq) / (r0sq + dist2)
            for ch in range(3):
                shade[ch] += w * np.float32(light.intensity[ch])
        # soft highlight roll-off (Reinhard, white point 2.5) so close lamps do not clip whole walls
        return [sh * np.float32(1.25) / (1 + sh * np.float32(0.4)) for sh in shade]

    def render(self, pose: np.ndarray, intrinsics, width: int, height: int, *,
               rng: np.random.Generator | None = None, gain: float = 1.0,
               kinect_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Render ``pose`` (camera-to-world 4x4) → ``(rgb (H, W, 3) uint8, depth (H, W) float32 m)``.

        Without ``rng`` the image is noise-free (only ``gain`` scales exposure) and the depth exact.
        With ``rng`` the photometric jitter is drawn from it: exposure gain x[0.95, 1.05] on top of
        ``gain``, white balance ±4 %, vignetting, sensor noise (sigma ~ 2 grey levels), slight optical blur. With
        ``kinect_noise`` (needs ``rng``, else a fixed one is used) depth gets Kinect-like corruption
        (see :func:`scenegen.kinect.corrupt_depth`).
        """
        fx = float(intrinsics[0])
        hits = self.raycast(pose, intrinsics, width, height)
        albedo = self._albedo(hits, fx)
        shade = self._shading(hits)
        gains = np.full(3, gain, np.float32)
        if rng is not None:
            gains *= np.float32(rng.uniform(0.95, 1.05)) * rng.uniform(0.96, 1.04, 3).astype(np.float32)
            xn, yn = self._rays(intrinsics, width, height)
            r2 = (xn * xn + yn * yn) * np.float32(fx * fx / (width * width / 4 + height * height / 4))
            vig = np.float32(1) - np.float32(rng.uniform(0.1, 0.3)) * r2  # 1 at the centre, lower in the corners
            shade = [sh * vig for sh in shade]
        factor = np.stack([sh * g for sh, g in zip(shade, gains)], -1)
        img = albedo * factor
        if rng is not None:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 0.7))  # optics / anti-aliasing
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rng.uniform(1.0, 3.0))
            img += np.float32(0.5)  # round to nearest on the cast below
        rgb = np.clip(img, 0, 255).astype(np.uint8)
        depth = hits.depth.astype(np.float32, copy=True)
        if kinect_noise:
            from .kinect import corrupt_depth
            depth = corrupt_depth(depth, hits.cos_incidence, rng if rng is not None else np.random.default_rng(0))
        return rgb, depth


def default_intrinsics(width: int, height: int, fov_deg: float = 60.0) -> tuple[float, float, float, float]:
    """Square-pixel pinhole with horizontal field of view ``fov_deg`` and the principal point at the
    image centre in the pixel-centre convention: ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``."""
    f = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    return float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0
