"""The cluster store against real servers started here: PostgreSQL 15 and SeaweedFS's S3 gateway
(tests/cluster_servers.py), dsmloc replicas as real uvicorn processes with different local data dirs.
Scenes are small generated rooms (scenegen), so nothing here needs ../shared/data."""
from __future__ import annotations

import io
import json
import os
import signal
import threading
import time
import zipfile

import cv2
import httpx
import numpy as np
import psycopg
import pytest

from cluster_servers import Postgres, Seaweed, postgres, seaweed  # noqa: F401 (fixtures)
from conftest import Api, make_client
from scene_store import open_store
from scene_store.backends import StoreUnavailable
from test_store import record

SEED, N_FRAMES = 11, 12
MAP = list(range(0, N_FRAMES, 2))     # registered
QUERIES = [3, 7]                      # never registered


@pytest.fixture(scope="module")
def room():
    from scenegen import generate_scene

    return generate_scene(SEED, n_frames=N_FRAMES, width=320, height=240)


def _png(a) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return buf.tobytes()


def frame_files(room, i):
    f = room.frames[i]
    depth = np.where(f.depth_m > 0, np.round(f.depth_m * 1000), 0).astype(np.uint16)
    return _png(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR)), _png(depth)


def k_of(room) -> dict:
    fx, fy, cx, cy = room.intrinsics
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}


def register(api: Api, room, frames, name="room", settle: bool = True) -> str:
    """The frames uploaded one by one; with ``settle``, once the service has refined them."""
    sid = api.create_scene(name)
    for i in frames:
        img, depth = frame_files(room, i)
        r = api.post_frame(sid, img, depth, room.frames[i].pose, k_of(room), name=f"frame-{i:06d}")
        assert r.status_code == 201, r.text
    return api.settle(sid) if settle else sid


def localize(api: Api, sid, room, i):
    img, _ = frame_files(room, i)
    return api.c.post(f"/v1/scenes/{sid}/localize", data={"intrinsics": json.dumps(k_of(room)), "method": "top1"},
                      files={"image": ("q.png", img, "image/png")})


def room_zip(room, tmp_path, frames) -> bytes:
    from scenegen.scene import SyntheticScene, write_7scenes_layout

    folder = tmp_path / "layout"
    write_7scenes_layout(SyntheticScene([room.frames[i] for i in frames], room.intrinsics, room.seed, room.room),
                         folder)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for p in sorted(folder.iterdir()):
            z.write(p, f"seq/{p.name}")
    return buf.getvalue()


@pytest.fixture
def cluster_env(postgres, seaweed, monkeypatch, request):
    """Environment naming the shared database and a bucket prefix of this test's own."""
    prefix = f"s3://dsmloc-test/{request.node.name[:40].replace('[', '-').strip(']')}-{os.getpid()}"
    env = {**seaweed.env(), "DSMLOC_DATABASE_URL": postgres.url, "DSMLOC_OBJECT_STORE": prefix}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return env


def store_for(tmp_path, env, name="s", **kw):
    return open_store(tmp_path / name, database_url=env["DSMLOC_DATABASE_URL"], object_store=env["DSMLOC_OBJECT_STORE"],
                      timeout_s=2, **kw)


# ------------------------------------------------------------------------------------------------
# the store itself
# ------------------------------------------------------------------------------------------------
def test_migrations_are_versioned_and_applied_once(cluster_env, tmp_path):
    from scene_store.postgres import migrations

    a = store_for(tmp_path, cluster_env, "a")
    b = store_for(tmp_path, cluster_env, "b")   # a second replica starting: nothing applied twice
    with psycopg.connect(cluster_env["DSMLOC_DATABASE_URL"]) as c:
        rows = c.execute("SELECT version, name FROM schema_version ORDER BY version").fetchall()
    assert rows == [(n, name) for n, name, _ in migrations()]
    assert rows[0] == (1, "0001_initial.sql")
    assert a.meta.migrate() == b.meta.migrate() == len(rows)
    a.close(), b.close()


