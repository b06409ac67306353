"""pipeline.frames: decoding, validation (one InputError per bad field) and depth reprojection."""
import json
import math
import struct
import zlib

import cv2
import numpy as np
import pytest

from pipeline.camera import Intrinsics, backproject, nearest_rotation, parse_pose, pose_errors, rotation_angle_deg
from pipeline.errors import InputError
from pipeline.frames import (RGBDFrame, decode_depth, decode_image, depth_to_metres, make_frame,
                             reproject_depth)

RGB_K = Intrinsics(525.0, 525.0, 320.0, 240.0)  # 7-Scenes colour camera (data README)
DEPTH_K = Intrinsics(585.0, 585.0, 320.0, 240.0)  # 7-Scenes depth camera (camera-intrinsics.txt)
K_DICT = {"fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0}


def png(array) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    assert ok
    return buf.tobytes()


def fake_png_header(w: int, h: int, bit_depth: int = 8, color_type: int = 2) -> bytes:
    """A PNG whose IHDR claims w x h, followed by no real pixel data (a decompression-bomb stand-in)."""
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, color_type, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk)) + b"\x00" * 64)


@pytest.fixture(scope="module")
def kitchen(shared_data):
    d = shared_data / "7scenes_redkitchen"
    return {"image": (d / "frame-000000.color.jpg").read_bytes(),
            "depth": (d / "frame-000000.depth.png").read_bytes(),
            "pose": np.loadtxt(d / "frame-000000.pose.txt")}


@pytest.fixture(scope="module")
def icl(shared_data):
    d = shared_data / "icl_livingroom1"
    return {"image": (d / "frame-000000.color.jpg").read_bytes(),
            "depth": (d / "frame-000000.depth.png").read_bytes(),
            "pose": np.loadtxt(d / "frame-000000.pose.txt")}


def expect(expected_field, fn, *args, match=None, **kwargs):
    with pytest.raises(InputError) as info:
        fn(*args, **kwargs)
    assert info.value.field == expected_field, info.value
    if match:
        assert match in info.value.message, info.value.message
    return info.value


# ---------------------------------------------------------------------------------------- decoding

