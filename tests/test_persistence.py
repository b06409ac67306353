"""What is on disk survives: restarts give identical answers, kill -9 loses at most the frame in flight
(and never half of one), and a damaged scene is reported and fenced off while the others keep serving."""
import shutil
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from conftest import TUM_DIR, Api, make_client, tum_archive
from pipeline.errors import DamagedSceneError
from scene_store.store import SceneStore

A_FRAMES = [0, 12, 24, 36, 48, 60, 72]     # scene A: 7 frames, so a query retrieves 5 of them
B_FRAMES = [120, 132, 144]                 # scene B: another part of the same room
A_QUERY, B_QUERY = 6, 126                  # unregistered, next to A's and B's frames


def _snapshot(a: Api, sids, icl) -> dict:
    """Everything a client can read back, with localize answers minus their timings."""
    out = {"scenes": a.c.get("/v1/scenes").json(), "frames": {}, "localize": {}}
    for sid in sids:
        out["frames"][sid] = a.c.get(f"/v1/scenes/{sid}/frames").json()
    for key, sid, q in (("A", sids[0], A_QUERY), ("anywhere", None, B_QUERY)):
        r = a.localize(sid, icl.image(q), icl.K, return_coordinates=True)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["localized"], body
        body.pop("timings_ms")
        out["localize"][key] = body
    return out


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory, icl):
    """A closed data dir holding scenes A and B (and an empty one), and what the app that registered
    them answered before it shut down. Tests work on copies of the folder."""
    import sqlite3
    from contextlib import closing

    data = tmp_path_factory.mktemp("two-scenes") / "store"
    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        ids = {"A": a.create_scene("A"), "B": a.create_scene("B"), "empty": a.create_scene("empty")}
        frames = {"A": {i: a.add_icl(ids["A"], icl, i) for i in A_FRAMES},
                  "B": {i: a.add_icl(ids["B"], icl, i) for i in B_FRAMES}}
        a.settle(ids["A"]), a.settle(ids["B"])
        snapshot = _snapshot(a, [ids["A"], ids["B"], ids["empty"]], icl)
    assert snapshot["localize"]["anywhere"]["scene_id"] == ids["B"]
    with closing(sqlite3.connect(data / "dsmloc.sqlite")) as db:
        uids = dict(db.execute("SELECT id, uid FROM frames").fetchall())
    return SimpleNamespace(data=data, ids=ids, frames=frames, uids=uids, snapshot=snapshot)


def _copy(two_scenes, tmp_path) -> Path:
    data = tmp_path / "store"
    shutil.copytree(two_scenes.data, data)
    return data


@pytest.mark.parametrize("index_damage", [None, "deleted", "garbage"])
def test_restart_gives_identical_scenes_frames_and_poses(two_scenes, tmp_path, icl, index_damage):
    """A new app on the same data dir answers exactly as the one that registered the frames; the
    FAISS index is derived data, rebuilt from SQLite when it is lost or unreadable."""
    data = _copy(two_scenes, tmp_path)
    ids = two_scenes.ids
    index = data / "scenes" / ids["A"] / "index.faiss"
    if index_damage == "deleted":
        index.unlink()
    elif index_damage == "garbage":
        index.write_bytes(b"not a faiss index")
    client, _ = make_client(data)
    with client:
        after = _snapshot(Api(client, data), [ids["A"], ids["B"], ids["empty"]], icl)
    assert after == two_scenes.snapshot
    assert index.is_file() and index.stat().st_size > 1000


# ---------------------------------------------------------------------------------------- damage
def _truncate(p, size):
    with open(p, "r+b") as f:
        f.truncate(size)