def test_two_stores_share_frames_bit_for_bit(cluster_env, tmp_path):
    rng = np.random.default_rng(3)
    a, b = store_for(tmp_path, cluster_env, "a"), store_for(tmp_path, cluster_env, "b")
    scene = a.create_scene("shared")
    recs = [record(rng, f"f{i}") for i in range(3)]
    ids = [a.add_frame(scene.id, r) for r in recs]
    assert b.get_scene(scene.id).frames == 3 and not (tmp_path / "b" / "scenes").exists()
    for rec, view in zip(recs, b.load_views(scene.id, ids)):
        for lv, f in zip(view.feats, rec.feats):
            assert np.array_equal(lv, f.astype(np.float16))
        assert np.array_equal(view.xyz[2], rec.xyz[2], equal_nan=True)
        assert np.array_equal(np.asarray(view.kp_xyz), rec.kp_xyz) if rec.kp_xyz is not None else True
    assert [fid for fid, _ in b.search(scene.id, recs[1].descriptor, 1)] == [ids[1]]
    # the index is derived data keyed by the scene version: B built it and stored it for others
    version = b.meta.version(scene.id)
    keys = [k for k, _ in b.blobs.listing(b.blobs.key("scenes", scene.id, "index") + "/")]
    assert keys == [b.blobs.key("scenes", scene.id, "index", f"{version:012d}.faiss")]
    a.delete_frame(scene.id, ids[0])
    assert [fid for fid, _ in b.search(scene.id, recs[0].descriptor, 3)] != [] and \
        ids[0] not in [fid for fid, _ in b.search(scene.id, recs[0].descriptor, 3)]
    a.delete_scene(scene.id)
    assert list(b.blobs.listing(b.blobs.key("scenes", scene.id) + "/")) == []
    a.close(), b.close()


def test_an_object_without_a_row_is_invisible_and_swept(cluster_env, tmp_path):
    """What a writer killed between its PUT and its INSERT leaves: never a frame, removed when old."""
    from scene_store.store import frame_arrays

    rng = np.random.default_rng(4)
    a = store_for(tmp_path, cluster_env, "a")
    scene = a.create_scene("orphans")
    fid = a.add_frame(scene.id, record(rng, "kept"))
    _, arrays = frame_arrays(record(rng, "orphan"))
    a.blobs.put_frame(scene.id, "deadbeef" * 4, arrays)
    assert [f.id for f in a.list_frames(scene.id)] == [fid] and a.get_scene(scene.id).frames == 1
    frames_prefix = a.blobs.key("scenes", scene.id, "frames") + "/"
    a.sweep()                                      # young: may be a live writer's, kept
    assert len(list(a.blobs.listing(frames_prefix))) == 2
    store_for(tmp_path, cluster_env, "b", orphan_age_s=0).close()   # a replica starting sweeps old orphans
    assert [k.rsplit("/", 1)[1] for k, _ in a.blobs.listing(frames_prefix)] == [f"{a.meta.frame(scene.id, fid)['uid']}.npz"]
    assert len(a.load_views(scene.id, [fid])) == 1
    a.close()


def test_frame_cache_is_bounded_and_evicts_least_recently_used(cluster_env, tmp_path):
    rng = np.random.default_rng(5)
    a = store_for(tmp_path, cluster_env, "a")
    scene = a.create_scene("cache")
    ids = [a.add_frame(scene.id, record(rng, f"f{i}")) for i in range(4)]
    frame_bytes = 1_000_000   # 0.88 MB of arrays each (3 levels of 64 float16 channels + xyz + nothing else)
    b = store_for(tmp_path, cluster_env, "b", cache_bytes=2 * frame_bytes)
    cache = b.blobs.cache
    b.load_views(scene.id, ids[:2])
    assert (cache.misses, cache.hits) == (2, 0)
    b.load_views(scene.id, [ids[0]])               # ids[0] is now the most recently used
    b.load_views(scene.id, [ids[2]])               # evicts ids[1], the least recently used
    assert cache.bytes <= 2 * frame_bytes
    uids = {i: b.meta.frame(scene.id, i)["uid"] for i in ids}
    assert uids[ids[0]] in cache and uids[ids[2]] in cache and uids[ids[1]] not in cache
    assert sorted(p.name for p in (tmp_path / "b" / "cache").iterdir()) == sorted([uids[ids[0]], uids[ids[2]]])
    hits = cache.hits
    b.load_views(scene.id, [ids[0]])
    assert cache.hits == hits + 1
    a.close(), b.close()


