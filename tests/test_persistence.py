"""What is on disk survives: restarts give identical answers, kill -9 loses at most the frame in flight
(and never half of one), and a damaged scene is reported and fenced off while the others keep serving."""
import json
import shutil
import threading
import time

import httpx
import numpy as np
import pytest

from conftest import TUM_DIR, Api, make_client, tum_archive

A_FRAMES = [0, 12, 24, 36, 48, 60, 72]     # scene A: 7 frames, so a query retrieves 5 of them
B_FRAMES = [120, 132, 144]                 # scene B: another part of the same room
A_QUERY, B_QUERY = 6, 126                  # unregistered, next to A's and B's frames


def _snapshot(a: Api, sids, icl) -> dict:
    """Everything a client can read back, with localize answers minus their timings."""
    out = {"scenes": a.c.get("/v1/scenes").json(), "frames": {}, "localize": {}}
    for sid in sids:
        out["frames"][sid] = a.c.get(f"/v1/scenes/{sid}/frames").json()
    for q in (A_QUERY, 30):
        r = a.localize(sids[0], icl.image(q), icl.K, return_coordinates=True)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["localized"], body
        body.pop("timings_ms")
        out["localize"][q] = body
    r = a.localize(None, icl.image(B_QUERY), icl.K)
    body = r.json()
    body.pop("timings_ms")
    out["localize"]["anywhere"] = body
    return out


def test_restart_gives_identical_scenes_frames_and_poses(tmp_path, icl):
    data = tmp_path / "store"
    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        sids = [a.create_scene("a"), a.create_scene("b"), a.create_scene("empty")]
        for i in A_FRAMES[:5]:
            a.add_icl(sids[0], icl, i)
        for i in B_FRAMES:
            a.add_icl(sids[1], icl, i)
        before = _snapshot(a, sids, icl)
    assert before["localize"]["anywhere"]["scene_id"] == sids[1]

    for damage_index in (None, "delete", "garbage"):   # the index is derived data: rebuilt when lost
        index = data / "scenes" / sids[0] / "index.faiss"
        if damage_index == "delete":
            index.unlink()
        elif damage_index == "garbage":
            index.write_bytes(b"not a faiss index")
        client, _ = make_client(data)
        with client:
            after = _snapshot(Api(client, data), sids, icl)
        assert after == before, f"answers changed after a restart (index: {damage_index})"
        assert index.is_file()


# ---------------------------------------------------------------------------------------- damage
@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory, icl):
    """A closed data dir holding scenes A and B; tests corrupt copies of it."""
    data = tmp_path_factory.mktemp("two-scenes") / "store"
    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        ids = {"A": a.create_scene("A"), "B": a.create_scene("B")}
        frames = {"A": {i: a.add_icl(ids["A"], icl, i) for i in A_FRAMES},
                  "B": {i: a.add_icl(ids["B"], icl, i) for i in B_FRAMES}}
        uids = {}
    import sqlite3

    with sqlite3.connect(data / "dsmloc.sqlite") as db:
        uids = dict(db.execute("SELECT id, uid FROM frames").fetchall())
    return data, ids, frames, uids


def _truncate(p, size):
    with open(p, "r+b") as f:
        f.truncate(size)


