"""Uploaded bytes -> one validated RGB-D frame.

:func:`make_frame` is the *single* validation path: the HTTP upload and the archive import both call
it, so a frame is accepted or refused for the same reasons (and with the same messages) either way.

Conventions (see :mod:`pipeline.camera`): RGB images are ``(H, W, 3)`` uint8 in RGB order; depth maps
are ``(H, W)`` float32 metres along the optical axis of the *image* camera, 0 = no depth; poses are
camera-to-world 4x4, metres.

Decompression bombs: a 100 kB PNG can claim 50 000 x 50 000 pixels. We read the width and height from
the file header (PNG IHDR, JPEG SOF, WebP, BMP) and refuse oversized images *before* OpenCV allocates
anything; formats whose header we do not parse are refused outright rather than decoded blindly.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from numbers import Real

import cv2
import numpy as np

from . import lens
from .camera import Intrinsics, parse_pose
from .errors import InputError

DEFAULT_MAX_PIXELS = 40_000_000
"""Largest accepted image, in pixels (about 7700 x 5200); an RGB image this size is 120 MB decoded."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...); not C4/C8/CC.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


MIN_VALID_DEPTH = 0.01   # a frame whose depth covers less of the image has no geometry to offer


@dataclass
class RGBDFrame:
    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth_m: np.ndarray  # (H, W) float32 metres in the *image* camera, 0 = no depth
    pose: np.ndarray  # (4, 4) float64 camera-to-world (validated by parse_pose)
    intrinsics: Intrinsics  # of the image
    name: str | None = None  # e.g. "frame-000012" from an archive


# --------------------------------------------------------------------------------------------------
# Header sniffing (no pixel data is touched)
# --------------------------------------------------------------------------------------------------