def test_a_rewrites_source_arrays_are_whole_even_where_the_cache_lost_the_frame(tmp_path, monkeypatch):
    """``FrameCache.arrays``, what a rewrite copies from: every array of the frame, read under the
    eviction lock; where the folder went before the lock (a cache of under two frames), from the object."""
    from scene_store.objects import FrameCache, _frame_object

    rng = np.random.default_rng(3)
    arrays = {"feats.npy": rng.standard_normal((40, 8)).astype(np.float16),
              "xyz.npy": rng.standard_normal((40, 3)).astype(np.float32),
              "kp_xyz.npy": rng.standard_normal((5, 3)).astype(np.float32)}
    data = _frame_object(arrays)
    fetched = []

    def fetch():
        fetched.append(1)
        return data

    cache = FrameCache(tmp_path / "cache", max_bytes=10 * len(data))
    for got in (cache.arrays("u1", fetch), cache.arrays("u1", fetch)):      # fetched once, then cached
        assert got.keys() == arrays.keys() and all(np.array_equal(got[n], a) for n, a in arrays.items())
    assert len(fetched) == 1
    real_get = cache.get

    def evicted_after(uid, fetch):                  # another thread's fetch evicts it before the lock
        path = real_get(uid, fetch)
        cache.drop(uid)
        return path

    monkeypatch.setattr(cache, "get", evicted_after)
    got = cache.arrays("u1", fetch)
    assert got.keys() == arrays.keys() and all(np.array_equal(got[n], a) for n, a in arrays.items())


def test_object_store_down_fails_uncached_reads_and_writes_cleanly(postgres, tmp_path, monkeypatch):
    sw = Seaweed()   # its own server: this test stops it
    try:
        env = {**sw.env(), "DSMLOC_DATABASE_URL": postgres.url, "DSMLOC_OBJECT_STORE": "s3://dsmloc-down/t"}
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        rng = np.random.default_rng(6)
        a = store_for(tmp_path, env, "a")
        scene = a.create_scene("s3-down")
        ids = [a.add_frame(scene.id, record(rng, f"f{i}")) for i in range(3)]
        a.load_views(scene.id, [ids[0]])           # cached here
        sw.stop(signal.SIGKILL)   # crashed: connections refused
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable):
            a.load_views(scene.id, [ids[1]])
        assert time.monotonic() - t0 < 30
        assert len(a.load_views(scene.id, [ids[0]])) == 1       # the cached frame still serves
        assert a.search(scene.id, np.ones(4096, np.float32) / 64, 3)   # the index is rebuilt from the database
        with pytest.raises(StoreUnavailable):
            a.add_frame(scene.id, record(rng, "while-down"))
        assert a.get_scene(scene.id).frames == 3                   # object first: no row without its object
        sw.start()
        assert len(a.load_views(scene.id, ids)) == 3               # recovers, nothing corrupted
        a.close()
    finally:
        sw.close()


def test_database_down_is_unavailable_and_the_pool_recovers(seaweed, tmp_path, monkeypatch):
    pg = Postgres()   # its own server: this test stops it
    try:
        env = {**seaweed.env(), "DSMLOC_DATABASE_URL": pg.url, "DSMLOC_OBJECT_STORE": "s3://dsmloc-test/dbdown"}
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        a = store_for(tmp_path, env, "a")
        scene = a.create_scene("db-down")
        pg.stop()
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable):
            a.list_scenes()
        assert time.monotonic() - t0 < 15
        pg.start()
        deadline = time.monotonic() + 20
        while True:
            try:
                assert [s.id for s in a.list_scenes()] == [scene.id]
                break
            except StoreUnavailable:
                assert time.monotonic() < deadline, "the pool did not reconnect"
                time.sleep(0.5)
        a.close()
    finally:
        pg.close()


