"""The ``dsmloc`` client commands and :mod:`service.client` against a real uvicorn server: the demo scene
round-trips (import a folder, then localize, the same pose as the HTTP answer), and the API's errors come
back as the client's exceptions and as one line on stderr with exit status 2."""
import json
import os
import subprocess
import sys

import cv2
import httpx
import numpy as np
import pytest

from conftest import REPO, demo_map
from pipeline.camera import pose_errors
from service import client as api
from service.demo import demo_query


def dsmloc(*args, key=None, timeout=300):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("DSMLOC_API_KEY", None)
    if key:
        env["DSMLOC_API_KEY"] = key
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


@pytest.fixture
def server(server_factory, tmp_path, monkeypatch):
    monkeypatch.setenv("DSMLOC_ADMIN_KEYS", "adm")
    monkeypatch.setenv("DSMLOC_READ_KEYS", "rd")
    return server_factory(tmp_path / "store")


@pytest.mark.slow
def test_cli_imports_then_localizes_the_demo_scene_as_http_does(server, demo_room, tmp_path):
    from scenegen.scene import write_7scenes_layout

    folder = tmp_path / "demo-map"
    write_7scenes_layout(demo_map(demo_room), folder)
    p = dsmloc("import", str(folder), "--url", server.url, "--scene", "demo", key="adm")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "created scene 'demo'" in p.stderr and "import [##############################] 24/24 frames" in p.stderr
    assert "import done: 24 of 24 frames registered" in p.stdout, p.stdout

    p = dsmloc("scenes", "--url", server.url, "--json", key="rd")
    assert p.returncode == 0, p.stderr
    (scene,) = json.loads(p.stdout)
    assert scene["name"] == "demo" and scene["frames"] == 24
    assert "demo" in dsmloc("scenes", "--url", server.url, key="rd").stdout

    rgb, k, truth = demo_query(17)
    photo = tmp_path / "q.png"
    cv2.imwrite(str(photo), rgb[:, :, ::-1])
    kk = f"{k.fx},{k.fy},{k.cx},{k.cy}"
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", "demo", "--intrinsics", kk,
               "--method", "dsm", "--json", key="rd")
    assert p.returncode == 0, p.stderr
    cli = json.loads(p.stdout)
    # the same photo over plain HTTP, as any program would send it
    r = httpx.post(f"{server.url}/v1/scenes/{scene['id']}/localize", headers={"Authorization": "Bearer rd"},
                   data={"intrinsics": json.dumps(k.as_dict()), "method": "dsm"},
                   files={"image": ("q.png", photo.read_bytes(), "image/png")}, timeout=120)
    assert r.status_code == 200, r.text
    http = r.json()
    assert cli["localized"] and http["localized"]
    np.testing.assert_allclose(cli["pose"]["camera_to_world"], http["pose"]["camera_to_world"], atol=1e-9)
    assert cli["inliers"] == http["inliers"] and cli["retrieved_frames"] == http["retrieved_frames"]
    assert pose_errors(np.array(cli["pose"]["camera_to_world"]), truth)[0] < 0.05
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", scene["id"], "--intrinsics", kk, key="rd")
    t = http["pose"]["translation"]
    assert p.returncode == 0 and f"centre {t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f} m" in p.stdout, p.stdout

    # a photo of nothing (no keypoints to match): a 200 with a reason, exit status 1
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    p = dsmloc("localize", str(blank), "--url", server.url, "--scene", "demo", "--intrinsics", kk,
               "--method", "sparse", key="rd")
    assert p.returncode == 1 and p.stdout.startswith("not localized (sparse): "), p.stdout + p.stderr

    # the typed client gives the same answer, as the API's own models
    with api.Client(server.url, "rd") as c:
        typed = c.localize(scene["id"], photo, k, method="dsm")
        assert typed.pose.camera_to_world == http["pose"]["camera_to_world"]
        assert c.find_scene("demo").id == scene["id"] and c.find_scene("nothing") is None