def test_decode_image_rgb_order_and_formats():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # pure red in RGB
    bgr = rgb[..., ::-1]
    for ext in (".png", ".bmp", ".webp"):
        ok, buf = cv2.imencode(ext, bgr, [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == ".webp" else [])
        assert ok
        out = decode_image(buf.tobytes())
        assert out.shape == (4, 6, 3) and out.dtype == np.uint8
        assert np.abs(out.astype(int) - rgb).max() <= 2, ext
    grey = decode_image(png(np.full((3, 5), 77, np.uint8)))
    assert grey.shape == (3, 5, 3) and (grey == 77).all()


def test_decode_image_real_jpeg(kitchen):
    img = decode_image(kitchen["image"])
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8


@pytest.mark.parametrize("data, match", [
    (b"", "empty"),
    (b"hello, not an image", "not a supported image"),
    (b"\x89PNG\r\n", "truncated"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", "truncated"),
])
def test_decode_image_rejects_garbage(data, match):
    expect("image", decode_image, data, match=match)


def test_decode_image_truncated_jpeg(kitchen):
    expect("image", decode_image, kitchen["image"][:600])


def test_decode_image_bomb_refused_from_header():
    expect("image", decode_image, fake_png_header(100_000, 100_000), match="limit")


def test_decode_image_max_pixels(kitchen):
    expect("image", decode_image, kitchen["image"], max_pixels=640 * 480 - 1, match="640x480")
    assert decode_image(kitchen["image"], max_pixels=640 * 480).shape == (480, 640, 3)


def test_decode_image_field_name():
    expect("query_image", decode_image, b"", field="query_image")


def test_decode_depth_ok(kitchen):
    d = decode_depth(kitchen["depth"])
    assert d.dtype == np.uint16 and d.shape == (480, 640)
    raw = np.array([[0, 1, 65535]], np.uint16)
    assert np.array_equal(decode_depth(png(raw)), raw)


@pytest.mark.parametrize("make, match", [
    (lambda k: b"", "empty"),
    (lambda k: k["image"], "JPEG"),
    (lambda k: b"garbage bytes that are not a png", "no PNG header"),
    (lambda k: png(np.zeros((4, 4), np.uint8)), "8-bit"),
    (lambda k: png(np.zeros((4, 4, 3), np.uint16)), "single-channel"),
    (lambda k: png(np.zeros((4, 4, 3), np.uint8)), "single-channel"),
    (lambda k: k["depth"][:200], "could not decode"),
    (lambda k: fake_png_header(100_000, 100_000, 16, 0), "limit"),
])
def test_decode_depth_rejects(kitchen, make, match):
    expect("depth", decode_depth, make(kitchen), match=match)


def test_depth_to_metres():
    raw = np.array([[0, 1000, 65535, 2500]], np.uint16)
    m = depth_to_metres(raw, 1000.0)
    assert m.dtype == np.float32
    assert m.tolist() == [[0.0, 1.0, 0.0, 2.5]]
    assert depth_to_metres(np.array([[5000]], np.uint16), 5000)[0, 0] == 1.0


@pytest.mark.parametrize("scale", [0, -1000.0, math.nan, math.inf, "1000", None, True])
def test_depth_to_metres_bad_scale(scale):
    expect("depth_scale", depth_to_metres, np.zeros((2, 2), np.uint16), scale)


# ------------------------------------------------------------------------------------- make_frame

def test_make_frame_registered(icl):
    f = make_frame(icl["image"], icl["depth"], icl["pose"].tolist(),
                   {"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}, name="frame-000000")
    assert isinstance(f, RGBDFrame) and f.name == "frame-000000"
    assert f.rgb.shape == (480, 640, 3) and f.depth_m.shape == (480, 640) and f.depth_m.dtype == np.float32
    raw = cv2.imdecode(np.frombuffer(icl["depth"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.allclose(f.depth_m, np.where(raw == 65535, 0, raw) / 1000.0)
    assert f.pose.dtype == np.float64 and np.allclose(f.pose, icl["pose"], atol=1e-9)
    assert f.intrinsics == Intrinsics(525, 525, 319.5, 239.5)


def test_make_frame_unregistered(kitchen):
    f = make_frame(kitchen["image"], kitchen["depth"], kitchen["pose"], RGB_K, DEPTH_K)
    assert f.intrinsics == RGB_K and f.depth_m.shape == (480, 640)
    assert 0.6 < (f.depth_m > 0).mean() < 0.95 and f.depth_m.max() < 5.0


def test_make_frame_depth_of_another_size_with_depth_intrinsics(kitchen):
    small = png(np.full((240, 320), 1500, np.uint16))
    f = make_frame(kitchen["image"], small, kitchen["pose"], RGB_K, RGB_K.scaled(0.5))
    assert f.depth_m.shape == (480, 640)
    # same field of view on a grid half as fine: every RGB pixel gets depth, no splatting holes
    assert (f.depth_m == 1.5).all()
    # a narrower depth camera (585 at half size) covers only the middle (525/585)^2 ~ 80 %
    f = make_frame(kitchen["image"], small, kitchen["pose"], RGB_K, DEPTH_K.scaled(0.5))
    assert set(np.unique(f.depth_m)) == {0.0, 1.5}
    assert abs((f.depth_m > 0).mean() - (525 / 585) ** 2) < 0.01
    assert (f.depth_m[200:280, 280:360] == 1.5).all() and (f.depth_m[:, :20] == 0).all()


def test_make_frame_size_mismatch(kitchen):
    small = png(np.zeros((240, 320), np.uint16))
    expect("depth", make_frame, kitchen["image"], small, kitchen["pose"], K_DICT, match="320x240")


@pytest.mark.parametrize("pose, match", [
    (np.eye(3), "4x4"),
    ("identity", "4x4"),
    (np.diag([2.0, 1, 1, 1]), "orthonormal"),
    (np.diag([-1.0, 1, 1, 1]), "determinant"),
    (np.full((4, 4), math.nan), "NaN"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 1]], "last row"),
])
def test_make_frame_bad_pose(kitchen, pose, match):
    expect("pose", make_frame, kitchen["image"], kitchen["depth"], pose, K_DICT, match=match)


@pytest.mark.parametrize("k, match", [
    (None, "missing"),
    ({"fx": 525, "fy": 525, "cx": 320}, "cy"),
    ({"fx": 0, "fy": 525, "cx": 320, "cy": 240}, "positive"),
    ({"fx": -1, "fy": 525, "cx": 320, "cy": 240}, "positive"),
    ({"fx": math.nan, "fy": 525, "cx": 320, "cy": 240}, "finite"),
    (Intrinsics(525, math.inf, 320, 240), "finite"),
    ("525", "expected"),
])
def test_make_frame_bad_intrinsics(kitchen, k, match):
    expect("intrinsics", make_frame, kitchen["image"], kitchen["depth"], kitchen["pose"], k, match=match)


@pytest.mark.parametrize("k", [{"fx": 0, "fy": 585, "cx": 320, "cy": 240},
                               {"fx": 585, "fy": math.nan, "cx": 320, "cy": 240}, [585, 585]])
def test_make_frame_bad_depth_intrinsics(kitchen, k):
    expect("depth_intrinsics", make_frame, kitchen["image"], kitchen["depth"], kitchen["pose"], K_DICT, k)


@pytest.mark.parametrize("scale", [0, -1, math.nan, math.inf, "mm"])
def test_make_frame_bad_depth_scale(kitchen, scale):
    expect("depth_scale", make_frame, kitchen["image"], kitchen["depth"], kitchen["pose"], K_DICT,
           depth_scale=scale)


def test_make_frame_bad_image_and_depth(kitchen):
    expect("image", make_frame, b"", kitchen["depth"], kitchen["pose"], K_DICT)
    expect("image", make_frame, b"not an image", kitchen["depth"], kitchen["pose"], K_DICT)
    expect("image", make_frame, kitchen["image"], kitchen["depth"], kitchen["pose"], K_DICT,
           max_pixels=1000, match="limit")
    expect("depth", make_frame, kitchen["image"], kitchen["image"], kitchen["pose"], K_DICT)
    expect("depth", make_frame, kitchen["image"], png(np.zeros((480, 640), np.uint8)), kitchen["pose"], K_DICT)


# -------------------------------------------------------------------------------- reproject_depth

def test_reproject_identical_intrinsics_is_identity():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.3, 5.0, (48, 64)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0
    k = Intrinsics(50.0, 52.0, 31.5, 23.5)
    assert np.array_equal(reproject_depth(d, k, k, (48, 64)), d)
    # a whole-pixel principal-point shift moves the map by exactly that many pixels
    shifted = reproject_depth(d, k, Intrinsics(50.0, 52.0, 34.5, 22.5), (48, 64))
    assert np.array_equal(shifted[:47, 3:], d[1:, :61])
    assert (shifted[:, :3] == 0).all() and (shifted[47] == 0).all()


def test_reproject_zbuffer_nearest_wins_and_holes_stay_zero():
    d = np.array([[2.0, 0.7, 0.0], [1.5, 0.0, 3.0]], np.float32)
    # a tiny image focal length squeezes every depth pixel into pixel (0, 0) of a 2x2 image
    out = reproject_depth(d, Intrinsics(100, 100, 0, 0), Intrinsics(1e-3, 1e-3, 0, 0), (2, 2))
    assert out.tolist() == [[pytest.approx(0.7), 0.0], [0.0, 0.0]]
    assert not reproject_depth(np.zeros((3, 3), np.float32), RGB_K, DEPTH_K, (4, 4)).any()
    nan = np.full((3, 3), np.nan, np.float32)
    assert not reproject_depth(nan, Intrinsics(1, 1, 1, 1), Intrinsics(1, 1, 1, 1), (3, 3)).any()


def _zbuffer(d, depth_k, image_k, hw):
    """Every valid depth pixel splatted to its nearest image pixel, the nearest kept (np.minimum.at)."""
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    ui = np.floor((u - depth_k.cx) * (image_k.fx / depth_k.fx) + image_k.cx + 0.5).astype(int)
    vi = np.floor((v - depth_k.cy) * (image_k.fy / depth_k.fy) + image_k.cy + 0.5).astype(int)
    inside = (ui >= 0) & (ui < hw[1]) & (vi >= 0) & (vi < hw[0])
    out = np.full(hw, np.inf, np.float32)
    np.minimum.at(out, (vi[inside], ui[inside]), d[v[inside], u[inside]])
    return np.where(np.isfinite(out), out, 0)


def test_reproject_to_a_coarser_grid_is_the_zbuffer_of_every_pixel():
    rng = np.random.default_rng(3)
    for _ in range(40):
        h, w = rng.integers(5, 50, 2)
        d = rng.uniform(0.3, 5.0, (h, w)).astype(np.float32)
        d[rng.random(d.shape) < 0.3] = 0
        d[rng.random(d.shape) < 0.05] = np.nan
        depth_k = Intrinsics(*rng.uniform(20, 80, 2), w / 2 + rng.uniform(-3, 3), h / 2 + rng.uniform(-3, 3))
        s = rng.uniform(0.3, 1.0, 2)
        H, W = int(h * rng.uniform(0.5, 1.2)) + 1, int(w * rng.uniform(0.5, 1.2)) + 1
        image_k = Intrinsics(depth_k.fx * s[0], depth_k.fy * s[1], W / 2 + rng.uniform(-4, 4), H / 2 + rng.uniform(-4, 4))
        assert np.array_equal(reproject_depth(d, depth_k, image_k, (H, W)), _zbuffer(d, depth_k, image_k, (H, W)))
    # depth that lands wholly outside the image leaves it empty
    assert not reproject_depth(d, depth_k, Intrinsics(50, 50, 1e4, 1e4), (H, W)).any()


def test_reproject_kitchen_preserves_3d_points(kitchen):
    """Kitchen depth camera (585) -> RGB camera (525): every reprojected pixel is an original 3D point.

    Reference computed independently through 3D: back-project every depth pixel with the depth K,
    project the point with the RGB K, round to the nearest pixel, keep the nearest per pixel. Then
    each valid output pixel back-projects (RGB K) to its original point with the same depth (< 1 mm,
    in fact exactly) and sideways within the half-pixel rounding of the RGB grid. A strict 1 mm in
    3D cannot hold: the two pixel grids differ, so rays of RGB pixels miss the depth pixels' rays by
    up to half a pixel (~1 mm at 1 m, ~4 mm at 4 m).
    """
    dm = depth_to_metres(decode_depth(kitchen["depth"]), 1000.0)
    out = reproject_depth(dm, DEPTH_K, RGB_K, (480, 640))
    assert out.shape == (480, 640) and out.dtype == np.float32

    q = backproject(dm, DEPTH_K).reshape(-1, 3).astype(np.float64)
    q = q[np.isfinite(q[:, 2])]
    u = np.floor(RGB_K.fx * q[:, 0] / q[:, 2] + RGB_K.cx + 0.5).astype(int)
    v = np.floor(RGB_K.fy * q[:, 1] / q[:, 2] + RGB_K.cy + 0.5).astype(int)
    keep = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
    q, pix = q[keep], v[keep] * 640 + u[keep]
    ref = np.full(480 * 640, np.inf)
    np.minimum.at(ref, pix, q[:, 2])
    ref[np.isinf(ref)] = 0
    assert np.allclose(out.reshape(-1), ref, atol=1e-6, rtol=0)  # same z-buffer, same holes
    assert 0.6 < (out > 0).mean() < 0.9

    order = np.lexsort((q[:, 2], pix))  # the winner (nearest) of each pixel comes first
    first = np.r_[True, pix[order][1:] != pix[order][:-1]]
    win_pix, win_q = pix[order][first], q[order][first]
    p = backproject(out, RGB_K).reshape(-1, 3).astype(np.float64)[win_pix]
    assert np.abs(p[:, 2] - win_q[:, 2]).max() < 1e-3
    lateral = np.linalg.norm(p[:, :2] - win_q[:, :2], axis=1)
    assert (lateral <= 0.5 * math.sqrt(2) * win_q[:, 2] / RGB_K.fx + 1e-6).all()
    # the reprojected points lie on the same surface: re-rendered into the depth camera they agree
    back = reproject_depth(out, RGB_K, DEPTH_K, (480, 640))
    both = (back > 0) & (dm > 0)
    assert np.median(np.abs(back[both] - dm[both])) < 1e-3


def test_pose_is_parse_pose_output(icl):
    f = make_frame(icl["image"], icl["depth"], icl["pose"], {"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5})
    assert np.array_equal(f.pose, parse_pose(icl["pose"]))


def test_reproject_upsampling_keeps_edges_and_leaves_no_holes():
    d = np.ones((6, 8), np.float32)
    d[:, 4:] = 2.0
    d[0, 0] = 0  # a missing measurement stays missing (its footprint is 2x2 image pixels)
    k = Intrinsics(10.0, 10.0, 3.5, 2.5)
    out = reproject_depth(d, k, k.scaled(2.0), (12, 16))
    expected = np.kron(d, np.ones((2, 2), np.float32))
    assert np.array_equal(out, expected)


def _trace_angle_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, (np.trace(r) - 1) / 2)))


def test_rotation_error_ignores_scale_of_ground_truth_rotations(shared_data):
    """7-Scenes' pose files hold rotations scaled by 0.9998-0.99996: an exact estimate must score 0°,
    where the trace formula on the raw product read 0.97-1.33° (median 1.11°) over the kitchen-revisit
    queries (the figures pipeline/camera.py and docs/history/accuracy.md quote). Rotations of the other
    scenes are orthonormal to 1e-7, so their scores never moved."""
    kitchen = shared_data / "7scenes_redkitchen"
    queries = json.loads((kitchen / "split.json").read_text())["query"]
    phantom = []
    for name in queries:
        truth = np.loadtxt(kitchen / f"{name}.pose.txt")
        exact = parse_pose(truth)
        phantom.append(_trace_angle_deg(exact[:3, :3] @ truth[:3, :3].T))
        assert pose_errors(exact, truth) == pytest.approx((0.0, 0.0), abs=1e-4)
    assert (round(min(phantom), 2), round(float(np.median(phantom)), 2), round(max(phantom), 2)) == (0.97, 1.11, 1.33)
    for f in (shared_data / "icl_livingroom1").glob("*.pose.txt"):
        assert np.abs(np.linalg.svd(np.loadtxt(f)[:3, :3], compute_uv=False) - 1).max() < 1e-7, f.name
    truth = np.loadtxt(kitchen / "frame-000998.pose.txt")
    exact = parse_pose(truth)
    turned = exact.copy()
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, math.radians(3.0), 0.0]))[0] @ exact[:3, :3]
    assert pose_errors(turned, truth)[1] == pytest.approx(3.0, abs=1e-3)
    assert pose_errors(turned, exact)[1] == pytest.approx(3.0, abs=1e-6)


def test_nearest_rotation_is_a_rotation_and_fixes_rotations():
    rng = np.random.default_rng(0)
    r = cv2.Rodrigues(rng.normal(size=3))[0]
    assert np.allclose(nearest_rotation(r), r)
    noisy = nearest_rotation(r * 0.99 + 1e-3 * rng.normal(size=(3, 3)))
    assert np.allclose(noisy @ noisy.T, np.eye(3)) and np.linalg.det(noisy) == pytest.approx(1.0)
    assert rotation_angle_deg(noisy @ r.T) < 0.2


def test_runs_minimum_is_reduceat_for_short_and_long_runs():
    """The strided takes that replace ``np.minimum.reduceat`` in ``reproject_depth`` give its minima for
    runs of 1-4 pixels (7-Scenes has 1-2), and reduceat itself answers for longer ones."""
    from pipeline.frames import _runs_minimum

    rng = np.random.default_rng(11)
    x = rng.uniform(0.5, 4.0, (37, 53)).astype(np.float32)
    x[rng.random(x.shape) < 0.2] = np.inf                    # no depth there, as reproject_depth marks it
    for longest in (1, 2, 4, 6):
        for axis in (0, 1):
            n = x.shape[axis]
            starts = np.unique(np.r_[0, np.cumsum(rng.integers(1, longest + 1, n))])
            starts = starts[starts < n]
            np.testing.assert_array_equal(_runs_minimum(x, starts, axis), np.minimum.reduceat(x, starts, axis=axis))
