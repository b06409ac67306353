"""GET /v1/scenes/{id}/map (cameras + a bounded, subsampled point cloud) and localize's optional
``matches`` (the PnP inliers), which the viewer draws; on the demo room registered over HTTP."""
import numpy as np
import pytest

from conftest import make_client, png_bytes
from pipeline.camera import invert_pose
from service.demo import demo_query


def test_map_has_every_camera_and_points_on_the_registered_surfaces(demo_api, demo_room):
    r = demo_api.c.get(f"/v1/scenes/{demo_api.scene}/map", params={"max_points": 5000})
    assert r.status_code == 200, r.text
    m = r.json()
    assert m["frames"] == 24 and len(m["cameras"]) == 24 and (m["width"], m["height"]) == (640, 480)
    by_name = {c["name"]: c for c in m["cameras"]}
    np.testing.assert_allclose(by_name["demo-010"]["camera_to_world"], demo_room.frames[10].pose, atol=1e-9)
    pts = np.array(m["points"])
    assert 4000 < len(pts) <= 5000 and np.isfinite(pts).all()
    # every point lies on a surface some map frame saw: its depth in that frame matches the depth map
    f = demo_room.frames[10]
    k = demo_room.intrinsics
    cam = (invert_pose(f.pose) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    u = np.round(k[0] * cam[:, 0] / cam[:, 2] + k[2]).astype(int)
    v = np.round(k[1] * cam[:, 1] / cam[:, 2] + k[3]).astype(int)
    seen = (cam[:, 2] > 0.1) & (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
    assert seen.sum() > 200
    d = f.depth_m[v[seen], u[seen]]
    close = np.abs(d - cam[seen, 2]) < 0.05 * cam[seen, 2]
    assert close.mean() > 0.5, close.mean()     # the rest: surfaces frame 10 sees occluded or off its edge


def test_map_size_is_bounded_and_deterministic(demo_api):
    url = f"/v1/scenes/{demo_api.scene}/map"
    small = demo_api.c.get(url, params={"max_points": 150, "max_cameras": 5}).json()
    assert len(small["points"]) <= 150 and len(small["cameras"]) == 5 and small["frames"] == 24
    assert demo_api.c.get(url, params={"max_points": 150, "max_cameras": 5}).json() == small
    assert demo_api.c.get(url, params={"max_points": 0}).json()["points"] == []
    r = demo_api.c.get(url, params={"max_points": 10 ** 6})
    assert r.status_code == 422 and "max_points" in r.text
    assert demo_api.c.get("/v1/scenes/nope/map").status_code == 404


def test_map_needs_a_read_key(tmp_path):
    client, _ = make_client(tmp_path / "s", read_keys="r1", admin_keys="a1")
    with client:
        sid = client.post("/v1/scenes", json={"name": "x"}, headers={"Authorization": "Bearer a1"}).json()["id"]
        assert client.get(f"/v1/scenes/{sid}/map").status_code == 401
        r = client.get(f"/v1/scenes/{sid}/map", headers={"Authorization": "Bearer r1"})
        assert r.status_code == 200 and r.json()["cameras"] == [] and r.json()["points"] == []
        assert client.get("/viewer").status_code == 200           # the page itself asks for the key


@pytest.mark.parametrize("method", ["dsm", "sparse"])
def test_matches_are_the_inliers_in_the_photo_pixels(demo_api, method):
    """Each returned scene point projects, with the returned pose, onto its query pixel (PnP inliers)."""
    import cv2

    rgb, k, _ = demo_query(17)
    half = cv2.resize(rgb, (320, 240), interpolation=cv2.INTER_AREA)     # a photo at another size
    kh = k.scaled(0.5)
    r = demo_api.localize(demo_api.scene, png_bytes(half), kh.as_dict(), method=method, return_matches=True)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["localized"], body
    m = body["matches"]
    assert m["total"] == body["inliers"] and len(m["query_px"]) == min(m["total"], 2000) > 50
    w2c = np.array(body["pose"]["world_to_camera"])
    cam = (w2c @ np.c_[np.array(m["scene_xyz"]), np.ones(len(m["scene_xyz"]))].T).T[:, :3]
    uv = np.c_[kh.fx * cam[:, 0] / cam[:, 2] + kh.cx, kh.fy * cam[:, 1] / cam[:, 2] + kh.cy]
    err = np.linalg.norm(uv - np.array(m["query_px"]), axis=1)
    assert np.median(err) < 2.0, np.median(err)               # 6 px RANSAC threshold at 640x480 = 3 px here
    assert (np.array(m["query_px"]) >= -0.5).all() and (np.array(m["query_px"]) <= [319.5, 239.5]).all()
    # without asking, the answer has no matches (additive, opt-in)
    plain = demo_api.localize(demo_api.scene, png_bytes(half), kh.as_dict(), method=method).json()
    assert "matches" not in plain


def test_every_viewer_file_ships_in_the_package():
    """pyproject's package data covers each file of service/viewer (an installed server serves the page)."""
    import fnmatch
    import tomllib

    from conftest import REPO

    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["service"]
    files = [p.relative_to(REPO / "service").as_posix() for p in (REPO / "service" / "viewer").iterdir()]
    assert files and all(any(fnmatch.fnmatch(f, pat) for pat in patterns) for f in files), (files, patterns)


def test_openapi_documents_the_map_and_the_matches(demo_api):
    spec = demo_api.c.get("/openapi.json").json()
    assert "max_points" in str(spec["paths"]["/v1/scenes/{scene_id}/map"]["get"]["parameters"])
    assert {"SceneMap", "MapCamera", "Matches"} <= set(spec["components"]["schemas"])
    form = spec["paths"]["/v1/scenes/{scene_id}/localize"]["post"]["requestBody"]["content"]["multipart/form-data"]
    ref = form["schema"]["$ref"].split("/")[-1]
    assert "return_matches" in spec["components"]["schemas"][ref]["properties"]
