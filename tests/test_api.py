"""The HTTP API end to end: real app (lifespan runs), real store on disk, real ONNX models, real data.

Thresholds come from the data: ICL-NUIM poses, depth and intrinsics agree to about 1 mm (data README),
so the localization error is the method's own. Measured on this data (every 6th frame of 0..180
registered, top1): camera-centre errors 0.3-1.6 cm and rotation errors 0.13-0.62 deg on the four
queries below. 5 cm / 2 deg leaves a 3x margin for numeric drift (onnxruntime versions, BLAS) while
still failing on a wrong frame, a wrong axis convention or an inverted pose (those give decimetres).
"""
import base64
import io
import json
import zipfile

import numpy as np
import pytest

from conftest import ICL_MAP, ICL_QUERIES, TUM_DIR, metric_sample, tum_archive

MAX_CENTRE_M = 0.05
MAX_ROT_DEG = 2.0


def pose_errors(est: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in m, angle of R_est R_true^T in degrees): the data README's scoring."""
    dt = float(np.linalg.norm(est[:3, 3] - true[:3, 3]))
    cos = np.clip((np.trace(est[:3, :3] @ true[:3, :3].T) - 1) / 2, -1, 1)
    return dt, float(np.degrees(np.arccos(cos)))


def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def f16(b64: str, shape) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), "<f2").astype(np.float32).reshape(shape)


# ---------------------------------------------------------------------------------------- CRUD
def test_health(api):
    assert api.c.get("/healthz").json() == {"status": "ok"}
    assert api.c.get("/readyz").json() == {"status": "ready"}


def test_scene_and_frame_crud(fresh, icl):
    r = fresh.c.post("/v1/scenes", json={"name": "  crud  "})
    assert r.status_code == 201, r.text
    scene = r.json()
    assert scene["frames"] == 0 and scene["name"] == "crud" and scene["damaged"] is None
    sid = scene["id"]
    other = fresh.create_scene("other")
    listed = fresh.c.get("/v1/scenes").json()
    assert [s["id"] for s in listed] == [sid, other]
    assert fresh.c.get(f"/v1/scenes/{sid}").json()["name"] == "crud"

    ids = [fresh.add_icl(sid, icl, i) for i in (0, 30)]
    assert fresh.frames(sid) == 2 and fresh.frames(other) == 0
    frames = fresh.c.get(f"/v1/scenes/{sid}/frames").json()
    assert [f["id"] for f in frames] == ids
    f0 = fresh.c.get(f"/v1/scenes/{sid}/frames/{ids[0]}").json()
    assert f0["name"] == "frame-000000" and f0["scene_id"] == sid
    assert (f0["width"], f0["height"]) == (640, 480)
    assert f0["intrinsics"] == pytest.approx(icl.K)          # 640x480 is the backbone resolution
    np.testing.assert_allclose(f0["camera_to_world"], icl.pose(0), atol=1e-5)  # only re-orthonormalised

    assert fresh.c.get(f"/v1/scenes/{other}/frames/{ids[0]}").status_code == 404  # frame of another scene
    assert fresh.c.delete(f"/v1/scenes/{sid}/frames/{ids[0]}").status_code == 204
    assert fresh.c.get(f"/v1/scenes/{sid}/frames/{ids[0]}").status_code == 404
    assert fresh.c.delete(f"/v1/scenes/{sid}/frames/{ids[0]}").status_code == 404
    assert [f["id"] for f in fresh.c.get(f"/v1/scenes/{sid}/frames").json()] == [ids[1]]
    # the index follows the deletion: retrieval can only name the remaining frame
    r = fresh.localize(sid, icl.image(33), icl.K)
    assert r.status_code == 200 and [f["frame_id"] for f in r.json()["retrieved_frames"]] == [ids[1]]

    assert fresh.c.delete(f"/v1/scenes/{sid}").status_code == 204
    assert fresh.c.get(f"/v1/scenes/{sid}").status_code == 404
    assert fresh.c.get(f"/v1/scenes/{sid}/frames").status_code == 404
    assert fresh.c.delete(f"/v1/scenes/{sid}").status_code == 404
    assert [s["id"] for s in fresh.c.get("/v1/scenes").json()] == [other]
    assert not (fresh.data_dir / "scenes" / sid).exists()   # its files went with it


