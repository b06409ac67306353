"""Real lenses: coefficients are checked, undone at registration and query alike, and they matter."""
import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from conftest import distort
from pipeline import lens
from pipeline.camera import Intrinsics
from pipeline.errors import InputError

K = {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
TUM_FR1 = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]   # TUM RGB-D fr1's published RGB calibration
STRONG = [0.25, 0.05, 0.001, -0.001]                    # |k1| >= 0.2, tangential terms too


def test_parse_keeps_coefficients_and_a_zero_lens_is_a_pinhole():
    k = Intrinsics.parse({**K, "distortion": TUM_FR1})
    assert k.distortion == tuple(TUM_FR1) and k.as_dict()["distortion"] == TUM_FR1
    assert k.pinhole() == Intrinsics.parse(K) and "distortion" not in k.pinhole().as_dict()
    assert k.scaled(0.5).distortion == k.distortion          # coefficients act on normalised coordinates
    assert Intrinsics.parse({**K, "distortion": [0, 0, 0, 0]}).distortion == ()
    assert Intrinsics.parse({**K, "distortion": None}).distortion == ()
    assert len(Intrinsics.parse({**K, "distortion": [0.1, 0, 0, 0, 0, 0.01, 0, 0]}).distortion) == 8
    # real calibrations pass the fold check over their image
    Intrinsics.parse({"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3, "distortion": TUM_FR1}).check_plausible(640, 480)
    Intrinsics.parse({**K, "distortion": STRONG}).check_plausible(640, 480)


@pytest.mark.parametrize("obj, message", [
    ({**K, "k1": 0.2}, "unknown key"),
    ({**K, "distortion": [0.1, 0.0, 0.0]}, "3 coefficients"),
    ({**K, "distortion": [0.1] * 14}, "14 coefficients"),
    ({**K, "distortion": [math.inf, 0, 0, 0]}, "finite"),
    ({**K, "distortion": [True, 0, 0, 0]}, "number"),
    ({**K, "distortion": {"k1": 0.1}}, "list"),
])
def test_bad_coefficients_name_the_field(obj, message):
    with pytest.raises(InputError, match=message) as e:
        Intrinsics.parse(obj, "depth_intrinsics")
    assert e.value.field == "depth_intrinsics"


def test_a_model_that_folds_over_inside_the_image_is_refused():
    # r (1 - r^2) turns back at r = 0.58: inside a 640x480 image at f = 525 (corner at 0.76), so refused;
    # at f = 2000 the image ends (corner 0.20) well before the fold, so the same lens is fine there
    folding = Intrinsics.parse({**K, "distortion": [-1.0, 0, 0, 0]})
    with pytest.raises(InputError, match="folds over"):
        folding.check_plausible(640, 480)
    replace(folding, fx=2000.0, fy=2000.0).check_plausible(640, 480)
    # a rational model whose denominator crosses zero inside the image
    with pytest.raises(InputError, match="folds over"):
        Intrinsics.parse({**K, "distortion": [0, 0, 0, 0, 0, -10.0, 0, 0]}).check_plausible(640, 480)


def test_undistort_inverts_the_lens_and_moves_points_where_opencv_says():
    k = Intrinsics.parse({**K, "distortion": STRONG})
    rng = np.random.default_rng(0)
    pinhole = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
    back = lens.undistort(distort(pinhole, k), k)
    seen = (back > 0).all(axis=-1)
    inner = np.zeros_like(seen)
    inner[40:-40, 40:-40] = True
    assert seen[inner].mean() > 0.99                 # pincushion: only the periphery was never seen
    err = np.abs(back.astype(np.float64) - pinhole)[seen & inner]
    assert np.median(err) < 2.0                      # two bilinear resamplings of a blurred image
    # a single bright dot lands where OpenCV's own projection puts it
    dot = np.zeros((480, 640), np.float32)
    dot[100, 500] = 1.0
    rec = lens.undistort(distort(cv2.GaussianBlur(dot, (0, 0), 1.5), k), k)
    y, x = np.unravel_index(np.argmax(rec), rec.shape)
    assert (abs(x - 500), abs(y - 100)) <= (1, 1)
    depth = np.full((480, 640), 2.0, np.float32)
    depth[:, 320:] = 3.0
    d = lens.undistort(distort(depth, k, nearest=True), k, nearest=True)
    assert set(np.unique(d)) <= {0.0, 2.0, 3.0}       # nearest: no depth invented across the edge
    assert lens.undistort(pinhole, k.pinhole()) is pinhole


def test_distort_points_says_where_the_lens_recorded_a_pinhole_pixel():
    """The answer's inlier pixels point into the caller's own (distorted) photo."""
    k = Intrinsics.parse({**K, "distortion": STRONG})
    dot = np.zeros((480, 640), np.float32)
    dot[100, 500] = 1.0
    recorded = distort(cv2.GaussianBlur(dot, (0, 0), 1.5), k)
    y, x = np.unravel_index(np.argmax(recorded), recorded.shape)
    u, v = lens.distort_points(np.array([[500.0, 100.0]]), k)[0]
    assert abs(u - x) <= 1 and abs(v - y) <= 1 and abs(u - 500) > 5      # moved, to where the lens put it
    np.testing.assert_array_equal(lens.distort_points(np.array([[500.0, 100.0]]), k.pinhole()), [[500.0, 100.0]])


@pytest.fixture(scope="module")
def lens_room(tmp_path_factory):
    """A generated room (tuning seed), written three ways: through a pinhole, and through the STRONG
    lens (images bilinear, registered depth nearest) with the split of the kitchen-revisit rule."""
    from evaluation.protocols import revisit_split
    from scenegen import generate_scene, write_7scenes_layout
    from scenegen.scene import SyntheticFrame

    scene = generate_scene(200005, n_frames=96, kinect_noise=True)
    split = revisit_split([f.pose for f in scene.frames], 48, map_every=2)
    k = Intrinsics.parse({**dict(zip(("fx", "fy", "cx", "cy"), scene.intrinsics)), "distortion": STRONG})
    lensed = replace(scene, frames=[SyntheticFrame(distort(f.rgb, k), distort(f.depth_m, k, nearest=True), f.pose)
                                    for f in scene.frames])
    out = {}
    for name, s in (("pinhole", scene), ("lens", lensed)):
        folder = tmp_path_factory.mktemp(name)
        write_7scenes_layout(s, folder)
        (folder / "split.json").write_text(json.dumps(split))
        out[name] = folder
    return out, k


@pytest.mark.slow
def test_given_coefficients_localize_as_well_as_a_pinhole_and_without_them_worse(lens_room):
    from evaluation.bench import run_benchmark
    from pipeline.models import load_models

    folders, k = lens_room
    models = load_models(threads=2)
    runs = {
        "pinhole": run_benchmark(folders["pinhole"], ["dsm"], rgb_intrinsics=k.pinhole(), models=models),
        "lens given": run_benchmark(folders["lens"], ["dsm"], rgb_intrinsics=k, models=models),
        "lens ignored": run_benchmark(folders["lens"], ["dsm"], rgb_intrinsics=k.pinhole(), models=models),
    }
    share = {name: r["summary"]["dsm"]["pct_2cm_2deg"] for name, r in runs.items()}
    median = {name: r["summary"]["dsm"]["median_t_cm"] for name, r in runs.items()}
    print("within (2 cm, 2°):", share, "median cm:", median)
    n = runs["pinhole"]["config"]["n_queries"]
    assert n >= 20
    assert share["pinhole"] >= 80
    assert abs(share["lens given"] - share["pinhole"]) <= 1.0                  # within a point
    assert share["lens ignored"] <= share["lens given"] - 10                   # the feature matters
    assert median["lens ignored"] > 2 * median["lens given"]


@pytest.mark.slow
def test_a_lens_over_http_import_both_localize_routes_and_the_stream(lens_room, fresh, tmp_path):
    """The coefficients go where intrinsics go: one field for a whole archive, each localize route, and
    each message of the WebSocket stream; left out, the same photos land measurably worse."""
    import zipfile

    from pipeline.camera import pose_errors

    folders, k = lens_room
    split = json.loads((folders["lens"] / "split.json").read_text())
    archive = tmp_path / "lens.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for name in split["map"][::2]:
            for suffix in (".color.png", ".depth.png", ".pose.txt"):
                z.write(folders["lens"] / f"{name}{suffix}", f"room/{name}{suffix}")
    sid = fresh.create_scene("lens")
    with open(archive, "rb") as f:
        r = fresh.c.post(f"/v1/scenes/{sid}/import", data={"intrinsics": json.dumps(k.as_dict())},
                         files={"archive": ("lens.zip", f, "application/zip")})
    assert r.status_code == 202, r.text
    job = fresh.wait_job(r.json()["id"])
    assert job["status"] == "done" and not job["errors"], job

    def error(answer, name):
        assert answer["localized"], answer
        truth = np.loadtxt(folders["lens"] / f"{name}.pose.txt")
        return pose_errors(np.asarray(answer["pose"]["camera_to_world"]), truth)

    queries = split["query"][:: max(1, len(split["query"]) // 4)][:4]
    given, ignored = [], []
    for name in queries:
        image = (folders["lens"] / f"{name}.color.png").read_bytes()
        for route_scene in (sid, None):
            r = fresh.localize(route_scene, image, k.as_dict(), method="dsm")
            assert r.status_code == 200, r.text
            given.append(error(r.json(), name))
        r = fresh.localize(sid, image, k.pinhole().as_dict(), method="dsm")
        ignored.append(error(r.json(), name))
    with fresh.c.websocket_connect(f"/v1/scenes/{sid}/stream") as ws:
        for i, name in enumerate(queries):
            ws.send_text(json.dumps({"intrinsics": k.as_dict(), "timestamp": 0.1 * i, "method": "dsm"}))
            ws.send_bytes((folders["lens"] / f"{name}.color.png").read_bytes())
            given.append(error(json.loads(ws.receive_text()), name))
    t_given = np.array([t for t, _ in given])
    t_ignored = np.array([t for t, _ in ignored])
    print("cm with the lens:", np.round(100 * t_given, 2), "without:", np.round(100 * t_ignored, 2))
    assert np.median(t_given) < 0.02 and max(r for _, r in given) < 2.0
    assert np.median(t_ignored) > 2 * np.median(t_given)
