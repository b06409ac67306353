"""Bad input over HTTP: every case is a 4xx whose message names the culprit, and nothing changes
(the target scene keeps its frames, no upload is left behind, the server stays healthy)."""
import io
import json
import math
import struct
import subprocess
import sys
import tarfile
import uuid
import zipfile
import zlib

import cv2
import numpy as np
import pytest

from conftest import make_client, Api

I4 = np.eye(4).tolist()


def png(array) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    assert ok
    return buf.tobytes()


def fake_png(w: int, h: int) -> bytes:
    """A PNG header claiming w x h with no pixel data (a decompression-bomb stand-in)."""
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + bytes(64)


@pytest.fixture(scope="module")
def bad(tmp_path_factory, icl):
    """An app of its own: scene ``target`` with two ICL frames, scene ``empty`` with none."""
    data_dir = tmp_path_factory.mktemp("bad-input-store")
    client, app = make_client(data_dir)
    with client:
        a = Api(client, data_dir, app)
        a.target = a.create_scene("target")
        a.empty = a.create_scene("empty")
        for i in (0, 12):
            a.add_icl(a.target, icl, i)
        a.settle(a.target)                # the map refined: the scene list reads the same from now on
        depth16 = cv2.imdecode(np.frombuffer(icl.depth(0), np.uint8), cv2.IMREAD_UNCHANGED)
        a.good = {"image": icl.image(0), "depth": icl.depth(0), "pose": icl.pose(0).tolist(), "intrinsics": icl.K}
        a.depth16 = depth16
        yield a


def field_named(r, field: str) -> bool:
    """The body names ``field``: our errors carry ``field``; FastAPI's own validation errors a ``loc``."""
    body = r.json()
    if isinstance(body.get("detail"), list):
        return any(field in map(str, e.get("loc", [])) for e in body["detail"])
    return body.get("field") == field and field in body["detail"]


@pytest.fixture
def unchanged(bad):
    """Yields; afterwards asserts the store looks exactly as before and the server is healthy."""
    before = {s: bad.frames(s) for s in (bad.target, bad.empty)}
    scenes = bad.c.get("/v1/scenes").json()
    yield
    assert {s: bad.frames(s) for s in (bad.target, bad.empty)} == before
    assert bad.c.get("/v1/scenes").json() == scenes
    tmp = bad.data_dir / "tmp"
    assert not tmp.exists() or not any(tmp.iterdir()), list(tmp.iterdir())
    assert bad.c.get("/healthz").status_code == 200
    assert bad.c.get("/readyz").json()["status"] == "ready"