# ---------------------------------------------------------------------------------------- localize
@pytest.fixture(scope="module")
def top1_results(api, icl):
    out = {}
    for q in ICL_QUERIES:
        r = api.localize(api.icl_scene, icl.image(q), icl.K, return_coordinates=(q == ICL_QUERIES[0]))
        assert r.status_code == 200, r.text
        out[q] = r.json()
    return out


@pytest.mark.parametrize("q", ICL_QUERIES)
def test_localize_top1_accuracy(top1_results, icl, q):
    assert q not in ICL_MAP
    r = top1_results[q]
    assert r["localized"] is True, r.get("reason")
    dt, dr = pose_errors(np.array(r["pose"]["camera_to_world"]), icl.pose(q))
    assert dt < MAX_CENTRE_M and dr < MAX_ROT_DEG, (q, dt, dr)


def test_localize_response_shape(top1_results, api):
    r = top1_results[ICL_QUERIES[1]]
    assert r["scene_id"] == api.icl_scene and r["method"] == "top1" and "reason" not in r
    assert "coordinates" not in r                       # not asked for
    assert r["inliers"] >= 20 and 0 < r["confidence"] <= 1
    retrieved = r["retrieved_frames"]
    assert 1 <= len(retrieved) <= 5
    assert {f["frame_id"] for f in retrieved} <= set(api.icl_ids.values())
    scores = [f["score"] for f in retrieved]
    assert scores == sorted(scores, reverse=True) and all(-1 <= s <= 1.0001 for s in scores)
    assert {"backbone", "retrieval", "pnp", "total"} <= set(r["timings_ms"])
    assert "pose_map" not in r["timings_ms"]            # the map is matched again from the pose only on request

    p = r["pose"]
    c2w, w2c = np.array(p["camera_to_world"]), np.array(p["world_to_camera"])
    assert c2w.shape == w2c.shape == (4, 4)
    np.testing.assert_array_equal(c2w[3], [0, 0, 0, 1])
    R = c2w[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1, abs=1e-9)
    np.testing.assert_allclose(w2c @ c2w, np.eye(4), atol=1e-9)
    q = np.array(p["quaternion_wxyz"])
    assert np.linalg.norm(q) == pytest.approx(1, abs=1e-9) and q[0] >= 0
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-9)
    np.testing.assert_allclose(p["translation"], c2w[:3, 3], atol=1e-12)   # the camera centre


def test_localize_coordinates_match_truth(top1_results, icl):
    """The dense map, decoded, against the truth from the query's own depth and pose.

    Truth per cell: mean world point of the valid pixels of its 8x8 block (cells with full depth only,
    so depth edges do not count). Measured on the four queries: every cell has an estimate, median
    error 1.1-1.2 cm, 90th percentile 3-5 cm, 90-95 % of cells within 5 cm. That is what top1 can do: it
    copies the coordinate of the best-matching scene cell, and one 8-pixel cell spans about 3 cm at the
    room's 2 m. Thresholds: median < 2.5 cm, > 80 % within 5 cm; a map in the wrong frame, with
    swapped axes or misregistered cells is off by decimetres and fails both."""
    q = ICL_QUERIES[0]
    m = top1_results[q]["coordinates"]
    assert "pose_map" in top1_results[q]["timings_ms"]   # asked for: matched again from the pose
    assert m["encoding"] == "base64-float16-le" and m["shape"] == [60, 80, 3]
    xyz = f16(m["coordinates"], (60, 80, 3))
    conf = f16(m["confidence"], (60, 80))
    assert np.all((conf >= 0) & (conf <= 1))

    depth = icl.depth_m(q)
    K = icl.K
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    pts = np.stack([(u - K["cx"]) / K["fx"] * depth, (v - K["cy"]) / K["fy"] * depth, depth], -1)
    pose = icl.pose(q)
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    valid = (depth > 0).reshape(60, 8, 80, 8).all(axis=(1, 3))
    truth = world.reshape(60, 8, 80, 8, 3).mean(axis=(1, 3))

    est = np.isfinite(xyz).all(-1)
    both = est & valid
    assert both.mean() > 0.5, f"only {both.mean():.0%} of cells have both an estimate and full depth"
    err = np.linalg.norm(xyz[both] - truth[both], axis=-1)
    assert np.median(err) < 0.025, np.median(err)
    assert np.mean(err < 0.05) > 0.8, np.mean(err < 0.05)