# ------------------------------------------------------------------------------------------------
# replicas: real uvicorn processes, each with its own local data dir, on one database and bucket
# ------------------------------------------------------------------------------------------------
def test_register_through_one_replica_localize_through_the_other(cluster_env, server_factory, tmp_path, room,
                                                                  monkeypatch):
    """The queries go to b the moment the uploads to a end, as api_client.py's do: b's refiner claims the
    frames (a would wait an hour of quiet), refines the ones each query chose first, and the query waits
    for them (DSMLOC_REFINE_WAIT_S), so b answers as the embedded store does on the settled map."""
    monkeypatch.setenv("DSMLOC_REFINE_AFTER_S", "3600")
    a = server_factory(tmp_path / "a")
    monkeypatch.delenv("DSMLOC_REFINE_AFTER_S")
    b = server_factory(tmp_path / "b")
    with httpx.Client(base_url=a.url, timeout=120) as ca, httpx.Client(base_url=b.url, timeout=120) as cb:
        sid = register(Api(ca), room, MAP, settle=False)
        answers = [localize(Api(cb), sid, room, q) for q in QUERIES]
    assert "settle" in answers[0].json()["timings_ms"]         # the first waited for its frames
    assert not (tmp_path / "b" / "dsmloc.sqlite").exists() and not (tmp_path / "a" / "scenes").exists()
    client, _ = make_client(tmp_path / "embedded")   # the same frames in the embedded store
    with client:
        api = Api(client)
        esid = register(api, room, MAP)
        expected = [localize(api, esid, room, q) for q in QUERIES]
    for q, got, want in zip(QUERIES, answers, expected):
        assert got.status_code == want.status_code == 200, (got.text, want.text)
        assert got.json()["localized"] and want.json()["localized"]
        np.testing.assert_allclose(got.json()["pose"]["camera_to_world"], want.json()["pose"]["camera_to_world"],
                                   atol=1e-6)
        err = np.linalg.norm(np.array(got.json()["pose"]["camera_to_world"])[:3, 3] - room.frames[q].pose[:3, 3])
        assert err < 0.1, f"query {q}: {err:.3f} m off"


def _job_owner(url: str, job_id: str) -> str | None:
    with psycopg.connect(url) as c:
        row = c.execute("SELECT owner FROM jobs WHERE id = %s", (job_id,)).fetchone()
    return row[0] if row else None


def test_a_replica_killed_mid_import_the_other_resumes_the_job(cluster_env, server_factory, tmp_path, room,
                                                                 monkeypatch):
    monkeypatch.setenv("DSMLOC_JOB_LEASE_S", "3")
    servers = {s.proc.pid: s for s in (server_factory(tmp_path / "a"), server_factory(tmp_path / "b"))}
    a = next(iter(servers.values()))
    archive = room_zip(room, tmp_path, list(range(N_FRAMES)))
    with httpx.Client(base_url=a.url, timeout=120) as ca:
        sid = Api(ca).create_scene("killed")
        r = ca.post(f"/v1/scenes/{sid}/import", files={"archive": ("room.zip", archive, "application/zip")})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 120
        while True:   # wait until some replica has registered a frame or two, then kill that one
            job = ca.get(f"/v1/jobs/{job_id}").json()
            if job["status"] == "running" and job["done"] >= 2:
                break
            assert job["status"] in ("queued", "running") and time.monotonic() < deadline, job
            time.sleep(0.1)
    owner = _job_owner(cluster_env["DSMLOC_DATABASE_URL"], job_id)
    victim = servers[int(owner.split("-")[-2])]
    victim.kill9()
    survivor = next(s for s in servers.values() if s is not victim)
    with httpx.Client(base_url=survivor.url, timeout=120) as c:
        api = Api(c)
        # the survivor resumes it from the archive in the object store once the lease has run out
        job = api.wait_job(job_id, timeout_s=240)
        assert job["status"] == "done" and job["done"] == job["total"] == N_FRAMES, job
        assert _job_owner(cluster_env["DSMLOC_DATABASE_URL"], job_id) is None    # lease released
        frames = c.get(f"/v1/scenes/{sid}/frames").json()
        names = [f["name"] for f in frames]
        assert sorted(names) == [f"frame-{i:06d}" for i in range(N_FRAMES)], names   # each once: none twice
        assert sorted(job["frame_ids"]) == sorted(f["id"] for f in frames)
        # no half-frame visible: every frame a row names loads whole, from a third store's view too
        check = store_for(tmp_path, cluster_env, "check")
        assert len(check.load_views(sid, [f["id"] for f in frames])) == N_FRAMES
        check.close()
        assert localize(api, sid, room, QUERIES[0]).json()["localized"]