# ---------------------------------------------------------------------------------------- frames
def _frame_cases():
    def k(**kw):
        return {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, **kw}

    def pose_with(fn):
        m = np.eye(4)
        fn(m)
        return m.tolist()

    return {
        # name: (changes to the good frame, status, field)
        "undecodable image": (lambda b: {"image": b"not an image at all"}, 422, "image"),
        "empty image": (lambda b: {"image": b""}, 422, "image"),
        "truncated jpeg": (lambda b: {"image": b.good["image"][:3000]}, 422, "image"),
        "image claims 50000x50000": (lambda b: {"image": fake_png(50000, 50000)}, 422, "image"),
        "image missing": (lambda b: {"image": None}, 422, "image"),
        "depth of a different size": (lambda b: {"depth": png(cv2.resize(b.depth16, (320, 240), interpolation=cv2.INTER_NEAREST))}, 422, "depth"),
        "depth 8-bit": (lambda b: {"depth": png((b.depth16 // 256).astype(np.uint8))}, 422, "depth"),
        "depth RGB": (lambda b: {"depth": png(np.dstack([b.depth16] * 3))}, 422, "depth"),
        "depth jpeg": (lambda b: {"depth": b.good["image"]}, 422, "depth"),
        "depth truncated": (lambda b: {"depth": b.good["depth"][:4000]}, 422, "depth"),
        "depth missing": (lambda b: {"depth": None}, 422, "depth"),
        "pose 3x3": (lambda b: {"pose": np.eye(3).tolist()}, 422, "pose"),
        "pose 3x4": (lambda b: {"pose": np.eye(4)[:3].tolist()}, 422, "pose"),
        "pose scaled R": (lambda b: {"pose": pose_with(lambda m: m.__setitem__((slice(0, 3), slice(0, 3)), 2 * np.eye(3)))}, 422, "pose"),
        "pose reflection": (lambda b: {"pose": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, 422, "pose"),
        "pose last row": (lambda b: {"pose": pose_with(lambda m: m.__setitem__((3, 0), 0.5))}, 422, "pose"),
        "pose NaN": (lambda b: {"pose": pose_with(lambda m: m.__setitem__((0, 3), math.nan))}, 422, "pose"),
        "pose inf": (lambda b: {"pose": pose_with(lambda m: m.__setitem__((1, 3), math.inf))}, 422, "pose"),
        "pose not JSON": (lambda b: {"pose": "[[1, 0, 0"}, 422, "pose"),
        "pose strings": (lambda b: {"pose": json.dumps([["a"] * 4] * 4)}, 422, "pose"),
        "pose missing": (lambda b: {"pose": None}, 422, "pose"),
        "intrinsics missing": (lambda b: {"intrinsics": None}, 422, "intrinsics"),
        "intrinsics fx 0": (lambda b: {"intrinsics": k(fx=0)}, 422, "intrinsics"),
        "intrinsics fy negative": (lambda b: {"intrinsics": k(fy=-525)}, 422, "intrinsics"),
        "intrinsics NaN": (lambda b: {"intrinsics": json.dumps(k(cx=math.nan))}, 422, "intrinsics"),
        "intrinsics not JSON": (lambda b: {"intrinsics": "fx=525"}, 422, "intrinsics"),
        "intrinsics missing key": (lambda b: {"intrinsics": {"fx": 525, "fy": 525, "cx": 319.5}}, 422, "intrinsics"),
        "intrinsics string value": (lambda b: {"intrinsics": k(fx="525")}, 422, "intrinsics"),
        "intrinsics a list of 3": (lambda b: {"intrinsics": [525, 525, 319.5]}, 422, "intrinsics"),
        "depth_intrinsics bad": (lambda b: {"depth_intrinsics": json.dumps(k(fx=-1))}, 422, "depth_intrinsics"),
        # lenses: a key the service does not know must not be ignored (a pose for another camera)
        "intrinsics unknown key": (lambda b: {"intrinsics": k(k1=0.2)}, 422, "intrinsics"),
        "distortion 3 terms": (lambda b: {"intrinsics": k(distortion=[0.1, 0.0, 0.0])}, 422, "intrinsics"),
        "distortion 6 terms": (lambda b: {"intrinsics": k(distortion=[0.1] + [0.0] * 5)}, 422, "intrinsics"),
        "distortion NaN": (lambda b: {"intrinsics": json.dumps(k(distortion=[math.nan, 0, 0, 0]))}, 422,
                           "intrinsics"),
        "distortion a string": (lambda b: {"intrinsics": k(distortion="0.2,0,0,0")}, 422, "intrinsics"),
        "distortion strings": (lambda b: {"intrinsics": k(distortion=["0.2", 0, 0, 0])}, 422, "intrinsics"),
        # r (1 - r^2) peaks at r = 0.58, inside the image's 0.76: two directions would meet in one pixel
        "distortion folds over": (lambda b: {"intrinsics": k(distortion=[-1.0, 0, 0, 0])}, 422, "intrinsics"),
        "depth distortion folds over": (lambda b: {"depth_intrinsics": k(distortion=[-1.0, 0, 0, 0])}, 422,
                                        "depth_intrinsics"),
        "depth_scale 0": (lambda b: {"depth_scale": "0"}, 422, "depth_scale"),
        "depth_scale negative": (lambda b: {"depth_scale": "-1000"}, 422, "depth_scale"),
        "depth_scale inf": (lambda b: {"depth_scale": "inf"}, 422, "depth_scale"),
        "depth_scale text": (lambda b: {"depth_scale": "mm"}, 422, "depth_scale"),
        "name too long": (lambda b: {"name": "n" * 201}, 422, "name"),
        # values that are numbers but cannot belong to a camera: they would only make infinities
        "intrinsics 400-digit integer": (lambda b: {"intrinsics": '{"fx": 1' + "0" * 400 + ', "fy": 525, '
                                                                  '"cx": 319.5, "cy": 239.5}'}, 422, "intrinsics"),
        "intrinsics fy 1e-300": (lambda b: {"intrinsics": k(fy=1e-300)}, 422, "intrinsics"),
        "intrinsics fx 1e300": (lambda b: {"intrinsics": k(fx=1e300)}, 422, "intrinsics"),
        "intrinsics cx 3e9": (lambda b: {"intrinsics": k(cx=3e9)}, 422, "intrinsics"),
        "pose 400-digit integer": (lambda b: {"pose": "[[1" + "0" * 400 + ",0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"},
                                   422, "pose"),
        "depth_scale 1e300": (lambda b: {"depth_scale": "1e300"}, 422, "depth_scale"),
        "depth all zero": (lambda b: {"depth": png(np.zeros_like(b.depth16))}, 422, "depth"),
    }


FRAME_CASES = _frame_cases()


@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_bad_frame(bad, unchanged, case):
    change, status, field = FRAME_CASES[case]
    r = _post_frame(bad, {**bad.good, **change(bad)})
    assert r.status_code == status, r.text
    assert field_named(r, field), r.text


def _post_frame(bad, f: dict, sid=None):
    """POST a frame from a dict of parts; a part that is None is left out of the request."""
    data = {k: v if isinstance(v, str) else json.dumps(v) for k, v in f.items()
            if k not in ("image", "depth") and v is not None}
    files = {k: (f"{k}.bin", f[k], "application/octet-stream") for k in ("image", "depth") if f[k] is not None}
    return bad.c.post(f"/v1/scenes/{sid or bad.target}/frames", data=data, files=files)


def test_good_frame_is_accepted_by_the_same_helpers(bad, icl):
    """Control for the cases above: the unchanged good frame registers (in a scratch scene)."""
    sid = bad.create_scene("scratch")
    r = _post_frame(bad, bad.good, sid)
    assert r.status_code == 201, r.text
    assert bad.c.delete(f"/v1/scenes/{sid}").status_code == 204


# ---------------------------------------------------------------------------------------- ids
WEIRD_IDS = ["nosuchscene", "0123456789ab", "%2E%2E%2Fetc", "..%2F..%2Fetc%2Fpasswd", "%2E%2E", "UPPER",
             "a" * 300, "a" * 5000, "-x", "x%00y", "%20"]


@pytest.mark.parametrize("sid", WEIRD_IDS, ids=lambda s: s[:20])
def test_unknown_or_weird_scene_id(bad, unchanged, icl, sid):
    g = bad.good
    for r in (bad.c.get(f"/v1/scenes/{sid}"),
              bad.c.get(f"/v1/scenes/{sid}/frames"),
              bad.c.get(f"/v1/scenes/{sid}/frames/1"),
              bad.c.delete(f"/v1/scenes/{sid}"),
              bad.c.delete(f"/v1/scenes/{sid}/frames/1"),
              bad.post_frame(sid, g["image"], g["depth"], g["pose"], g["intrinsics"]),
              bad.localize(sid, g["image"], g["intrinsics"]),
              bad.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("a.zip", b"PK\x03\x04", "application/zip")})):
        assert r.status_code == 404, (r.request.method, r.request.url, r.text)
    # the same id as a form field of /localize
    r = bad.localize(None, g["image"], g["intrinsics"], scene_id=sid.replace("%2F", "/").replace("%2E", "."))
    assert r.status_code == 404, r.text


def test_unknown_frame_and_job_ids(bad, unchanged):
    assert bad.c.get(f"/v1/scenes/{bad.target}/frames/999999").status_code == 404
    assert bad.c.delete(f"/v1/scenes/{bad.target}/frames/999999").status_code == 404
    assert bad.c.get(f"/v1/scenes/{bad.target}/frames/notanint").status_code == 422
    for jid in ("0123456789abcdef", "nosuchjob", "j" * 3000, "%2E%2E"):
        r = bad.c.get(f"/v1/jobs/{jid}")
        assert r.status_code == 404, r.text
        assert "unknown job id" in r.json()["detail"]
    assert bad.c.get("/v1/jobs/%2E%2E%2Fscenes").status_code == 404   # '../scenes': no route at all


def test_bad_scene_create(bad, unchanged):
    for body in ({"name": ""}, {"name": "   "}, {"name": "n" * 201}, {}, {"name": 5}, {"name": None}):
        r = bad.c.post("/v1/scenes", json=body)
        assert r.status_code == 422, (body, r.text)
        assert field_named(r, "name"), r.text
    r = bad.c.post("/v1/scenes", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text


# ---------------------------------------------------------------------------------------- localize
def test_localize_bad_input(bad, unchanged, icl):
    g = bad.good
    cases = {
        "undecodable image": (bad.localize(bad.target, b"\xff\xd8garbage", g["intrinsics"]), 422, "image"),
        "empty image": (bad.localize(bad.target, b"", g["intrinsics"]), 422, "image"),
        "intrinsics not JSON": (bad.localize(bad.target, g["image"], "{fx: 1}"), 422, "intrinsics"),
        "intrinsics NaN": (bad.localize(bad.target, g["image"], '{"fx": NaN, "fy": 1, "cx": 1, "cy": 1}'), 422, "intrinsics"),
        "intrinsics missing key": (bad.localize(bad.target, g["image"], {"fx": 1, "fy": 1, "cx": 1}), 422, "intrinsics"),
        "return_coordinates not a bool": (bad.localize(bad.target, g["image"], g["intrinsics"], return_coordinates="maybe"), 422, "return_coordinates"),
        "unknown method": (bad.localize(bad.target, g["image"], g["intrinsics"], method="sift"), 422, "method"),
        "intrinsics cx 3e9": (bad.localize(bad.target, g["image"], {**g["intrinsics"], "cx": 3e9}), 422, "intrinsics"),
        "intrinsics fx 1e-300": (bad.localize(bad.target, g["image"], {**g["intrinsics"], "fx": 1e-300}), 422,
                                 "intrinsics"),
        "intrinsics unknown key": (bad.localize(bad.target, g["image"], {**g["intrinsics"], "k1": 0.26}), 422,
                                   "intrinsics"),
        "distortion 7 terms": (bad.localize(bad.target, g["image"], {**g["intrinsics"], "distortion": [0.1] * 7}),
                               422, "intrinsics"),
        "distortion folds over": (bad.localize(bad.target, g["image"],
                                               {**g["intrinsics"], "distortion": [-1.0, 0, 0, 0]}), 422, "intrinsics"),
        "timestamp NaN": (bad.localize(bad.target, g["image"], g["intrinsics"], sequence_id="s", timestamp="nan"),
                          422, "timestamp"),
        "sequence without scene": (bad.localize(None, g["image"], g["intrinsics"], sequence_id="s"), 422,
                                   "sequence_id"),
    }
    for name, (r, status, field) in cases.items():
        assert r.status_code == status, (name, r.text)
        assert field_named(r, field), (name, r.text)
    r = bad.c.post(f"/v1/scenes/{bad.target}/localize", data={"intrinsics": json.dumps(g["intrinsics"])})
    assert r.status_code == 422 and field_named(r, "image"), r.text
    r = bad.c.post(f"/v1/scenes/{bad.target}/localize", files={"image": ("q.jpg", g["image"], "image/jpeg")})
    assert r.status_code == 422 and field_named(r, "intrinsics"), r.text


def test_localize_scene_without_frames_is_409(bad, unchanged):
    g = bad.good
    r = bad.localize(bad.empty, g["image"], g["intrinsics"])
    assert r.status_code == 409, r.text
    assert "no frames" in r.json()["detail"]


def test_localize_anywhere_without_any_frames_is_409(tmp_path, icl):
    client, _ = make_client(tmp_path / "store")
    with client:
        a = Api(client)
        a.create_scene("empty")
        r = a.localize(None, icl.image(0), icl.K)
        assert r.status_code == 409, r.text
        assert "no scene with frames" in r.json()["detail"]


# ---------------------------------------------------------------------------------------- imports
def _tar(members: dict) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            if isinstance(data, tuple):        # ("symlink", target)
                info.type, info.linkname = tarfile.SYMTYPE, data[1]
                t.addfile(info)
            else:
                info.size = len(data)
                t.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _zip(members: dict) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(zipfile.ZipInfo(name), data)
    return buf.getvalue()


def _import_cases(icl):
    frame = {f"frame-000000.{s}": (icl.dir / f"frame-000000.{s}").read_bytes()
             for s in ("color.jpg", "depth.png", "pose.txt")}
    return {
        "not an archive": (b"this is not an archive, just text" * 10, {}, "archive"),
        "random bytes": (bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8)), {}, "archive"),
        "empty upload": (b"", {}, "archive"),
        "truncated zip": (_zip(frame)[:500], {}, "archive"),
        "tar with ../": (_tar({**frame, "../evil.txt": b"gotcha"}), {}, "archive"),
        "tar with absolute path": (_tar({"/tmp/dsmloc-evil.txt": b"gotcha", **frame}), {}, "archive"),
        "tar with symlink": (_tar({**frame, "link": ("symlink", "/etc/passwd")}), {}, "archive"),
        "zip with ../": (_zip({**frame, "a/../../evil.txt": b"gotcha"}), {}, "archive"),
        "zip without a layout": (_zip({"readme.txt": b"hello"}), {}, "archive"),
        "TUM layout incomplete": (_zip({"rgb.txt": b"# nothing", "depth.txt": b""}), {}, "archive"),
        "intrinsics field bad": (_zip(frame), {"intrinsics": '{"fx": -1, "fy": 1, "cx": 0, "cy": 0}'}, "intrinsics"),
        "depth_intrinsics not JSON": (_zip(frame), {"depth_intrinsics": "{"}, "depth_intrinsics"),
        "depth_scale negative": (_zip(frame), {"depth_scale": "-5"}, "depth_scale"),
    }


def test_bad_imports(bad, unchanged, icl, tmp_path):
    for name, (archive, fields, field) in _import_cases(icl).items():
        r = bad.c.post(f"/v1/scenes/{bad.target}/import", data=fields,
                       files={"archive": ("upload.bin", archive, "application/octet-stream")})
        assert r.status_code == 422, (name, r.text)
        assert field_named(r, field), (name, r.text)
    r = bad.c.post(f"/v1/scenes/{bad.target}/import", data={"intrinsics": "{}"})
    assert r.status_code == 422 and field_named(r, "archive"), r.text
    # nothing escaped the extraction folder
    for root in (bad.data_dir.parent, tmp_path.parent):
        assert not list(root.rglob("evil.txt"))
    assert not (tmp_path.parent / "dsmloc-evil.txt").exists()


# ---------------------------------------------------------------------------------------- size limits
def _multipart(fields: dict, files: dict) -> tuple[bytes, str]:
    b = uuid.uuid4().hex
    out = []
    for k, v in fields.items():
        out += [f'--{b}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n'.encode(), str(v).encode(), b"\r\n"]
    for k, (fn, data) in files.items():
        out += [f'--{b}\r\nContent-Disposition: form-data; name="{k}"; filename="{fn}"\r\n'
                f"Content-Type: application/octet-stream\r\n\r\n".encode(), data, b"\r\n"]
    out.append(f"--{b}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={b}"


def test_oversized_uploads_are_413(tmp_path, icl):
    """max_upload_bytes=200 kB (frames, localize) and max_archive_bytes=300 kB (imports): bigger bodies
    get a 413, whether the size is announced (Content-Length) or only seen while streaming (chunked)."""
    client, _ = make_client(tmp_path / "store", max_upload_bytes=200_000, max_archive_bytes=300_000)
    noise = png(np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8))  # ~900 kB
    assert len(noise) > 300_000
    with client:
        a = Api(client, tmp_path / "store")
        sid = a.create_scene("small-limits")
        a.add_icl(sid, icl, 0)            # an ordinary frame (~100 kB) fits
        r = a.post_frame(sid, noise, icl.depth(0), icl.pose(0), icl.K)
        assert r.status_code == 413, r.text
        assert "too large" in r.json()["detail"] and "200000" in r.json()["detail"]
        r = a.localize(sid, noise, icl.K)
        assert r.status_code == 413, r.text
        r = a.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("a.zip", _zip({"x.bin": noise}), "application/zip")})
        assert r.status_code == 413 and "300000" in r.json()["detail"], r.text
        # an archive between the two limits is fine for /import (it fails later, as not a layout: 422)
        mid = _zip({"x.bin": noise[:250_000]})
        r = a.c.post(f"/v1/scenes/{sid}/import", files={"archive": ("a.zip", mid, "application/zip")})
        assert r.status_code == 422 and field_named(r, "archive"), r.text

        # chunked: no Content-Length, the middleware counts while streaming
        body, ctype = _multipart({"pose": json.dumps(icl.pose(0).tolist()), "intrinsics": json.dumps(icl.K)},
                                 {"image": ("a.png", noise), "depth": ("d.png", icl.depth(0))})

        def chunks():
            for i in range(0, len(body), 65536):
                yield body[i:i + 65536]

        r = a.c.post(f"/v1/scenes/{sid}/frames", content=chunks(), headers={"content-type": ctype})
        assert r.status_code == 413, r.text
        assert a.frames(sid) == 1
        assert not any((tmp_path / "store" / "tmp").glob("*"))
        assert a.c.get("/healthz").status_code == 200