def test_localize_dsm(api, icl):
    """dsm needs the trained heads: without them a clear 409, with them it localizes like top1."""
    q = ICL_QUERIES[1]
    r = api.localize(api.icl_scene, icl.image(q), icl.K, method="dsm")
    if api.app.state.runtime.models.heads is None:
        assert r.status_code == 409, r.text
        assert "heads" in r.json()["detail"] and "top1" in r.json()["detail"]
    else:
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["method"] == "dsm" and body["localized"], body
        dt, dr = pose_errors(np.array(body["pose"]["camera_to_world"]), icl.pose(q))
        assert dt < MAX_CENTRE_M and dr < MAX_ROT_DEG, (dt, dr)
    # the default method is dsm: the same answer without naming it
    assert api.localize(api.icl_scene, icl.image(q), icl.K, method=None).status_code == r.status_code


def test_localize_finds_the_scene(api, tum_scene, icl):
    """Without scene_id, retrieval picks the right one of two scenes (ICL and TUM cabinet)."""
    q = ICL_QUERIES[2]
    r = api.localize(None, icl.image(q), icl.K)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["scene_id"] == api.icl_scene and body["localized"]
    dt, dr = pose_errors(np.array(body["pose"]["camera_to_world"]), icl.pose(q))
    assert dt < MAX_CENTRE_M and dr < MAX_ROT_DEG, (dt, dr)

    rgb = sorted((TUM_DIR / "rgb").iterdir())[20]
    tum_k = {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6}
    r = api.localize(None, rgb.read_bytes(), tum_k)
    assert r.status_code == 200, r.text
    assert r.json()["scene_id"] == tum_scene.id
    # scene_id as a form field of /localize pins the scene
    r = api.localize(None, icl.image(q), icl.K, scene_id=tum_scene.id)
    assert r.status_code == 200 and r.json()["scene_id"] == tum_scene.id


# ---------------------------------------------------------------------------------------- import
def test_import_tum_tar_gz(api, tum_scene):
    acc = tum_scene.accepted
    assert acc["scene_id"] == tum_scene.id and acc["status"] in ("queued", "running", "done")
    assert acc["total"] == 58
    job = tum_scene.job
    assert job["id"] == acc["id"]
    assert job["status"] == "done" and job["errors"] == [], job
    assert job["registered"] == 58 and job["done"] == job["total"] == 58
    assert len(set(job["frame_ids"])) == 58
    assert api.frames(tum_scene.id) == 58
    frames = api.c.get(f"/v1/scenes/{tum_scene.id}/frames").json()
    assert sorted(f["id"] for f in frames) == sorted(job["frame_ids"])
    # TUM3.yaml's intrinsics (640x480 = backbone resolution, so unchanged)
    assert frames[0]["intrinsics"] == pytest.approx({"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6})
    # the first groundtruth line: t = (-2.5508, 0.9872, 1.1019)
    first = min(frames, key=lambda f: f["name"])
    np.testing.assert_allclose(np.array(first["camera_to_world"])[:3, 3], [-2.5508, 0.9872, 1.1019], atol=1e-9)
    assert not any((api.data_dir / "tmp").iterdir())        # the unpacked upload is cleaned up

    rgb = sorted((TUM_DIR / "rgb").iterdir())[7]
    r = api.localize(tum_scene.id, rgb.read_bytes(), {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6})
    assert r.status_code == 200 and r.json()["scene_id"] == tum_scene.id, r.text


def test_import_tum_zip_subset(fresh, tmp_path, shared_data):
    """A zip of the TUM layout whose rgb.txt lists 8 images (depth.txt and groundtruth.txt list all
    58: association by timestamp picks the 8)."""
    stamps = [p.stem for p in sorted((TUM_DIR / "rgb").iterdir())][::7][:8]
    archive = tum_archive(tmp_path, "zip", stamps)
    sid = fresh.create_scene("tum-zip")
    r = fresh.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("c.zip", archive.read_bytes(), "application/zip")})
    assert r.status_code == 202, r.text
    job = fresh.wait_job(r.json()["id"])
    assert job["status"] == "done" and job["errors"] == [] and job["registered"] == 8, job
    assert sorted(f["name"] for f in fresh.c.get(f"/v1/scenes/{sid}/frames").json()) == sorted(stamps)