def test_database_restarted_under_load_503_then_recovers(seaweed, server_factory, tmp_path, room, monkeypatch):
    pg = Postgres()
    try:
        for k, v in {**seaweed.env(), "DSMLOC_DATABASE_URL": pg.url,
                     "DSMLOC_OBJECT_STORE": "s3://dsmloc-test/restart", "DSMLOC_STORE_TIMEOUT_S": "2"}.items():
            monkeypatch.setenv(k, v)
        s = server_factory(tmp_path / "a")
        pid = s.proc.pid
        with httpx.Client(base_url=s.url, timeout=60) as c:
            api = Api(c)
            sid = register(api, room, MAP)
            log, stop = [], threading.Event()

            def load():
                with httpx.Client(base_url=s.url, timeout=60) as c2:
                    while not stop.is_set():
                        t = time.monotonic()
                        code = localize(Api(c2), sid, room, QUERIES[0]).status_code
                        log.append((t, code, time.monotonic() - t))

            th = threading.Thread(target=load)
            th.start()
            time.sleep(2)
            stopping = time.monotonic()
            pg.stop()                       # returns once the server is down (on a loaded machine, seconds)
            down = time.monotonic()
            time.sleep(4)
            assert c.get("/readyz").status_code == 503 and c.get("/healthz").status_code == 200
            up = time.monotonic()
            pg.start()
            deadline = time.monotonic() + 30
            while not any(t > up and code == 200 for t, code, _ in log):
                assert time.monotonic() < deadline, log[-10:]
                time.sleep(0.2)
            stop.set()
            th.join(60)
            assert s.proc.poll() is None and s.proc.pid == pid          # no restart of dsmloc
            # requests that started and ended while the database was down; one still waiting for the
            # pool (up to DSMLOC_STORE_TIMEOUT_S) when it came back may rightly succeed
            during = [code for t, code, dt in log if down + 1 < t and t + dt < up]
            assert during and set(during) == {503}, during
            assert {code for t, code, dt in log if t + dt < stopping} == {200}   # all served before the stop
            back = min(t + dt for t, code, dt in log if t > up and code == 200) - up
            print(f"\nfigure: database down: {len(during)} localize answered 503 in median "
                  f"{1e3 * np.median([dt for t, c, dt in log if down + 1 < t and t + dt < up]):.0f} ms; first 200 "
                  f"{back:.1f} s after the database was back (pg_ctl start -w returned)")
            assert c.get("/readyz").status_code == 200
            assert api.frames(sid) == len(MAP)
    finally:
        pg.close()


def test_object_store_unreachable_503_for_uncached_frames(postgres, server_factory, tmp_path, room, monkeypatch):
    sw = Seaweed()
    try:
        for k, v in {**sw.env(), "DSMLOC_DATABASE_URL": postgres.url,
                     "DSMLOC_OBJECT_STORE": "s3://dsmloc-unreachable/t", "DSMLOC_STORE_TIMEOUT_S": "2"}.items():
            monkeypatch.setenv(k, v)
        a, b = server_factory(tmp_path / "a"), server_factory(tmp_path / "b")
        with httpx.Client(base_url=a.url, timeout=60) as ca, httpx.Client(base_url=b.url, timeout=60) as cb:
            warm, cold = register(Api(ca), room, MAP, "warm"), register(Api(ca), room, MAP, "cold")
            first = localize(Api(cb), warm, room, QUERIES[0])
            assert first.status_code == 200, first.text             # B has fetched the frames it retrieved
            sw.stop(signal.SIGKILL)   # crashed: connections refused
            again = localize(Api(cb), warm, room, QUERIES[0])
            assert again.status_code == 200 and again.json()["pose"] == first.json()["pose"]
            t0 = time.monotonic()
            r = localize(Api(cb), cold, room, QUERIES[0])           # B never read these frames
            print(f"\nfigure: object store down: uncached localize 503 after {time.monotonic() - t0:.2f} s, "
                  "cached 200")
            assert r.status_code == 503 and "object store" in r.json()["detail"], r.text
            img, depth = frame_files(room, 1)
            r = Api(ca).post_frame(cold, img, depth, room.frames[1].pose, k_of(room))
            assert r.status_code == 503, r.text
            assert Api(cb).frames(cold) == len(MAP)                 # metadata still serves; no row was added
            sw.start()
            r = localize(Api(cb), cold, room, QUERIES[0])
            assert r.status_code == 200 and r.json()["pose"] == first.json()["pose"], r.text
    finally:
        sw.close()