def test_api_errors_are_the_clients_exceptions_and_one_line_on_stderr(server, tmp_path):
    with api.Client(server.url) as c:
        with pytest.raises(api.Unauthorized):
            c.scenes()
    with api.Client(server.url, "rd") as c:
        with pytest.raises(api.Forbidden):
            c.create_scene("x")
        with pytest.raises(api.NotFound):
            c.scene("nope")
    with api.Client(server.url, "adm") as c:
        sid = c.create_scene("empty").id
        with pytest.raises(api.InvalidInput) as e:
            c.localize(sid, b"not an image", {"fx": 500, "fy": 500, "cx": 320, "cy": 240})
        assert e.value.status == 422 and e.value.field == "image"
        with pytest.raises(api.InvalidInput) as e:
            c.import_archive(sid, b"PK\x03\x04 broken")
        assert e.value.field == "archive"
    with pytest.raises(api.Unreachable):
        api.Client("http://127.0.0.1:9").scenes()

    photo = tmp_path / "q.png"
    cv2.imwrite(str(photo), np.zeros((48, 64, 3), np.uint8))
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", sid, "--intrinsics", "50,50,32,24", key="rd")
    assert p.returncode == 2 and p.stderr.startswith("dsmloc: 409: ") and "no frames" in p.stderr, p.stderr
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", sid, "--intrinsics", "50,50,32", key="rd")
    assert p.returncode == 2 and "--intrinsics: expected fx,fy,cx,cy" in p.stderr and "Traceback" not in p.stderr
    p = dsmloc("scenes", "--url", server.url, key="wrong")
    assert p.returncode == 2 and p.stderr.strip() == "dsmloc: 401: invalid API key", p.stderr
    p = dsmloc("import", str(tmp_path / "missing"), "--url", server.url, "--scene", "x", key="adm")
    assert p.returncode == 2 and "no such file or folder" in p.stderr
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", "no-such-scene", "--intrinsics", "50,50,32,24",
               key="rd")
    assert p.returncode == 2 and "no scene with id or name 'no-such-scene'" in p.stderr
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", sid, "--intrinsics", "50,50,32,24",
               "--distortion", "0.1,x", key="rd")
    assert p.returncode == 2 and "--distortion: expected comma-separated numbers" in p.stderr
    # the coefficients reach the server, which checks them (six is no OpenCV model)
    p = dsmloc("localize", str(photo), "--url", server.url, "--scene", sid, "--intrinsics", "50,50,32,24",
               "--distortion", "0.1,0,0,0,0,0", key="rd")
    assert p.returncode == 2 and "422: intrinsics: distortion has 6 coefficients" in p.stderr, p.stderr
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"PK\x03\x04 broken")
    p = dsmloc("import", str(bad), "--url", server.url, "--scene", sid, key="adm")
    assert p.returncode == 2 and "422: archive:" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_the_client_and_the_cli_create_scenes_of_a_keypoint_layer(server, tmp_path):
    """``Client.create_scene(name, keypoints)``, the layer listed by ``dsmloc scenes``, and ``dsmloc import
    --keypoints`` refusing, before any upload, a scene that exists with another layer."""
    with api.Client(server.url, "adm") as c:
        learned = c.create_scene("learned", keypoints="aliked")
        assert learned.keypoints == "aliked" and c.scene(learned.id).keypoints == "aliked"
        assert c.create_scene("plain").keypoints == "sift"
        with pytest.raises(api.InvalidInput) as e:
            c.create_scene("x", keypoints="orb")
        assert e.value.status == 422 and e.value.field == "keypoints"
    p = dsmloc("scenes", "--url", server.url, key="rd")
    assert p.returncode == 0 and f"{learned.id:<34} {0:>6}  aliked" in p.stdout, p.stdout
    folder = tmp_path / "scan"
    folder.mkdir()
    p = dsmloc("import", str(folder), "--url", server.url, "--scene", "plain", "--keypoints", "aliked", key="adm")
    assert p.returncode == 2 and "already exists with sift keypoints" in p.stderr, p.stderr
    assert "upload" not in p.stderr
    p = dsmloc("import", str(folder), "--url", server.url, "--scene", "x", "--keypoints", "orb", key="adm")
    assert p.returncode == 2 and "invalid choice: 'orb'" in p.stderr


def test_a_scene_created_without_a_layer_gets_the_servers_default(server_factory, tmp_path, monkeypatch):
    """The client sends no layer unless asked (``create_scene(name)``), so DSMLOC_DEFAULT_KEYPOINTS decides."""
    monkeypatch.setenv("DSMLOC_ADMIN_KEYS", "adm")
    monkeypatch.setenv("DSMLOC_DEFAULT_KEYPOINTS", "aliked")
    served = server_factory(tmp_path / "store")
    with api.Client(served.url, "adm") as c:
        assert c.create_scene("plain").keypoints == "aliked"
        assert c.create_scene("fast", keypoints="sift").keypoints == "sift"