def _icl_zip(icl, indices, with_intrinsics_file=False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for i in indices:
            for suffix in ("color.jpg", "depth.png", "pose.txt"):
                z.write(icl.dir / f"{icl.name(i)}.{suffix}", f"seq/{icl.name(i)}.{suffix}")
        if with_intrinsics_file:
            z.write(icl.dir / "camera-intrinsics.txt", "seq/camera-intrinsics.txt")
    return buf.getvalue()


def test_import_7scenes_zip_with_intrinsics_field(fresh, icl):
    indices = [0, 20, 40]
    sid = fresh.create_scene("icl-zip")
    r = fresh.c.post(f"/v1/scenes/{sid}/import", data={"intrinsics": json.dumps(icl.K)},
                     files={"archive": ("icl.zip", _icl_zip(icl, indices), "application/zip")})
    assert r.status_code == 202, r.text
    job = fresh.wait_job(r.json()["id"])
    assert job["status"] == "done" and job["errors"] == [] and job["registered"] == 3, job
    frames = fresh.c.get(f"/v1/scenes/{sid}/frames").json()
    assert [f["name"] for f in frames] == [icl.name(i) for i in indices]
    for f, i in zip(frames, indices):
        assert f["intrinsics"] == pytest.approx(icl.K)
        np.testing.assert_allclose(f["camera_to_world"], icl.pose(i), atol=1e-5)
    r = fresh.localize(sid, icl.image(10), icl.K)
    assert r.status_code == 200 and r.json()["localized"], r.text

    # without the field and without camera-intrinsics.txt the job fails, saying why, and adds nothing
    r = fresh.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("icl.zip", _icl_zip(icl, [60]), "application/zip")})
    assert r.status_code == 202, r.text
    job = fresh.wait_job(r.json()["id"])
    assert job["status"] == "failed" and job["registered"] == 0
    assert any("intrinsics" in e["error"] for e in job["errors"]), job
    assert fresh.frames(sid) == 3


def test_metrics_count_localize_calls_and_their_stages(api, icl):
    key = 'dsmloc_localize_total{method="dsm",outcome="localized"}'
    before = metric_sample(api.c.get("/metrics").text, key, default=0.0)
    r = api.localize(api.icl_scene, icl.image(45), icl.K, method="dsm")
    assert r.status_code == 200 and r.json()["localized"], r.text
    text = api.c.get("/metrics").text
    assert metric_sample(text, key) == before + 1
    assert metric_sample(text, 'dsmloc_stage_seconds_count{stage="refine"}') >= 1
    assert metric_sample(text, "dsmloc_scenes") >= 1
    assert metric_sample(text, 'dsmloc_http_requests_total{method="POST",route="/v1/scenes/{scene_id}/localize",status="200"}') >= 1