def _png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from the IHDR chunk, or None if not a readable PNG."""
    if len(data) < 26 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    w, h, bit_depth, color_type = struct.unpack(">IIBB", data[16:26])
    return w, h, bit_depth, color_type


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first SOF segment, walking the segment lengths; None if not found."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # standalone markers carry no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any SOF
            return None
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _JPEG_SOF:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 30 or data[:4] != b"RIFF" or data[8:12] != b"WEBP":
        return None
    chunk = data[12:16]
    if chunk == b"VP8X":
        w = 1 + int.from_bytes(data[24:27], "little")
        h = 1 + int.from_bytes(data[27:30], "little")
        return w, h
    if chunk == b"VP8 ":
        w, h = struct.unpack("<HH", data[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":
        bits = int.from_bytes(data[21:25], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    return None


def _bmp_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 26 or data[:2] != b"BM":
        return None
    w, h = struct.unpack("<ii", data[18:26])
    return abs(w), abs(h)  # negative height = rows stored top-down


def _image_size(data: bytes, field: str) -> tuple[int, int]:
    """(width, height) from the header; InputError for unknown formats or unreadable headers."""
    png = _png_header(data)
    if png is not None:
        return png[0], png[1]
    if data[:4] == _PNG_SIGNATURE[:4]:
        raise InputError(field, "PNG header is truncated or damaged")
    for sniff in (_jpeg_size, _webp_size, _bmp_size):
        size = sniff(data)
        if size is not None:
            return size
    if data[:2] == b"\xff\xd8":
        raise InputError(field, "JPEG header is truncated or damaged (no frame header found)")
    raise InputError(field, "not a supported image (expected JPEG, PNG, WebP or BMP)")


def _check_pixels(w: int, h: int, max_pixels: int, field: str) -> None:
    if w <= 0 or h <= 0:
        raise InputError(field, f"image header claims an empty image ({w}x{h})")
    if w * h > max_pixels:
        raise InputError(field, f"image is {w}x{h} = {w * h} pixels; the limit is {max_pixels}")


# --------------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------------

def _as_bytes(data, field: str) -> bytes:
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    if not isinstance(data, bytes):
        raise InputError(field, f"expected file contents (bytes), got {type(data).__name__}")
    if not data:
        raise InputError(field, "file is empty")
    return data


def decode_image(data: bytes, field: str = "image", max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Decode a JPEG/PNG/WebP/BMP into an ``(H, W, 3)`` uint8 RGB array.

    Grey images are expanded to three channels, alpha is dropped, 16-bit colour is reduced to 8 bits.
    EXIF orientation is *ignored*: the pixels stay in sensor order so they line up with the depth map
    and with intrinsics calibrated on the sensor.
    """
    data = _as_bytes(data, field)
    w, h = _image_size(data, field)
    _check_pixels(w, h, max_pixels, field)
    flags = getattr(cv2, "IMREAD_COLOR_RGB", None)
    rgb_native = flags is not None
    flags = (flags if rgb_native else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError(field, "could not decode the image (corrupt or truncated file)")
    if not rgb_native:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[:2] != (h, w):  # header and pixel data disagree: refuse rather than guess
        raise InputError(field, f"decoded size {img.shape[1]}x{img.shape[0]} differs from header {w}x{h}")
    return np.ascontiguousarray(img, dtype=np.uint8)


def decode_depth(data: bytes, field: str = "depth", max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Decode a depth map that must be a single-channel 16-bit PNG; returns ``(H, W)`` uint16 raw units.

    The unit is given separately (``depth_scale``): 1000 per metre for Kinect/7-Scenes, 5000 for TUM.
    8-bit or colour PNGs are refused: they cannot hold metric depth and usually mean a wrong file.
    """
    data = _as_bytes(data, field)
    png = _png_header(data)
    if png is None:
        if data[:2] == b"\xff\xd8":
            raise InputError(field, "depth is a JPEG; it must be a single-channel 16-bit PNG")
        raise InputError(field, "depth must be a single-channel 16-bit PNG (no PNG header found)")
    w, h, bit_depth, color_type = png
    if color_type != 0:
        kind = _PNG_COLOR_TYPES.get(color_type, f"colour type {color_type}")
        raise InputError(field, f"depth PNG is {kind}; it must be single-channel (grayscale) 16-bit")
    if bit_depth != 16:
        raise InputError(field, f"depth PNG is {bit_depth}-bit; it must be 16-bit")
    _check_pixels(w, h, max_pixels, field)
    depth = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise InputError(field, "could not decode the depth PNG (corrupt or truncated file)")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise InputError(field, f"depth decoded as {depth.dtype} with shape {list(depth.shape)}; "
                                "it must be a single-channel 16-bit PNG")
    return depth


def _depth_scale(value) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise InputError("depth_scale", f"must be a number (depth units per metre), got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise InputError("depth_scale", f"must be a positive finite number (depth units per metre), "
                                        f"got {value!r}")
    if not 1e-3 <= value <= 1e7:   # 1 unit = 1 km ... 0.1 um: anything else is a unit mix-up
        raise InputError("depth_scale", f"{value:g} units per metre is implausible (1000 = millimetres)")
    return value


def depth_to_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Raw depth units -> float32 metres; ``depth_scale`` is units per metre (1000 = millimetres).

    0 and 65535 both mean "no measurement" (Kinect/7-Scenes write 65535 for invalid pixels) and map to 0.
    """
    scale = _depth_scale(depth_scale)
    out = depth.astype(np.float32) / np.float32(scale)
    out[(depth == 0) | (depth == 65535)] = 0.0
    return out


def reproject_depth(depth_m: np.ndarray, depth_k: Intrinsics, image_k: Intrinsics,
                    image_hw: tuple[int, int]) -> np.ndarray:
    """Resample a depth map taken by a second pinhole camera into the image camera's pixel grid.

    The two cameras are taken to be co-located with identical orientation (identity extrinsic, what
    7-Scenes and DSAC++/DSM assume for Kinect v1). Each valid depth pixel is back-projected with
    ``depth_k`` and projected with ``image_k`` to the nearest image pixel; with an identity extrinsic
    a point's depth along the optical axis is the same in both cameras, so only its pixel moves.
    When several points land on one pixel the nearest wins (z-buffer); pixels nobody lands on stay 0.

    If the image grid is finer than the depth grid (image fx or fy larger than the depth camera's, e.g.
    a 256x192 phone depth map for a 1920x1440 photo), forward splatting alone would leave a regular
    pattern of holes; there each image pixel also competes with the nearest depth pixel along its
    own ray, which is what splatting every depth pixel's full footprint gives. When the image grid is
    coarser or equal (7-Scenes: 585 -> 525) that extra candidate is provably already one of the
    splatted points, so the step is skipped.

    ``depth_m``: (h, w) metres, 0/NaN = none. ``image_hw``: (H, W) of the image. Returns (H, W) float32.
    """
    H, W = int(image_hw[0]), int(image_hw[1])
    out = np.zeros((H, W), np.float32)
    src = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(src) & (src > 0)
    if not valid.any():
        return out
    h, w = src.shape
    # Normalised ray coordinates x/z, y/z in the depth camera, then the nearest pixel of the image
    # camera (floor(x + 0.5): halves round up, unlike np.rint's round-half-to-even). A column's
    # target column depends on the column alone, and grows with it (a row's likewise), so the pixels
    # landing on one image pixel form a block of consecutive rows and columns, and the z-buffer is a
    # minimum over runs: along the columns, then along the rows (a sort of every pixel cost 20 ms).
    ui = np.floor((np.arange(w) - depth_k.cx) * (image_k.fx / depth_k.fx) + image_k.cx + 0.5).astype(np.int64)
    vi = np.floor((np.arange(h) - depth_k.cy) * (image_k.fy / depth_k.fy) + image_k.cy + 0.5).astype(np.int64)
    cols, rows = np.flatnonzero((ui >= 0) & (ui < W)), np.flatnonzero((vi >= 0) & (vi < H))
    if cols.size and rows.size:
        z = np.where(valid, src, np.float32(np.inf))[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        ui, vi = ui[cols[0]:cols[-1] + 1], vi[rows[0]:rows[-1] + 1]
        col_runs = np.flatnonzero(np.r_[True, ui[1:] != ui[:-1]])
        row_runs = np.flatnonzero(np.r_[True, vi[1:] != vi[:-1]])
        z = _runs_minimum(_runs_minimum(z, row_runs, axis=0), col_runs, axis=1)
        out[np.ix_(vi[row_runs], ui[col_runs])] = np.where(np.isfinite(z), z, 0)
    if image_k.fx > depth_k.fx or image_k.fy > depth_k.fy:
        _fill_from_nearest_source(out, src, valid, depth_k, image_k)
    return out


def _runs_minimum(x: np.ndarray, starts: np.ndarray, axis: int) -> np.ndarray:
    """``np.minimum.reduceat(x, starts, axis)`` for runs a few long, as that many strided takes: the same
    minima, but the two reduceats of a 480x640 depth map took 3.5 ms, the takes 0.6
    (docs/history/speed.md; a run is at most ceil(depth fx / image fx) pixels: 2 for 7-Scenes);
    reduceat itself for longer runs, where the takes would be many."""
    ends = np.r_[starts[1:], x.shape[axis]]
    longest = int((ends - starts).max())
    if longest > 4:
        return np.minimum.reduceat(x, starts, axis=axis)
    out = x.take(starts, axis=axis)
    for j in range(1, longest):
        np.minimum(out, x.take(np.minimum(starts + j, ends - 1), axis=axis), out=out)
    return out


def _fill_from_nearest_source(out, src, valid, depth_k: Intrinsics, image_k: Intrinsics) -> None:
    """z-buffer ``out`` (in place) against the depth pixel nearest to each image pixel's ray."""
    H, W = out.shape
    h, w = src.shape
    us = np.floor((np.arange(W) - image_k.cx) * (depth_k.fx / image_k.fx) + depth_k.cx + 0.5).astype(int)
    vs = np.floor((np.arange(H) - image_k.cy) * (depth_k.fy / image_k.fy) + depth_k.cy + 0.5).astype(int)
    cols, rows = (us >= 0) & (us < w), (vs >= 0) & (vs < h)
    if not cols.any() or not rows.any():
        return
    # separable nearest-neighbour lookup: pick rows, then columns (two 1-D takes, no 2-D fancy index)
    sample = np.where(valid, src, np.inf).take(np.clip(vs, 0, h - 1), axis=0)
    sample = sample.take(np.clip(us, 0, w - 1), axis=1)
    sample[~rows] = np.inf
    sample[:, ~cols] = np.inf
    np.minimum(out, sample, out=out, where=out > 0)
    np.copyto(out, sample, where=(out == 0) & np.isfinite(sample))


# --------------------------------------------------------------------------------------------------
# The one validation path
# --------------------------------------------------------------------------------------------------

def _intrinsics(obj, field: str) -> Intrinsics:
    if obj is None:
        raise InputError(field, "missing; expected fx, fy, cx, cy in pixels")
    if isinstance(obj, Intrinsics):  # re-check: a hand-built Intrinsics skips parse()
        obj = obj.as_dict()
    return Intrinsics.parse(obj, field)


def make_frame(image: bytes, depth: bytes, pose, intrinsics, depth_intrinsics=None,
               depth_scale: float = 1000.0, name: str | None = None,
               max_pixels: int = DEFAULT_MAX_PIXELS) -> RGBDFrame:
    """Validate and decode one RGB-D frame (raises :class:`InputError` naming the bad field).

    * ``image``: JPEG/PNG/WebP/BMP bytes; ``depth``: single-channel 16-bit PNG bytes.
    * ``pose``: camera-to-world 4x4 (nested lists or array), metres.
    * ``intrinsics``: of the image, an :class:`Intrinsics` or ``{"fx","fy","cx","cy"}`` in pixels,
      optionally with ``distortion``: the frame is then undistorted (:mod:`pipeline.lens`) and the
      returned frame is a pinhole one with the same fx, fy, cx, cy.
    * ``depth_intrinsics``: None means the depth is registered to the image (it must then have the same
      size, and shares the image's lens); given, the depth map is treated as its own camera (with its
      own ``distortion``, if any) and reprojected (any size).
    * ``depth_scale``: depth units per metre (1000 = mm, 5000 = TUM).

    Cheap checks (intrinsics, pose, scale) run before any decoding.
    """
    image_k = _intrinsics(intrinsics, "intrinsics")
    depth_k = None if depth_intrinsics is None else _intrinsics(depth_intrinsics, "depth_intrinsics")
    pose = parse_pose(pose, "pose")
    scale = _depth_scale(depth_scale)
    rgb = decode_image(image, "image", max_pixels)
    raw = decode_depth(depth, "depth", max_pixels)
    h, w = rgb.shape[:2]
    image_k.check_plausible(w, h, "intrinsics")
    if depth_k is not None:
        depth_k.check_plausible(raw.shape[1], raw.shape[0], "depth_intrinsics")
    if depth_k is None and raw.shape != (h, w):
        raise InputError("depth", f"depth is {raw.shape[1]}x{raw.shape[0]} but the image is {w}x{h}; "
                                  "a registered depth map must match the image size (give "
                                  "depth_intrinsics to reproject an unregistered one)")
    depth_m = depth_to_metres(raw, scale)
    rgb = lens.undistort(rgb, image_k)
    if depth_k is None or (depth_k == image_k and raw.shape == (h, w)):
        depth_m = lens.undistort(depth_m, image_k, nearest=True)
    else:
        depth_m = reproject_depth(lens.undistort(depth_m, depth_k, nearest=True), depth_k.pinhole(),
                                  image_k.pinhole(), (h, w))
    image_k = image_k.pinhole()
    share = float((depth_m > 0).mean())
    if share < MIN_VALID_DEPTH:
        raise InputError("depth", f"only {100 * share:.2f} % of the pixels have depth "
                                  f"(need {100 * MIN_VALID_DEPTH:g} %): check depth_scale and the depth map")
    return RGBDFrame(rgb=rgb, depth_m=depth_m, pose=pose, intrinsics=image_k, name=name)