def test_an_older_schema_is_upgraded_in_place(postgres, seaweed, tmp_path, monkeypatch):
    """A database at schema 1 (a replica of an early release made it) gets the later migrations and keeps its rows."""
    from scene_store.postgres import migrations

    for k, v in seaweed.env().items():
        monkeypatch.setenv(k, v)
    with psycopg.connect(postgres.url, autocommit=True) as c:
        c.execute("CREATE DATABASE upgrade_test")
    url = postgres.url.rsplit("/", 1)[0] + "/upgrade_test"
    (number, name, sql), *_ = migrations()
    with psycopg.connect(url) as c:
        c.execute("CREATE TABLE schema_version (version INTEGER PRIMARY KEY, name TEXT NOT NULL, "
                  "applied_at DOUBLE PRECISION NOT NULL)")
        c.execute(sql)
        c.execute("INSERT INTO schema_version VALUES (%s, %s, 0)", (number, name))
        c.execute("INSERT INTO scenes (id, name, created_at) VALUES ('old', 'from release 1', 0)")
    store = open_store(tmp_path / "s", database_url=url, object_store="s3://dsmloc-test/upgrade")
    assert [(s.name, s.keypoints) for s in store.list_scenes()] == [("from release 1", "sift")]   # schema 4
    with psycopg.connect(url) as c:
        assert [r[0] for r in c.execute("SELECT version FROM schema_version ORDER BY version")] == \
            [n for n, _, _ in migrations()]
        assert c.execute("SELECT column_name FROM information_schema.columns WHERE table_name = 'jobs' "
                         "AND column_name = 'attempts'").fetchone() == ("attempts",)
    store.close()


def test_a_video_sequence_sticks_to_one_replica_through_haproxy(cluster_env, server_factory, tmp_path, room):
    """deploy/haproxy.cfg hashes on X-Sequence-ID: every frame of a sequence reaches the replica that
    holds its previous frame; requests without the header go round robin."""
    from cluster_servers import Haproxy
    from conftest import metric_sample

    a, b = server_factory(tmp_path / "a"), server_factory(tmp_path / "b")
    lb = Haproxy([a.url.removeprefix("http://"), b.url.removeprefix("http://")], tmp_path)
    try:
        with httpx.Client(base_url=lb.url, timeout=120) as c:
            sid = register(Api(c), room, MAP)
            for seq in ("walk-1", "walk-2"):
                for t, q in enumerate(QUERIES * 2):
                    img, _ = frame_files(room, q)
                    r = c.post(f"/v1/scenes/{sid}/localize", headers={"X-Sequence-ID": seq},
                               data={"intrinsics": json.dumps(k_of(room)), "method": "top1", "sequence_id": seq,
                                     "timestamp": str(0.1 * t)},
                               files={"image": ("q.png", img, "image/png")})
                    assert r.status_code == 200, r.text
                counts = []
                for s in (a, b):
                    text = httpx.get(s.url + "/metrics").text
                    counts.append(sum(metric_sample(text, f'dsmloc_localize_total{{method="top1",outcome="{o}"}}', 0.0)
                                      for o in ("localized", "only_inliers", "too_few_inliers")))
                # all of this sequence's frames (4 per sequence so far) went to one replica
                assert sorted(counts)[0] % 4 == 0 and sum(counts) == 4 * (1 + (seq == "walk-2")), counts
            for _ in range(6):   # without the header: round robin over both
                assert c.get(f"/v1/scenes/{sid}").status_code == 200
            gets = [metric_sample(httpx.get(s.url + "/metrics").text,
                                  'dsmloc_http_requests_total{method="GET",route="/v1/scenes/{scene_id}",status="200"}',
                                  0.0) for s in (a, b)]
            assert gets[0] > 0 and gets[1] > 0, gets
    finally:
        lb.close()


