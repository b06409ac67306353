"""Shared test helpers: the real RGB-D data lives outside the repository (never copy it in)."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from model_export.datasets import SHARED_DATA   # ../shared/data, or DSMLOC_SHARED_DATA

SHARED_SCENES = ("7scenes_redkitchen", "tum_fr3_cabinet", "icl_livingroom1")


def need_shared(path: Path) -> Path:
    """``path`` (under ``../shared``), or skip the calling test with a reason naming the missing folder.
    The one gate for the shared data: every test that reads it comes through here (or ``shared_data``)."""
    if not path.exists():
        # name the highest folder that is missing: ../shared/data itself in a clone without it
        missing = next(p for p in [*reversed(path.parents), path] if not p.exists())
        pytest.skip(f"needs the shared data {path}: {missing} not found (a clone without ../shared/data "
                    "tests the product on generated scenes only)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (7scenes_redkitchen, tum_fr3_cabinet, icl_livingroom1); skips if any is absent."""
    for scene in SHARED_SCENES:
        need_shared(SHARED_DATA / scene)
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_tools() -> Path:
    """``../shared/tools`` (outside programs that use the API: api_client.py, bad_input.py); skips if absent."""
    return need_shared(SHARED_DATA.parent / "tools")


@pytest.fixture(scope="session")
def icl_frames(shared_data):
    """The first 60 frames of ICL living room 1 as validated RGBDFrames (registered depth)."""
    from pipeline.frames import make_frame
    from scene_store.layouts import read_layout

    layout = read_layout(shared_data / "icl_livingroom1")
    out = []
    for i in range(0, 60):
        f = layout.frames[i]
        out.append(make_frame(f.image, f.depth, f.pose, layout.intrinsics, name=f.name))
    return out


@pytest.fixture(scope="session")
def icl_views(icl_frames):
    """(query pyramid of ICL frame 30, SceneViews of frames 0, 10, 20, 40, 50) through the real backbone."""
    from pipeline.correlation import SceneView
    from pipeline.models import load_models
    from pipeline.scene_coords import coordinate_pyramid

    backbone = load_models(threads=1).backbone
    views = []
    for i in (20, 40, 10, 50, 0):
        f = icl_frames[i]
        pyr = backbone(f.rgb, f.intrinsics)
        views.append(SceneView([x.astype(np.float16) for x in pyr.feats],
                               coordinate_pyramid(f.depth_m, f.intrinsics, f.pose), f.pose, pyr.intrinsics, i))
    q = icl_frames[30]
    return backbone(q.rgb, q.intrinsics), views


# ------------------------------------------------------------------------------------------------
# HTTP fixtures: the real app (TestClient, lifespan runs), the real store on disk, the real ONNX models
# ------------------------------------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[1]
TUM_DIR = SHARED_DATA / "tum_fr3_cabinet"
ICL_MAP = list(range(0, 181, 6))       # the frames registered in the session's ICL scene (31 frames)
ICL_QUERIES = [3, 45, 99, 153]         # never registered: honest queries, each 3 frames from a map frame


