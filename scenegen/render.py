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
    """Per-pixel result of :meth:`Room.raycast` (all (H, W)): z-depth (m), face id, world point."""
    depth: np.ndarray      # float32, z-depth in the camera frame, metres (> 0 everywhere: the room is closed)
    face: np.ndarray       # int32, global face index (6 * box + 2 * axis + side)
    points: np.ndarray     # float32 (H, W, 3) world coordinates of the hit
    normals: np.ndarray    # float32 (H, W, 3) world unit normal of the face, towards the camera side
    cos_incidence: np.ndarray  # float32, |cos| of the angle between ray and normal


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

    def __init__(self, layout: Layout, seed: int):
        self.layout = layout
        self.seed = seed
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
                    img = make_texture(box.materials[j], np.random.default_rng(tex_seeds[6 * b + j]), th, tw, d)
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
        self.face_n = np.array([f["N"] for f in frames], f32)          # (F, 3)
        self.face_u = np.array([f["U"] for f in frames], f32)
        self.face_v = np.array([f["V"] for f in frames], f32)
        self.face_u0 = np.array([f["P0"] @ f["U"] for f in frames], f32)  # u of the world origin offset
        self.face_v0 = np.array([f["P0"] @ f["V"] for f in frames], f32)
        dens = np.repeat([box.density for box in layout.boxes], 6).astype(f32)
        # per (face, level) tables, flattened as face * N_LEVELS + level
        self.lvl_scale = (dens[:, None] / (2.0 ** np.arange(N_LEVELS))[None]).reshape(-1).astype(f32)
        self.lvl_ox = np.array([p[0] + _GUTTER for p in pos], f32)
        self.lvl_oy = np.array([p[1] + _GUTTER for p in pos], f32)
        self.lvl_wmax = np.array([lv.shape[1] - 1 for pyr in levels for lv in pyr], f32)
        self.lvl_hmax = np.array([lv.shape[0] - 1 for pyr in levels for lv in pyr], f32)
        self.face_density = dens
        assert len(self.lvl_ox) == nf * N_LEVELS
        self._grid_cache: dict = {}

    @classmethod
    def build(cls, seed: int) -> "Room":
        """Random room for ``seed`` (layout and textures from independent, seeded streams)."""
        layout = build_layout(np.random.default_rng(np.random.SeedSequence([seed, 1])))
        return cls(layout, seed)

    # ------------------------------------------------------------------ geometry
    def _rays(self, intrinsics, width, height):
        key = (tuple(float(x) for x in intrinsics), width, height)
        if key not in self._grid_cache:
            fx, fy, cx, cy = key[0]
            xn = ((np.arange(width, dtype=np.float64) - cx) / fx).astype(np.float32)
            yn = ((np.arange(height, dtype=np.float64) - cy) / fy).astype(np.float32)
            xn, yn = np.meshgrid(xn, yn)
            self._grid_cache = {key: (xn, yn)}  # keep one entry: callers use one size at a time
        return self._grid_cache[key]

    def raycast(self, pose: np.ndarray, intrinsics, width: int, height: int) -> Hits:
        """First hit of every pixel's ray. The camera centre must be inside the room."""
        pose = np.asarray(pose, np.float64)
        r, c = pose[:3, :3], pose[:3, 3]
        xn, yn = self._rays(intrinsics, width, height)
        rf = r.astype(np.float32)
        # world ray directions with camera-frame z = 1, so the ray parameter t *is* the z-depth
        d = [rf[i, 0] * xn + rf[i, 1] * yn + rf[i, 2] for i in range(3)]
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
        pts = np.stack([np.float32(c[k]) + best * d[k] for k in range(3)], -1)
        n = self.face_n[face]
        dn = (d[0] * n[..., 0] + d[1] * n[..., 1] + d[2] * n[..., 2])
        cos = np.abs(dn) / np.sqrt(xn * xn + yn * yn + 1)
        return Hits(depth=best, face=face, points=pts, normals=n, cos_incidence=cos)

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
        """Trilinear texture lookup in the atlas; returns float32 RGB (H, W, 3) in [0, 255]."""
        f, p = hits.face, hits.points
        u = p[..., 0] * self.face_u[f, 0] + p[..., 1] * self.face_u[f, 1] + p[..., 2] * self.face_u[f, 2] - self.face_u0[f]
        v = p[..., 0] * self.face_v[f, 0] + p[..., 1] * self.face_v[f, 1] + p[..., 2] * self.face_v[f, 2] - self.face_v0[f]
        # texels per pixel at level 0: pixel footprint t/fx (m) stretched by 1/sqrt(cos) on tilted faces
        fp = hits.depth / np.float32(fx) * self.face_density[f] / np.sqrt(np.maximum(hits.cos_incidence, 0.02))
        lod = np.clip(np.log2(np.maximum(fp, 1e-6)), 0, N_LEVELS - 1)
        l0 = np.minimum(lod.astype(np.int32), N_LEVELS - 2)
        frac = (lod - l0)[..., None]
        out = None
        for lv in (l0, l0 + 1):
            idx = f * N_LEVELS + lv
            s = self.lvl_scale[idx]
            mx = np.clip(u * s - 0.5, 0, self.lvl_wmax[idx]) + self.lvl_ox[idx]
            my = np.clip(v * s - 0.5, 0, self.lvl_hmax[idx]) + self.lvl_oy[idx]
            smp = cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR).astype(np.float32)
            out = smp * (1 - frac) if out is None else out + smp * frac
        return out

    def _shading(self, hits: Hits) -> np.ndarray:
        """Lambertian irradiance (H, W, 3): ambient + sum of point lights with soft 1/r^2 falloff."""
        p, n = hits.points, hits.normals
        lay = self.layout
        # hemispherical ambient: faces looking up get a bit more (light bounced from the ceiling)
        amb = np.float32(lay.ambient) * (np.float32(0.85) + np.float32(0.15) * n[..., 2])
        shade = np.repeat(amb[..., None], 3, axis=-1)
        r0sq = np.float32(4.0)
        for light in lay.lights:
            lv = light.position.astype(np.float32) - p
            dist2 = (lv * lv).sum(-1)
            ndotl = (lv * n).sum(-1) / np.sqrt(dist2)
            w = np.maximum(ndotl, 0) * (r0sq / (r0sq + dist2)) * np.float32(1.6)
            shade += w[..., None] * light.intensity.astype(np.float32)
        return shade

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
        img = self._albedo(hits, fx)
        img *= self._shading(hits)
        if rng is not None:
            gain = gain * rng.uniform(0.95, 1.05)
            wb = rng.uniform(0.96, 1.04, 3).astype(np.float32)
            img *= np.float32(gain) * wb
            xn, yn = self._rays(intrinsics, width, height)
            vig = np.float32(1) - np.float32(rng.uniform(0.1, 0.3)) * (xn * xn + yn * yn) * np.float32(fx * fx / (width * width / 4 + height * height / 4))
            img *= vig[..., None]
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 0.7))
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rng.uniform(1.0, 3.0))
        elif gain != 1.0:
            img *= np.float32(gain)
        rgb = np.clip(img, 0, 255).astype(np.uint8) if rng is None else np.clip(img + 0.5, 0, 255).astype(np.uint8)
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