def test_a_frame_object_deleted_behind_our_back_is_a_damaged_scene_not_a_crash(cluster_env, tmp_path):
    from pipeline.errors import DamagedSceneError

    rng = np.random.default_rng(8)
    a = store_for(tmp_path, cluster_env, "a")
    hurt, fine = a.create_scene("hurt"), a.create_scene("fine")
    hurt_ids = [a.add_frame(hurt.id, record(rng, f"h{i}")) for i in range(2)]
    fine_id = a.add_frame(fine.id, record(rng, "f"))
    a.blobs.delete(a.blobs._frame_key(hurt.id, a.meta.frame(hurt.id, hurt_ids[1])["uid"]))
    a.blobs.put(a.blobs._frame_key(hurt.id, a.meta.frame(hurt.id, hurt_ids[0])["uid"]), b"not a zip")
    b = store_for(tmp_path, cluster_env, "b")
    for fid, why in ((hurt_ids[1], "missing from the object store"), (hurt_ids[0], "unreadable")):
        with pytest.raises(DamagedSceneError, match=why):
            b.load_views(hurt.id, [fid])
    assert len(b.load_views(fine.id, [fine_id])) == 1
    assert list((tmp_path / "b" / "cache").iterdir()) != [] and \
        not any(p.name.startswith(".") for p in (tmp_path / "b" / "cache").iterdir())   # no half-fetched folder
    a.close(), b.close()