class IclData:
    """Frames of ``icl_livingroom1`` (7-Scenes layout, depth registered, mm), by index."""

    def __init__(self, folder: Path):
        from scene_store.layouts import read_layout

        self.dir = folder
        layout = read_layout(folder)
        assert layout.intrinsics is not None, "camera-intrinsics.txt is missing"
        self.K = layout.intrinsics.as_dict()          # fx = fy = 525, cx = 319.5, cy = 239.5
        self.n = len(layout.frames)

    def name(self, i: int) -> str:
        return f"frame-{i:06d}"

    def image(self, i: int) -> bytes:
        return (self.dir / f"{self.name(i)}.color.jpg").read_bytes()

    def depth(self, i: int) -> bytes:
        return (self.dir / f"{self.name(i)}.depth.png").read_bytes()

    def depth_m(self, i: int) -> np.ndarray:
        import cv2

        return cv2.imread(str(self.dir / f"{self.name(i)}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000

    def pose(self, i: int) -> np.ndarray:
        return np.loadtxt(self.dir / f"{self.name(i)}.pose.txt")


class Api:
    """Thin helpers over a TestClient or an ``httpx.Client(base_url=...)`` (same interface)."""

    def __init__(self, client, data_dir: Path | None = None, app=None):
        self.c, self.data_dir, self.app = client, data_dir, app

    def create_scene(self, name: str) -> str:
        r = self.c.post("/v1/scenes", json={"name": name})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def scene(self, sid: str) -> dict:
        r = self.c.get(f"/v1/scenes/{sid}")
        assert r.status_code == 200, r.text
        return r.json()

    def frames(self, sid: str) -> int:
        return self.scene(sid)["frames"]

    def post_frame(self, sid: str, image: bytes, depth: bytes, pose, intrinsics, name=None, **fields):
        data = {"pose": pose if isinstance(pose, str) else json.dumps(np.asarray(pose).tolist()),
                "intrinsics": intrinsics if isinstance(intrinsics, str) else json.dumps(intrinsics)}
        if name is not None:
            data["name"] = name
        data = {k: v for k, v in {**data, **fields}.items() if v is not None}
        files = {}
        if image is not None:
            files["image"] = ("image.jpg", image, "image/jpeg")
        if depth is not None:
            files["depth"] = ("depth.png", depth, "image/png")
        return self.c.post(f"/v1/scenes/{sid}/frames", data=data, files=files)

    def icl_scene(self, name: str, icl: IclData, frames) -> str:
        """A new scene holding the given ICL frames, refined (:meth:`settle`); returns its id."""
        sid = self.create_scene(name)
        for i in frames:
            self.add_icl(sid, icl, i)
        return self.settle(sid)

    def settle(self, sid: str, timeout_s: float = 120) -> str:
        """Wait until the service has refined the frames uploaded to the scene (``refining`` false),
        as a client that wants the final map's answers does; returns the id."""
        import time

        end = time.monotonic() + timeout_s
        while self.c.get(f"/v1/scenes/{sid}").json().get("refining"):
            assert time.monotonic() < end, f"scene {sid} still refining after {timeout_s} s"
            time.sleep(0.1)
        return sid

    def add_icl(self, sid: str, icl: IclData, i: int) -> int:
        r = self.post_frame(sid, icl.image(i), icl.depth(i), icl.pose(i), icl.K, name=icl.name(i))
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def localize(self, sid: str | None, image: bytes, intrinsics, method: str | None = "top1", **fields):
        data = {"intrinsics": intrinsics if isinstance(intrinsics, str) else json.dumps(intrinsics)}
        if method is not None:
            data["method"] = method
        data.update({k: (json.dumps(v) if isinstance(v, bool) else v) for k, v in fields.items()})
        url = "/localize" if sid is None else f"/v1/scenes/{sid}/localize"
        return self.c.post(url, data=data, files={"image": ("q.jpg", image, "image/jpeg")})

    def wait_job(self, job_id: str, timeout_s: float = 240) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            r = self.c.get(f"/v1/jobs/{job_id}")
            assert r.status_code == 200, r.text
            job = r.json()
            if job["status"] not in ("queued", "running"):
                return job
            assert time.monotonic() < deadline, f"import job still {job['status']} after {timeout_s} s: {job}"
            time.sleep(0.2)


def metric_sample(text: str, name: str, default: float | None = None) -> float:
    """The value of one sample of a Prometheus text exposition, e.g. ``'x_total{a="1",b="2"}'``
    (labels in the order the exposition writes them); ``default`` when absent, else an error."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    if default is not None:
        return default
    raise AssertionError(f"no sample {name} in:\n{text[:2000]}")


def make_client(data_dir: Path, **overrides):
    """``TestClient(create_app(Settings(...)))``, not yet entered (use it as a context manager)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(data_dir=data_dir, demo_scene=False, onnx_threads=1, **overrides)
    app = create_app(settings)
    return TestClient(app), app


@pytest.fixture(scope="session")
def icl(shared_data) -> IclData:
    return IclData(shared_data / "icl_livingroom1")


@pytest.fixture(scope="session")
def api(tmp_path_factory, icl):
    """One app for the session, with an ICL scene of every 6th frame of 0..180 registered over HTTP
    (so the suite pays registration once). ``api.icl_scene`` is its id, ``api.icl_ids`` maps ICL frame
    index -> frame id. Tests that add scenes to it must not add ICL frames (scene search would compete)."""
    data_dir = tmp_path_factory.mktemp("api-store")
    client, app = make_client(data_dir)
    with client:
        a = Api(client, data_dir, app)
        a.icl_scene = a.create_scene("icl-livingroom1")
        a.icl_ids = {i: a.add_icl(a.icl_scene, icl, i) for i in ICL_MAP}
        yield a


@pytest.fixture
def fresh(tmp_path):
    """A new app on an empty data dir, for tests that need a scene list of their own."""
    client, app = make_client(tmp_path / "store")
    with client:
        yield Api(client, tmp_path / "store", app)


def tum_archive(dest: Path, fmt: str, names: list[str] | None = None) -> Path:
    """``tum_fr3_cabinet`` packed as ``fmt`` ('tar.gz' or 'zip') under a top folder, in ``dest``.
    ``names``: keep only these rgb entries (depth.txt and groundtruth.txt keep all their lines)."""
    import tarfile
    import zipfile

    need_shared(TUM_DIR)
    members = {}
    for p in sorted(TUM_DIR.rglob("*")):
        if p.is_file():
            members[f"cabinet/{p.relative_to(TUM_DIR)}"] = p.read_bytes()
    if names is not None:
        lines = [ln for ln in members["cabinet/rgb.txt"].decode().splitlines()
                 if ln.startswith("#") or ln.split()[0] in names]
        members["cabinet/rgb.txt"] = ("\n".join(lines) + "\n").encode()
    out = dest / f"cabinet.{fmt}"
    if fmt == "zip":
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
            for n, b in members.items():
                z.writestr(n, b)
    else:
        import io

        with tarfile.open(out, "w:gz") as t:
            for n, b in members.items():
                info = tarfile.TarInfo(n)
                info.size, info.mtime = len(b), 0
                t.addfile(info, io.BytesIO(b))
    return out


@pytest.fixture(scope="session")
def tum_scene(api, tmp_path_factory, shared_data):
    """The whole ``tum_fr3_cabinet`` imported into the session app from a tar.gz built in a tmp dir."""
    archive = tum_archive(tmp_path_factory.mktemp("tum-archive"), "tar.gz")
    sid = api.create_scene("tum-fr3-cabinet")
    with open(archive, "rb") as f:
        r = api.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("cabinet.tar.gz", f, "application/gzip")})
    assert r.status_code == 202, r.text
    accepted = r.json()
    job = api.wait_job(accepted["id"])
    return SimpleNamespace(id=sid, accepted=accepted, job=job)


