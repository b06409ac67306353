"""The /viewer page in a real headless Chromium (Debian's chromium + chromedriver, driven by selenium)
against a real uvicorn server with API keys and the demo room imported: the page asks for the key, draws
the map, takes a dropped photo, and shows the pose the API gives for it."""
import json
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import demo_map
from pipeline.camera import pose_errors
from service.client import Client
from service.demo import demo_query

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
ADMIN, READ = "admin-key-1", "read-key-1"
DONE = ("['localized', 'not-localized', 'error'].includes(document.body.dataset.state) "
        "&& document.body.dataset.state")   # the page's state once an answer is shown
VIEWER_MAP = range(4, 30, 2)     # the demo's map frames around the queries 13, 15, 17 (13 of its 24)
MAP_CAMERA, ESTIMATE, TRAJECTORY = (79, 195, 247), (255, 82, 82), (255, 215, 64)   # viewer.css / viewer.js


def browser(tmp_path: Path):
    """A headless Chromium; absent binaries skip the test outside CI and fail it in CI (env CI set)."""
    missing = [n for n, p in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if p is None]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        reason = f"{', '.join(missing)} not installed (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {reason}")
        pytest.skip(reason)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--window-size=1500,1250", f"--user-data-dir={tmp_path / 'chromium-profile'}"):
        opts.add_argument(flag)
    try:   # Chromium that cannot start fails the test with its reason: never a silent skip
        return webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log")),
                                options=opts)
    except Exception as e:
        log = (tmp_path / "chromedriver.log").read_text()[-2000:] if (tmp_path / "chromedriver.log").exists() else ""
        pytest.fail(f"Chromium did not start: {type(e).__name__}: {e}\n{log}")


def wait(driver, js: str, timeout_s: float = 120):
    """Poll a JS expression until truthy; its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = driver.execute_script(f"return {js}")
        if value:
            return value
        time.sleep(0.1)
    status = driver.execute_script("return document.getElementById('status').textContent")
    raise AssertionError(f"timed out waiting for {js}; status: {status}")


def drop(driver, path: Path) -> None:
    """A real file dropped on the drop zone: a File read from disk by a file input, handed to the page in a
    drop event's DataTransfer (WebDriver cannot drag from the desktop)."""
    driver.execute_script("const i = document.createElement('input'); i.type = 'file'; i.id = 'test-file';"
                          "i.style.display = 'none'; document.body.appendChild(i);")
    driver.find_element("id", "test-file").send_keys(str(path))
    driver.execute_script("""
        const f = document.getElementById('test-file').files[0], dt = new DataTransfer();
        dt.items.add(f);
        document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true}));
        document.getElementById('test-file').remove();""")


def colour_pixels(img_rgb: np.ndarray, colour, tol: int = 12) -> int:
    return int((np.abs(img_rgb.astype(int) - colour).max(axis=-1) <= tol).sum())


@pytest.fixture
def served_demo(server_factory, tmp_path, monkeypatch, demo_room):
    """A real server with API keys and the demo room's map imported through the client (a 7-Scenes folder)."""
    from scenegen.scene import write_7scenes_layout

    monkeypatch.setenv("DSMLOC_ADMIN_KEYS", ADMIN)
    monkeypatch.setenv("DSMLOC_READ_KEYS", READ)
    server = server_factory(tmp_path / "store")
    write_7scenes_layout(demo_map(demo_room, VIEWER_MAP), tmp_path / "demo-map")
    with Client(server.url, ADMIN) as c:
        scene = c.create_scene("demo")
        job = c.wait_job(c.import_folder(scene.id, tmp_path / "demo-map").id, poll_s=0.2, timeout_s=300)
        assert job.status == "done" and job.registered == len(VIEWER_MAP), job
    return server, scene.id