def test_job_queue_claims_each_job_once_resumes_dead_leases_and_gives_up_after_three(cluster_env, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from scene_store.postgres import LeaseLost, PostgresMetadata
    from scene_store.store import JobInfo

    a = store_for(tmp_path, cluster_env, "a")
    scene = a.create_scene("queue")
    now = time.time()
    jobs = [JobInfo(f"q{i:02d}-{os.getpid()}", scene.id, "queued", 0, 1, [], [], now + i * 1e-3, now) for i in range(12)]
    for j in jobs:
        a.meta.insert_job(j, {}, None)
    metas = [PostgresMetadata(cluster_env["DSMLOC_DATABASE_URL"]) for _ in range(3)]

    def drain(k):
        got = []
        while (c := metas[k].claim_job(f"replica-{k}", 60)) is not None:
            if c[1].id.startswith("q"):
                got.append(c[1].id)
        return got

    with ThreadPoolExecutor(3) as pool:
        claimed = [j for got in pool.map(drain, range(3)) for j in got]
    assert sorted(claimed) == sorted(j.id for j in jobs)          # SKIP LOCKED: each job exactly once
    # a lease that runs out is resumed by the next claimant, and the old owner can no longer write
    victim = jobs[0]
    owner = next(m for m in metas if victim.id in m._owned)
    with psycopg.connect(cluster_env["DSMLOC_DATABASE_URL"]) as c:
        c.execute("UPDATE jobs SET status='done' WHERE id <> %s AND scene_id = %s", (victim.id, scene.id))
        c.execute("UPDATE jobs SET lease_until = 0 WHERE id = %s", (victim.id,))
    what, job, _, _ = a.meta.claim_job("rescuer", 60)
    assert (what, job.id) == ("resume", victim.id)
    assert not owner.renew(victim.id, 60)
    with pytest.raises(LeaseLost):
        owner.update_job(victim)
    # a job whose replicas keep dying is given up after three claims
    for _ in range(2):
        with psycopg.connect(cluster_env["DSMLOC_DATABASE_URL"]) as c:
            c.execute("UPDATE jobs SET lease_until = 0 WHERE id = %s", (victim.id,))
        what, job, _, _ = a.meta.claim_job("rescuer", 60)
    assert what == "interrupted" and job.status == "interrupted" and "attempt 3 of 3" in job.errors[-1]["error"]
    assert a.get_job(victim.id).status == "interrupted" and a.meta.claim_job("rescuer", 60) is None
    for m in metas:
        m.close()
    a.close()


def test_replaced_keypoints_reach_the_object_store(cluster_env, tmp_path):
    """The cluster backend rewrites the frame's object: another replica with a cold cache reads the
    new points."""
    from test_store import check_replace_keypoints

    a = store_for(tmp_path, cluster_env, "a")
    sid, fid, new = check_replace_keypoints(a, np.random.default_rng(6))
    b = store_for(tmp_path, cluster_env, "b")
    assert np.array_equal(np.asarray(b.load_views(sid, [fid])[0].kp_xyz), new)
    a.close(), b.close()


def test_a_frame_read_while_its_keypoints_are_rewritten_is_read_whole_from_the_cache(cluster_env, tmp_path):
    """The store suite's contract (test_store.check_reads_while_rewritten) on PostgreSQL + S3: the old
    uid's cached folder goes in one rename too, and nothing renamed away is left. (A reader that
    fetched an old uid just before its object went may cache it again: dead space until the cache
    evicts it, never read, since no row names it.)"""
    from test_store import check_reads_while_rewritten

    a = store_for(tmp_path, cluster_env, "a")
    sid, fid = check_reads_while_rewritten(a, np.random.default_rng(12))
    cached = [d.name for d in a.blobs.cache.root.iterdir()]
    assert a.meta.frame(sid, fid)["uid"] in cached and not [n for n in cached if n.startswith(".")]
    a.close()


def test_a_frame_rewritten_by_one_replica_is_read_new_by_one_that_had_it_cached(cluster_env, tmp_path):
    """A rewritten frame is a new object under a new uid, so no replica serves the copy it cached of
    the old one. (The rewrite went to the same key once, and replica B, whose refiner had read the
    frame, kept serving the old points: its pose was 0.3 mm from the embedded store's in
    test_register_through_one_replica_localize_through_the_other.) The old object is deleted."""
    from test_store import record, with_keypoints

    rng = np.random.default_rng(8)
    a, b = store_for(tmp_path, cluster_env, "a"), store_for(tmp_path, cluster_env, "b")
    sid = a.create_scene("cached").id
    rec = with_keypoints(record(rng, "f"), rng)
    fid = a.add_frame(sid, rec)
    assert np.array_equal(np.asarray(b.load_views(sid, [fid])[0].kp_xyz), rec.kp_xyz)    # b caches it
    for writer in (a, b, a):
        new = rng.standard_normal(rec.kp_xyz.shape).astype(np.float32)
        writer.replace_keypoints(sid, fid, new)
        for reader in (a, b):
            assert np.array_equal(np.asarray(reader.load_views(sid, [fid])[0].kp_xyz), new)
    objects = [k for k, _ in a.blobs.listing(a.blobs.key("scenes", sid, "frames") + "/")]
    assert objects == [a.blobs.key("scenes", sid, "frames", f"{a.meta.frame(sid, fid)['uid']}.npz")]
    a.close(), b.close()


def test_a_scenes_keypoint_layer_is_kept_in_the_database(cluster_env, tmp_path):
    """The store suite's contract (test_store.check_keypoint_layers) on PostgreSQL + S3: the layer is
    a column of schema 4, read back by another replica."""
    from test_store import check_keypoint_layers

    stores = [store_for(tmp_path, cluster_env, "a")]

    def another_replica():
        stores.append(store_for(tmp_path, cluster_env, f"replica-{len(stores)}"))
        return stores[-1]

    check_keypoint_layers(stores[0], another_replica, np.random.default_rng(9))
    for s in stores:
        s.close()


def test_refinement_queue_is_shared_by_replicas(postgres, seaweed, tmp_path, monkeypatch):
    """The same contract as the embedded queue's, two replicas on one database (a database of its
    own: the queue is global, and other tests' scenes would be due first)."""
    from test_store import check_refinement_queue

    for k, v in seaweed.env().items():
        monkeypatch.setenv(k, v)
    with psycopg.connect(postgres.url, autocommit=True) as c:
        c.execute("CREATE DATABASE refine_queue_test")
    url = postgres.url.rsplit("/", 1)[0] + "/refine_queue_test"
    a = open_store(tmp_path / "a", database_url=url, object_store="s3://dsmloc-test/refine-queue")
    b = open_store(tmp_path / "b", database_url=url, object_store="s3://dsmloc-test/refine-queue")
    check_refinement_queue(a, b)
    a.close(), b.close()