CORRUPTIONS = {
    "xyz truncated to half": lambda d: _truncate(d / "xyz.npy", (d / "xyz.npy").stat().st_size // 2),
    "xyz short by 64 bytes": lambda d: _truncate(d / "xyz.npy", (d / "xyz.npy").stat().st_size - 64),
    "feats truncated to 0": lambda d: _truncate(d / "feats.npy", 0),
    "feats header overwritten": lambda d: (d / "feats.npy").write_bytes(b"garbage!" * 16 + (d / "feats.npy").read_bytes()[128:]),
    "feats deleted": lambda d: (d / "feats.npy").unlink(),
    "frame folder deleted": lambda d: shutil.rmtree(d),
}


@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
@pytest.mark.parametrize("which", ["retrieved", "not retrieved"])
def test_damaged_scene_is_reported_and_fenced_off(two_scenes, tmp_path, icl, corruption, which):
    """One frame file of scene A is damaged: A says so (GET), refuses to localize (409), and can be
    repaired by deleting the frame; scene B keeps serving, also through /localize without scene_id. ``which`` picks a frame
    that the query retrieves (0) or one it does not (72, the far end of A): either way A is fenced off,
    as the store promises ("a scene whose files are damaged ... refuses to localize")."""
    src, ids, frames, uids = two_scenes
    data = tmp_path / "store"
    shutil.copytree(src, data)
    fid = frames["A"][0 if which == "retrieved" else 72]
    CORRUPTIONS[corruption](data / "scenes" / ids["A"] / "frames" / uids[fid])

    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        assert client.get("/readyz").json()["status"] == "ready"
        scene_a, scene_b = a.scene(ids["A"]), a.scene(ids["B"])
        assert scene_a["damaged"] and f"frame {fid}" in scene_a["damaged"], scene_a
        assert scene_b["damaged"] is None
        listed = {s["id"]: s for s in client.get("/v1/scenes").json()}
        assert listed[ids["A"]]["damaged"] == scene_a["damaged"] and listed[ids["B"]]["damaged"] is None

        r = a.localize(ids["A"], icl.image(A_QUERY), icl.K)
        assert r.status_code == 409, r.text
        assert "damaged" in r.json()["detail"]

        r = a.localize(ids["B"], icl.image(B_QUERY), icl.K)
        assert r.status_code == 200 and r.json()["localized"], r.text
        for q in (A_QUERY, B_QUERY):   # the damaged scene is never the answer of a scene search
            r = a.localize(None, icl.image(q), icl.K)
            assert r.status_code == 200 and r.json()["scene_id"] == ids["B"], r.text

        a.add_icl(ids["B"], icl, 150)                  # B still takes frames
        assert a.frames(ids["B"]) == len(B_FRAMES) + 1
        # recovery: remove the damaged frame and A serves again; or drop A altogether
        assert client.delete(f"/v1/scenes/{ids['A']}/frames/{fid}").status_code == 204
        assert a.scene(ids["A"])["damaged"] is None
        r = a.localize(ids["A"], icl.image(A_QUERY), icl.K)
        assert r.status_code == 200 and r.json()["localized"], r.text
        assert client.delete(f"/v1/scenes/{ids['A']}").status_code == 204
        assert client.get(f"/v1/scenes/{ids['A']}").status_code == 404


# ---------------------------------------------------------------------------------------- kill -9
class Uploader(threading.Thread):
    """Registers ICL frames one after the other over HTTP until the server dies."""

    def __init__(self, url, sid, icl, indices):
        super().__init__(daemon=True)
        self.url, self.sid, self.icl, self.indices = url, sid, icl, indices
        self.created, self.in_flight, self.errors = [], None, []
        self.progress = threading.Condition()

    def run(self):
        with httpx.Client(base_url=self.url, timeout=120) as c:
            a = Api(c)
            for i in self.indices:
                self.in_flight = i
                try:
                    r = a.post_frame(self.sid, self.icl.image(i), self.icl.depth(i), self.icl.pose(i), self.icl.K,
                                     name=self.icl.name(i))
                except httpx.HTTPError as e:
                    self.errors.append(repr(e))
                    return
                with self.progress:
                    if r.status_code == 201:
                        self.created.append(i)
                        self.in_flight = None
                    else:
                        self.errors.append(f"{r.status_code} {r.text}")
                        return
                    self.progress.notify_all()


@pytest.mark.slow
def test_kill9_while_uploading_loses_at_most_the_frame_in_flight(server_factory, tmp_path, icl):
    data = tmp_path / "store"
    server = server_factory(data)
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = Api(c).create_scene("crash")
    up = Uploader(server.url, sid, icl, list(range(0, 211, 3)))
    up.start()
    with up.progress:
        assert up.progress.wait_for(lambda: len(up.created) >= 6 or up.errors, timeout=180), "uploads too slow"
    assert not up.errors, up.errors
    time.sleep(0.15)            # the next upload is now being decoded, featurised or written
    in_flight = up.in_flight
    server.kill9()
    up.join(timeout=60)
    created = list(up.created)
    assert up.errors, "the upload in flight should have died with the server"

    server = server_factory(data)
    with httpx.Client(base_url=server.url, timeout=120) as c:
        a = Api(c)
        scene = a.scene(sid)
        assert scene["damaged"] is None, scene
        names = [f["name"] for f in c.get(f"/v1/scenes/{sid}/frames").json()]
        expected = [icl.name(i) for i in created]
        # every acknowledged frame is there; the one in flight is there entirely or not at all
        assert names in (expected, expected + [icl.name(in_flight)]), (names, expected, in_flight)
        assert scene["frames"] == len(names)
        frame_dirs = [p for p in (data / "scenes" / sid / "frames").iterdir()]
        assert len(frame_dirs) == len(names) and not [p for p in frame_dirs if p.name.startswith(".")]
        r = a.localize(sid, icl.image(4), icl.K)
        assert r.status_code == 200 and r.json()["localized"], r.text
        pose = np.array(r.json()["pose"]["camera_to_world"])
        assert np.linalg.norm(pose[:3, 3] - icl.pose(4)[:3, 3]) < 0.05
        a.add_icl(sid, icl, 100)                         # and the store still takes frames
        assert a.frames(sid) == len(names) + 1


@pytest.mark.slow
def test_kill9_during_import_marks_the_job_interrupted(server_factory, tmp_path):
    data = tmp_path / "store"
    server = server_factory(data)
    archive = tum_archive(tmp_path, "tar.gz")
    with httpx.Client(base_url=server.url, timeout=120) as c:
        a = Api(c)
        sid = a.create_scene("tum")
        r = c.post(f"/v1/scenes/{sid}/import", files={"archive": ("c.tar.gz", archive.read_bytes(), "application/gzip")})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 180
        while (job := c.get(f"/v1/jobs/{job_id}").json())["registered"] < 5:
            assert job["status"] in ("queued", "running") and time.monotonic() < deadline, job
            time.sleep(0.1)
    server.kill9()

    server = server_factory(data)
    with httpx.Client(base_url=server.url, timeout=120) as c:
        a = Api(c)
        job = c.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "interrupted", job
        scene = a.scene(sid)
        assert scene["damaged"] is None, scene
        # the job's record lags the frames by at most the one registered just before the kill
        assert scene["frames"] - job["registered"] in (0, 1), (scene, job)
        assert 5 <= scene["frames"] < 58
        assert not any((data / "tmp").iterdir())           # the unpacked archive was swept
        rgb = sorted((TUM_DIR / "rgb").iterdir())[0]
        r = a.localize(sid, rgb.read_bytes(), {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6})
        assert r.status_code == 200, r.text