@pytest.mark.slow
def test_viewer_localizes_a_dropped_photo(served_demo, tmp_path):
    server, sid = served_demo
    rgb, k, truth = demo_query(17)
    photo = tmp_path / "query.png"
    cv2.imwrite(str(photo), rgb[:, :, ::-1])
    with Client(server.url, READ) as c:
        answer = c.localize(sid, photo, k, method="dsm")
    assert answer.localized

    driver = browser(tmp_path)
    try:
        driver.get(server.url + "/viewer")
        assert wait(driver, "!document.getElementById('key-form').hidden")      # keys are set: it asks
        driver.find_element("id", "key").send_keys(READ)
        driver.find_element("css selector", "#key-form button").click()
        wait(driver, "document.body.dataset.map === 'loaded'")
        assert driver.execute_script("return document.getElementById('scene').value") == sid
        picked = driver.execute_script("const s = document.getElementById('scene'); "
                                       "return s.options[s.selectedIndex].text")
        assert f"({len(VIEWER_MAP)} frames, sift keypoints)" in picked     # the scene's layer, as the API says
        assert driver.execute_script("return document.body.dataset.drawn") == str(len(VIEWER_MAP))
        for name, value in k.as_dict().items():
            driver.find_element("id", name).send_keys(str(value))
        driver.execute_script("document.getElementById('method').value = 'dsm'")
        drop(driver, photo)
        assert wait(driver, DONE) == "localized", driver.find_element("id", "verdict").text

        shown = np.array([[float(x) for x in row.split()] for row in
                          driver.find_element("id", "camera-to-world").text.strip().splitlines()])
        np.testing.assert_allclose(shown, answer.pose.camera_to_world, atol=2e-6)   # printed to 6 decimals
        assert driver.find_element("id", "pose-translation").text == ", ".join(f"{v:.4f}" for v in answer.pose.translation)
        assert pose_errors(shown, truth)[0] < 0.05
        timings = driver.find_element("id", "timings").text
        assert "total" in timings and "pnp" in timings
        assert driver.find_element("id", "inliers").text.startswith(f"{answer.inliers} ")

        shot = tmp_path / "viewer.png"
        assert driver.save_screenshot(str(shot))
        if os.environ.get("DSMLOC_VIEWER_SCREENSHOT"):             # how docs/img/viewer.png is made
            shutil.copy(shot, os.environ["DSMLOC_VIEWER_SCREENSHOT"])
        page = cv2.imread(str(shot))[:, :, ::-1]
        assert page.std() > 20 and len(np.unique(page.reshape(-1, 3), axis=0)) > 500       # not blank
        canvas = driver.find_element("id", "map")
        map_png = cv2.imdecode(np.frombuffer(canvas.screenshot_as_png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert colour_pixels(map_png, MAP_CAMERA) > 150, "the map cameras' frusta are not drawn"
        assert colour_pixels(map_png, ESTIMATE) > 100, "the estimated camera is not drawn"
        lit = (map_png.astype(int).sum(axis=-1) > 120).mean()
        assert 0.01 < lit < 0.9, lit                                # points and frusta over the background
        photo_px = driver.execute_script(
            "const c = document.getElementById('photo'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
            "let g = 0; for (let i = 0; i < d.length; i += 4) if (d[i] === 0 && d[i+1] === 230 && d[i+2] === 118) g++; return g")
        assert photo_px > 100, "no inlier drawn over the photo"
        coords_std = driver.execute_script(
            "const c = document.getElementById('coords'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
            "let s = 0, s2 = 0; for (let i = 0; i < d.length; i += 4) { s += d[i]; s2 += d[i] * d[i]; }"
            "const n = d.length / 4; return Math.sqrt(s2 / n - (s / n) ** 2)")
        assert coords_std > 20, "the dense coordinate map is not drawn"

        # a video: the trajectory so far is drawn; the intrinsics were remembered across a reload
        driver.refresh()
        wait(driver, "document.body.dataset.map === 'loaded'")
        assert float(driver.find_element("id", "fx").get_attribute("value")) == pytest.approx(k.fx)
        driver.find_element("id", "sequence").send_keys("walk")
        for i in (13, 15, 17):
            q = tmp_path / f"q{i}.png"
            cv2.imwrite(str(q), demo_query(i)[0][:, :, ::-1])
            driver.execute_script("document.body.dataset.state = ''")
            drop(driver, q)
            assert wait(driver, DONE) == "localized", driver.find_element("id", "verdict").text
        verdict = driver.find_element("id", "verdict").text
        assert verdict in ("localized (dsm, fused)", "localized (dsm, single)"), verdict   # the sequence went on
        canvas = driver.find_element("id", "map")
        map_png = cv2.imdecode(np.frombuffer(canvas.screenshot_as_png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert colour_pixels(map_png, TRAJECTORY) > 20, "the sequence's trajectory is not drawn"

        # no pose: the reason is shown, and the estimate is gone from the map
        blank = tmp_path / "blank.png"
        cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
        driver.find_element("id", "sequence").clear()
        driver.execute_script("document.getElementById('method').value = 'sparse'; document.body.dataset.state = ''")
        drop(driver, blank)
        assert wait(driver, DONE) == "not-localized"
        with Client(server.url, READ) as c:
            reason = c.localize(sid, blank, k, method="sparse").reason
        assert reason and driver.find_element("id", "verdict").text == f"not localized: {reason}"
        assert driver.find_element("id", "pose-translation").text == ""
    finally:
        driver.quit()