# ---------------------------------------------------------------------------------------- outside tool
@pytest.mark.slow
def test_outside_bad_input_tool(server_factory, tmp_path, shared_tools):
    """/work/shared/tools/bad_input.py against a real uvicorn server: exit 0 = every case a clean 4xx."""
    server = server_factory(tmp_path / "store")
    p = subprocess.run([sys.executable, str(shared_tools / "bad_input.py"), server.url],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr + server.log.read_text()[-3000:]
    assert "13/13 bad inputs rejected cleanly" in p.stdout, p.stdout


@pytest.mark.parametrize("method", ["dsm", "top1", "sparse"])
def test_an_image_of_nothing_gets_no_pose(demo_api, demo_room, method):
    """A lens cap, a blank wall, sensor noise: correlation always has a best candidate, so the dense
    map of such an image is all outliers, and a RANSAC over 4800 cells still finds a few dozen that
    agree by chance. Those must not come back as a pose; a real view of the room still does."""
    rng = np.random.default_rng(11)
    k = dict(zip(("fx", "fy", "cx", "cy"), demo_room.intrinsics))
    h, w = demo_room.frames[1].rgb.shape[:2]
    nothing = {"grey": np.full((h, w, 3), 128, np.uint8),
               "noise": rng.integers(0, 256, (h, w, 3)).astype(np.uint8),
               "blocks": np.kron(rng.integers(0, 256, (h // 32 + 1, w // 32 + 1, 3)),
                                 np.ones((32, 32, 1)))[:h, :w].astype(np.uint8)}
    for name, image in nothing.items():
        r = demo_api.localize(demo_api.scene, png(image), k, method=method)
        assert r.status_code == 200, (name, r.text)
        body = r.json()
        assert body["localized"] is False and body["reason"], (name, body)
    real = demo_api.localize(demo_api.scene, png(demo_room.frames[1].rgb[..., ::-1]), k, method=method)
    assert real.status_code == 200 and real.json()["localized"] is True, real.text