# ------------------------------------------------------------------------------------------------
# A real server in a subprocess (uvicorn on loopback), for kill -9 and the outside tools
# ------------------------------------------------------------------------------------------------
def free_port() -> int:
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """``n`` distinct loopback ports free now. All are held open until the last is drawn: drawn one at a
    time, the kernel may hand the same port out twice (a CI run's SeaweedFS got its filer and its
    volume gRPC on one port, and its filer failed to bind)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Server:
    data_dir: Path
    log: Path
    port: int = 0
    extra_args: tuple = ()
    proc: subprocess.Popen | None = None
    _logs: list = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 90) -> "Server":
        import httpx

        self.port = free_port()
        env = {**os.environ, "DSMLOC_ONNX_THREADS": "1", "PYTHONPATH": str(REPO)}
        log = open(self.log, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--data-dir", str(self.data_dir), "--no-demo", *self.extra_args], cwd=REPO, env=env, stdout=log,
            stderr=log)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"server exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}"
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise AssertionError(f"server not healthy after {timeout_s} s:\n{self.log.read_text()[-3000:]}")

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)


@pytest.fixture
def server_factory(tmp_path):
    """``start(data_dir)`` -> a running :class:`Server`; every server still running is stopped at the end."""
    servers = []

    def start(data_dir: Path, *extra_args: str) -> Server:
        s = Server(data_dir, tmp_path / f"server-{len(servers)}.log", extra_args=extra_args)
        servers.append(s)
        return s.start()

    yield start
    for s in servers:
        s.stop()


# ------------------------------------------------------------------------------------------------
# Generated scenes: what a clone without ../shared/data tests the product on
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def demo_room():
    """The demo scene's room (``service.demo``, seed 7, 48 frames with Kinect-like depth noise): even
    frames are the map, odd ones honest queries (``service.demo.demo_query``)."""
    from service.demo import demo_scene

    return demo_scene()


def demo_map(room, frames=range(0, 48, 2)):
    """A copy of ``room`` holding only the given (even) frames, for writing a scan layout."""
    from dataclasses import replace

    return replace(room, frames=[room.frames[i] for i in frames])


def png_bytes(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="session")
def demo_api(tmp_path_factory, demo_room):
    """One app (TestClient) with the demo room's map (its 24 even frames) registered over HTTP, as
    ``service.demo`` does at first start; ``demo_api.scene`` is its id."""
    import cv2

    data_dir = tmp_path_factory.mktemp("demo-store")
    client, app = make_client(data_dir)
    k = dict(zip(("fx", "fy", "cx", "cy"), demo_room.intrinsics))
    with client:
        a = Api(client, data_dir, app)
        a.scene = a.create_scene("demo")
        for i in range(0, 48, 2):
            f = demo_room.frames[i]
            mm = np.clip(np.round(f.depth_m * 1000.0), 0, 65535).astype(np.uint16)
            r = a.post_frame(a.scene, png_bytes(f.rgb), cv2.imencode(".png", mm)[1].tobytes(), f.pose, k,
                             name=f"demo-{i:03d}")
            assert r.status_code == 201, r.text
        a.settle(a.scene)
        yield a


def distort(image: np.ndarray, k, nearest: bool = False) -> np.ndarray:
    """What the lens ``k`` (an Intrinsics with ``distortion``) would have recorded of a pinhole ``image``
    with the same fx, fy, cx, cy: each distorted pixel samples the pinhole image at its undistorted
    position (the inverse of :func:`pipeline.lens.undistort`, for tests only: the product never distorts)."""
    import cv2

    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    kk = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    pts = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), kk, np.array(k.distortion), R=None, P=kk,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    mx, my = (pts.reshape(h, w, 2)[..., i].astype(np.float32) for i in range(2))
    return cv2.remap(image, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
