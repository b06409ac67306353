"""The protocols' query degradation (evaluation.degrade): a motion blur that is the same every run, runs
along its line, and reaches the benchmark's queries only."""
import json
import subprocess
import sys

import cv2
import numpy as np

from evaluation import tuning
from evaluation.degrade import motion_blur, motion_kernel
from scene_store.store import SceneStore
from tests.conftest import REPO


def test_the_kernel_is_a_normalised_line_at_its_angle():
    for length, angle in [(5, 0), (5, 90), (9, 45), (4, 30), (1, 10)]:
        k = motion_kernel(length, angle)
        n = k.shape[0]
        assert k.shape == (n, n) and n % 2 == 1 and n >= 3 and n >= length
        assert abs(float(k.sum()) - 1.0) < 1e-6 and (k >= 0).all()
        assert k[n // 2, n // 2] > 0                        # through the centre
    np.testing.assert_allclose(motion_kernel(5, 0)[2], 0.2, atol=1e-6)        # x axis: the middle row
    np.testing.assert_allclose(motion_kernel(5, 90)[:, 2], 0.2, atol=1e-6)    # y axis: the middle column
    diag = motion_kernel(9, 45)
    ys, xs = np.nonzero(diag > 1e-3)
    assert np.abs(ys - xs).max() <= 1                    # y down: 45° runs from top left to bottom right


def test_a_blur_is_the_same_every_run_smears_a_dot_along_one_line_and_softens_texture():
    img = np.zeros((41, 41, 3), np.uint8)
    img[20, 20] = 255
    a, b = motion_blur(img, 9, "frame-000010"), motion_blur(img, 9, "frame-000010")
    np.testing.assert_array_equal(a, b)
    ys, xs = np.nonzero(a[..., 0])
    assert 5 <= len(ys) <= 13                            # a short line, not a disc
    centred = np.stack([xs - 20, ys - 20], 1).astype(float)
    _, s, _ = np.linalg.svd(centred, full_matrices=False)
    assert s[1] < 0.25 * s[0]                            # its pixels lie along one direction
    lines = {tuple(np.nonzero(motion_blur(img, 9, f"q{i}")[..., 0])[0].tolist()) for i in range(6)}
    assert len(lines) > 1                                # queries differ in direction
    assert motion_blur(img, 0, "x") is img               # no blur: the image itself

    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8), (640, 480),
                         interpolation=cv2.INTER_NEAREST)
    sharp = cv2.Laplacian(cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY), cv2.CV_32F).var()
    soft = cv2.Laplacian(cv2.cvtColor(motion_blur(texture, tuning.QUERY_BLUR_PX, "q"), cv2.COLOR_RGB2GRAY),
                         cv2.CV_32F).var()
    assert soft < sharp / 2


def test_the_blurred_tuning_sets_are_their_sharp_twins_queries_blurred():
    blurred = {s.name: s for s in tuning.SETS if s.query_blur}
    assert set(blurred) == {"icl-revisit-blur", "tum-blur"}
    for name, s in blurred.items():
        twin = tuning.BY_NAME[name.removesuffix("-blur")]
        assert (s.scene, s.split, s.room) == (twin.scene, twin.split, twin.room) and twin.query_blur == 0
        assert s.query_blur == tuning.QUERY_BLUR_PX > 0


def test_the_bench_blurs_its_queries_when_asked_and_refuses_a_negative_length(tmp_path):
    room = tmp_path / "room"
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], cwd=REPO, capture_output=True, text=True,
                                    timeout=600)
    assert run("evaluation.synthetic", "--seed", "200003", "--frames", "24", "--out", str(room)).returncode == 0
    results, maps = {}, {}
    for px in ("0", "9"):
        out = tmp_path / f"r{px}.json"
        r = run("evaluation.bench", str(room), "--methods", "sparse", "--limit-queries", "2", "--query-blur", px,
                "--json", str(out), "--store-dir", str(tmp_path / f"store{px}"), "--quiet")
        assert r.returncode == 0, r.stderr
        results[px] = json.loads(out.read_text())
        store = SceneStore(tmp_path / f"store{px}")
        sid = store.list_scenes()[0].id
        maps[px] = store.load_views(sid, list(store.cameras(sid)[0]), keypoints_only=True)
    assert results["0"]["config"]["query_blur"] == 0 and results["9"]["config"]["query_blur"] == 9
    # the map is the same to the bit, its triangulated points too (registration does not see the option), the
    # queries are not. This once failed in CI: a neighbour read while its old files were being removed lent
    # triangulation nothing (test_store.check_reads_while_rewritten)
    assert len(maps["0"]) == len(maps["9"]) == results["0"]["registration"]["frames"]
    for a, b in zip(maps["0"], maps["9"]):
        np.testing.assert_array_equal(np.asarray(a.kp_desc), np.asarray(b.kp_desc))
        np.testing.assert_array_equal(np.asarray(a.kp_xyz), np.asarray(b.kp_xyz))
    sharp, blurred = ([q["methods"]["sparse"] for q in results[px]["queries"]] for px in ("0", "9"))
    assert any(a["inliers"] != b["inliers"] for a, b in zip(sharp, blurred))
    bad = run("evaluation.bench", str(room), "--query-blur", "-1")
    assert bad.returncode == 2 and "query_blur must be a length in pixels >= 0" in bad.stderr