CORRUPTIONS = {   # all change a file's size, which is what the cheap check on every GET looks at
    "xyz truncated to half": lambda d: _truncate(d / "xyz.npy", (d / "xyz.npy").stat().st_size // 2),
    "xyz short by 64 bytes": lambda d: _truncate(d / "xyz.npy", (d / "xyz.npy").stat().st_size - 64),
    "feats truncated to 0": lambda d: _truncate(d / "feats.npy", 0),
    "xyz padded": lambda d: (d / "xyz.npy").write_bytes((d / "xyz.npy").read_bytes() + bytes(12)),
    "feats deleted": lambda d: (d / "feats.npy").unlink(),
    "frame folder deleted": lambda d: shutil.rmtree(d),
}


def _corrupt(two_scenes, data, corruption, icl_index) -> int:
    fid = two_scenes.frames["A"][icl_index]
    CORRUPTIONS[corruption](data / "scenes" / two_scenes.ids["A"] / "frames" / two_scenes.uids[fid])
    return fid


@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_damaged_frame_is_reported(two_scenes, tmp_path, icl, corruption):
    """One frame file of scene A is damaged: GET says so (naming the frame), A's localize is a 409,
    B is not affected, and the server is ready."""
    data = _copy(two_scenes, tmp_path)
    fid = _corrupt(two_scenes, data, corruption, 0)
    ids = two_scenes.ids
    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        assert client.get("/readyz").json()["status"] == "ready"
        scene_a = a.scene(ids["A"])
        assert scene_a["damaged"] and f"frame {fid}" in scene_a["damaged"], scene_a
        assert a.scene(ids["B"])["damaged"] is None
        listed = {s["id"]: s["damaged"] for s in client.get("/v1/scenes").json()}
        assert listed == {ids["A"]: scene_a["damaged"], ids["B"]: None, ids["empty"]: None}
        r = a.localize(ids["A"], icl.image(A_QUERY), icl.K)
        assert r.status_code == 409, r.text
        assert "damaged" in r.json()["detail"] and f"frame {fid}" in r.json()["detail"]


def test_damaged_scene_is_fenced_off_and_others_serve(two_scenes, tmp_path, icl):
    """The damaged frame is one the query would not retrieve (72, the far end of A): A still refuses
    to localize, as the store promises ("a scene whose files are damaged ... refuses to localize"),
    rather than answer from a scene it knows is broken. B keeps serving, also through /localize
    without scene_id; deleting the bad frame repairs A."""
    data = _copy(two_scenes, tmp_path)
    fid = _corrupt(two_scenes, data, "xyz truncated to half", 72)
    ids = two_scenes.ids
    client, _ = make_client(data)
    with client:
        a = Api(client, data)
        r = a.localize(ids["A"], icl.image(A_QUERY), icl.K)
        assert r.status_code == 409 and "damaged" in r.json()["detail"], r.text
        r = a.localize(ids["B"], icl.image(B_QUERY), icl.K)
        assert r.status_code == 200 and r.json()["localized"], r.text
        for q in (A_QUERY, B_QUERY):   # the damaged scene is never the answer of a scene search
            r = a.localize(None, icl.image(q), icl.K)
            assert r.status_code == 200 and r.json()["scene_id"] == ids["B"], r.text
        a.add_icl(ids["B"], icl, 150)                  # B still takes frames
        assert a.frames(ids["B"]) == len(B_FRAMES) + 1

        assert client.delete(f"/v1/scenes/{ids['A']}/frames/{fid}").status_code == 204
        assert a.scene(ids["A"])["damaged"] is None
        r = a.localize(ids["A"], icl.image(A_QUERY), icl.K)
        assert r.status_code == 200 and r.json()["localized"], r.text
        assert client.delete(f"/v1/scenes/{ids['A']}").status_code == 204
        assert client.get(f"/v1/scenes/{ids['A']}").status_code == 404


def _overwrite_header(d):
    p = d / "feats.npy"
    p.write_bytes(b"garbage!" * 16 + p.read_bytes()[128:])      # same size: only reading can tell


@pytest.mark.parametrize("corruption", ["feats truncated to 0", "feats header overwritten", "xyz truncated to half"])
def test_store_load_views_raises_damaged_not_a_crash(two_scenes, tmp_path, corruption):
    """Below the HTTP fence: reading a damaged frame is a DamagedSceneError (409), never a bare
    EOFError/ValueError (500)."""
    data = _copy(two_scenes, tmp_path)
    if corruption == "feats header overwritten":
        fid = two_scenes.frames["A"][0]
        _overwrite_header(data / "scenes" / two_scenes.ids["A"] / "frames" / two_scenes.uids[fid])
    else:
        fid = _corrupt(two_scenes, data, corruption, 0)
    store = SceneStore(data)
    with pytest.raises(DamagedSceneError, match=f"frame {fid}"):
        store.load_views(two_scenes.ids["A"], [fid])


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
    server.kill9()
    up.join(timeout=60)
    assert not up.is_alive()
    created, in_flight = list(up.created), up.in_flight   # in_flight: the upload that got no answer
    assert up.errors and in_flight is not None, "the upload in flight should have died with the server"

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
def test_kill9_during_import_marks_the_job_interrupted(server_factory, tmp_path, shared_data):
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
        tmp = data / "tmp"                                    # the unpacked archive was swept
        assert not tmp.exists() or not any(tmp.iterdir()), list(tmp.iterdir())
        rgb = sorted((TUM_DIR / "rgb").iterdir())[0]
        r = a.localize(sid, rgb.read_bytes(), {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6})
        assert r.status_code == 200, r.text
