"""The cluster store against real servers started here: PostgreSQL 15 and SeaweedFS's S3 gateway
(tests/cluster_servers.py), dsmloc replicas as real uvicorn processes with different local data dirs.
Scenes are small generated rooms (scenegen), so nothing here needs ../shared/data."""
from __future__ import annotations

import io
import json
import os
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


def register(api: Api, room, frames, name="room") -> str:
    sid = api.create_scene(name)
    for i in frames:
        img, depth = frame_files(room, i)
        r = api.post_frame(sid, img, depth, room.frames[i].pose, k_of(room), name=f"frame-{i:06d}")
        assert r.status_code == 201, r.text
    return sid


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
        sw.stop()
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
