"""The scene store on disk: atomic frames, the persisted index checked against the database."""
import shutil
import time

import numpy as np
import pytest

from pipeline.camera import Intrinsics
from pipeline.errors import ConflictError, NotFoundError
from scene_store.index import index_ids
from scene_store.store import FrameRecord, SceneStore


def record(rng, name):
    feats = [rng.standard_normal((h, w, 64)).astype(np.float32) for h, w in ((15, 20), (30, 40), (60, 80))]
    xyz = [rng.standard_normal((h, w, 3)).astype(np.float32) for h, w in ((15, 20), (30, 40), (60, 80))]
    xyz[2][0, 0] = np.nan
    d = rng.standard_normal(4096).astype(np.float32)
    return FrameRecord(feats, xyz, d / np.linalg.norm(d), np.eye(4), Intrinsics(500, 500, 319.5, 239.5), 640, 480,
                       name)


def test_frames_round_trip_and_index_survives_restart(tmp_path):
    rng = np.random.default_rng(0)
    store = SceneStore(tmp_path)
    scene = store.create_scene("a")
    recs = [record(rng, f"f{i}") for i in range(5)]
    ids = [store.add_frame(scene.id, r) for r in recs]
    assert store.get_scene(scene.id).frames == 5
    view = store.load_views(scene.id, [ids[2]])[0]
    assert np.allclose(view.feats[1], recs[2].feats[1], atol=2e-3)          # float16 on disk
    assert np.array_equal(view.xyz[2], recs[2].xyz[2], equal_nan=True)
    hits = store.search(scene.id, recs[3].descriptor, 2)
    assert hits[0][0] == ids[3] and hits[0][1] == pytest.approx(1.0, abs=1e-5)

    again = SceneStore(tmp_path)                                            # a restarted server
    assert sorted(index_ids(again.index(scene.id)).tolist()) == ids
    assert again.search(scene.id, recs[3].descriptor, 2) == hits


def test_index_rebuilt_when_file_is_corrupt_or_stale(tmp_path):
    rng = np.random.default_rng(1)
    store = SceneStore(tmp_path)
    scene = store.create_scene("a")
    recs = [record(rng, None) for _ in range(3)]
    ids = [store.add_frame(scene.id, r) for r in recs]
    (tmp_path / "scenes" / scene.id / "index.faiss").write_bytes(b"garbage")
    fresh = SceneStore(tmp_path)
    assert fresh.search(scene.id, recs[1].descriptor, 1)[0][0] == ids[1]
    store.delete_frame(scene.id, ids[1])
    assert ids[1] not in [f for f, _ in fresh.search(scene.id, recs[1].descriptor, 3)]


def test_an_import_rewrites_the_persisted_index_a_few_times_and_a_stale_one_is_rebuilt(tmp_path, monkeypatch):
    """Frames are appended to the cached index in place; the file is rewritten only once an eighth of
    the index (at least INDEX_SAVE_MIN frames) was added since, so it may lag the database, and a
    fresh process then rebuilds from the database: every frame is found, including the unsaved ones."""
    import scene_store.store as store_module
    monkeypatch.setattr(store_module, "INDEX_SAVE_MIN", 4)
    rng = np.random.default_rng(2)
    store = SceneStore(tmp_path)
    saves = []
    real_save = store.blobs.save_index
    monkeypatch.setattr(store.blobs, "save_index", lambda sid, v, index: (saves.append(index.ntotal),
                                                                          real_save(sid, v, index)))
    scene = store.create_scene("a")
    recs = [record(rng, None) for _ in range(40)]
    ids = [store.add_frame(scene.id, r) for r in recs]
    assert saves == [1, 5, 9, 13, 17, 21, 25, 29, 33, 37], saves    # the first frame builds; then every 4
    assert store.index(scene.id).ntotal == 40
    assert store.search(scene.id, recs[39].descriptor, 1)[0][0] == ids[39]
    fresh = SceneStore(tmp_path)                                    # the file holds 37 of the 40
    assert sorted(index_ids(fresh.index(scene.id)).tolist()) == ids
    assert fresh.search(scene.id, recs[38].descriptor, 1)[0][0] == ids[38]
    store.delete_frame(scene.id, ids[0])                            # a deletion writes it at once
    assert saves[-1] == 39
    assert sorted(index_ids(SceneStore(tmp_path).index(scene.id)).tolist()) == ids[1:]


def test_sweep_removes_half_written_frames(tmp_path):
    store = SceneStore(tmp_path)
    scene = store.create_scene("a")
    frames = tmp_path / "scenes" / scene.id / "frames"
    (frames / ".deadbeef.tmp").mkdir()                   # a crash while writing files
    (frames / "0123abcd").mkdir()                         # a crash after rename, before the row
    SceneStore(tmp_path)
    assert list(frames.iterdir()) == []
    assert store.get_scene(scene.id).frames == 0


def test_errors(tmp_path):
    store = SceneStore(tmp_path)
    scene = store.create_scene("empty")
    with pytest.raises(ConflictError, match="no frames"):
        store.search(scene.id, np.zeros(4096, np.float32), 5)
    for bad in ("../etc", "A" * 300, "", "x/y"):
        with pytest.raises(NotFoundError):
            store.get_scene(bad)
    store.delete_scene(scene.id)
    with pytest.raises(NotFoundError):
        store.get_scene(scene.id)
    assert not (tmp_path / "scenes" / scene.id).exists()


def test_frame_limit_per_scene(tmp_path):
    rng = np.random.default_rng(2)
    store = SceneStore(tmp_path, max_frames_per_scene=2)
    scene = store.create_scene("small")
    store.add_frame(scene.id, record(rng, None))
    store.add_frame(scene.id, record(rng, None))
    with pytest.raises(ConflictError, match="limit of 2 frames"):
        store.add_frame(scene.id, record(rng, None))
    assert store.get_scene(scene.id).frames == 2
    assert len(list((tmp_path / "scenes" / scene.id / "frames").iterdir())) == 2   # nothing left behind


def test_a_trained_index_spec_works_on_a_small_scene(tmp_path):
    """IVF needs more frames than a young scene has: exact search until it does, never an error."""
    rng = np.random.default_rng(3)
    store = SceneStore(tmp_path, index_spec="IVF16,Flat")
    scene = store.create_scene("young")
    recs = [record(rng, None) for _ in range(3)]
    ids = [store.add_frame(scene.id, r) for r in recs]
    assert store.search(scene.id, recs[2].descriptor, 1)[0][0] == ids[2]


def test_deleting_a_frame_twice_is_not_found(tmp_path):
    rng = np.random.default_rng(4)
    store = SceneStore(tmp_path)
    scene = store.create_scene("a")
    fid = store.add_frame(scene.id, record(rng, None))
    store.delete_frame(scene.id, fid)
    with pytest.raises(NotFoundError):
        store.delete_frame(scene.id, fid)
    with pytest.raises(NotFoundError):
        store.get_frame(scene.id, 2 ** 70)


def with_keypoints(rec, rng, n=50, length=128):
    rec.kp_xyz = rng.standard_normal((n, 3)).astype(np.float32)
    rec.kp_desc = rng.integers(0, 255, (n, length)).astype(np.uint8)
    rec.kp_uv = rng.uniform(0, 640, (n, 2)).astype(np.float32)
    return rec


def check_keypoint_layers(store, reopen, rng):
    """What both backends must do: a scene keeps the keypoint layer it was created with (listed, read
    back by a restarted process); a frame's descriptors must be its scene's layer's length, else it
    is refused and nothing is stored; an unknown layer creates no scene. Returns the two scenes' ids."""
    from pipeline.errors import InputError

    learned, default = store.create_scene("learned", "aliked"), store.create_scene("default")
    assert (learned.keypoints, default.keypoints) == ("aliked", "sift")
    fid = store.add_frame(learned.id, with_keypoints(record(rng, "f"), rng, length=64))
    assert np.asarray(store.load_views(learned.id, [fid])[0].kp_desc).shape == (50, 64)
    for sid, length in ((learned.id, 128), (default.id, 64), (default.id, 100)):
        with pytest.raises(ValueError, match="keypoint descriptors of shape"):
            store.add_frame(sid, with_keypoints(record(rng, "wrong"), rng, length=length))
    before = len(store.list_scenes())
    with pytest.raises(InputError, match="must be one of sift, aliked") as e:
        store.create_scene("unknown", "orb")
    assert e.value.field == "keypoints" and len(store.list_scenes()) == before
    again = reopen()
    ours = {s.id: (s.keypoints, s.frames) for s in again.list_scenes() if s.id in (learned.id, default.id)}
    assert ours == {learned.id: ("aliked", 1), default.id: ("sift", 0)}
    assert again.keypoints_of(learned.id) == "aliked" and again.get_scene(default.id).keypoints == "sift"
    return learned.id, default.id


def test_a_scene_keeps_its_keypoint_layer_and_its_frames_must_match_it(tmp_path):
    from pipeline.errors import DamagedSceneError

    store = SceneStore(tmp_path)
    learned, default = check_keypoint_layers(store, lambda: SceneStore(tmp_path), np.random.default_rng(8))
    assert list((tmp_path / "scenes" / default / "frames").iterdir()) == []     # the refused frames left nothing
    # a stored frame whose descriptors are no layer's length is damaged, not served
    (frame,) = (tmp_path / "scenes" / learned / "frames").iterdir()
    np.save(frame / "kp_desc.npy", np.zeros((50, 100), np.uint8))
    with pytest.raises(DamagedSceneError, match="keypoints are unreadable"):
        SceneStore(tmp_path).load_views(learned, [store.list_frames(learned)[0].id])


def old_database(data_dir) -> str:
    """A data dir whose database an earlier release made: the scenes table without a keypoints column,
    holding one scene, and the refinement queue without its asks; returns the scene's id."""
    import sqlite3
    from contextlib import closing

    data_dir.mkdir(parents=True, exist_ok=True)
    with closing(sqlite3.connect(data_dir / "dsmloc.sqlite")) as db, db:
        db.execute("CREATE TABLE scenes (id TEXT PRIMARY KEY, name TEXT NOT NULL, created_at REAL NOT NULL, "
                   "version INTEGER NOT NULL DEFAULT 0)")
        db.execute("INSERT INTO scenes (id, name, created_at) VALUES ('old0scene', 'from before', 1.0)")
        db.execute("CREATE TABLE refinements (frame_id INTEGER PRIMARY KEY REFERENCES frames(id) ON DELETE CASCADE, "
                   "scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE, queued_at REAL NOT NULL, "
                   "owner TEXT, lease_until REAL)")
    return "old0scene"


def test_a_database_made_before_keypoint_layers_is_upgraded_in_place(tmp_path):
    """Its scenes table has no keypoints column and its refinement queue no asks: opening the store
    adds them, every old scene reads as SIFT (what they were registered with), a new scene may
    choose, and a query's ask reaches the queue."""
    import sqlite3
    from contextlib import closing

    old_database(tmp_path)
    store = SceneStore(tmp_path)
    assert [(s.id, s.keypoints) for s in store.list_scenes()] == [("old0scene", "sift")]
    assert store.keypoints_of("old0scene") == "sift"
    assert store.create_scene("new", "aliked").keypoints == "aliked"
    again = SceneStore(tmp_path)                      # the column is there now: nothing to add twice
    assert [s.keypoints for s in again.list_scenes()] == ["sift", "aliked"]
    with closing(sqlite3.connect(tmp_path / "dsmloc.sqlite")) as db:
        assert [r[1] for r in db.execute("PRAGMA table_info(scenes)")].count("keypoints") == 1
        assert [r[1] for r in db.execute("PRAGMA table_info(refinements)")].count("asked_until") == 1
    fid = again.add_frame("old0scene", record(np.random.default_rng(0), "f"))
    again.queue_refinement("old0scene", [fid])
    assert again.claim_refinement("a", 0, 60) == ("old0scene", [fid])
    again.ask_refinement("old0scene", [fid], 60)
    assert again.asked_refinement("a", "old0scene") == [fid]


def check_replace_keypoints(store, rng):
    """What both backends must do: new points replace the old whole, the rest of the frame untouched;
    the wrong shape or an unknown frame is refused and changes nothing."""
    from pipeline.errors import NotFoundError

    scene = store.create_scene("kp")
    rec = with_keypoints(record(rng, "f"), rng)
    fid = store.add_frame(scene.id, rec)
    new = rng.standard_normal(rec.kp_xyz.shape).astype(np.float32)
    store.replace_keypoints(scene.id, fid, new)
    view = store.load_views(scene.id, [fid])[0]
    assert np.array_equal(np.asarray(view.kp_xyz), new)
    assert np.array_equal(np.asarray(view.kp_uv), rec.kp_uv) and np.array_equal(np.asarray(view.kp_desc), rec.kp_desc)
    assert np.array_equal(view.feats[0], rec.feats[0].astype(np.float16))
    light = store.load_views(scene.id, [fid], keypoints_only=True)[0]     # what triangulation reads
    assert light.feats == [] and light.xyz == [] and np.array_equal(np.asarray(light.kp_xyz), new)
    with pytest.raises(ValueError, match="points for"):
        store.replace_keypoints(scene.id, fid, new[:10])
    with pytest.raises(NotFoundError):
        store.replace_keypoints(scene.id, fid + 99, new)
    assert np.array_equal(np.asarray(store.load_views(scene.id, [fid])[0].kp_xyz), new)
    return scene.id, fid, new


def check_reads_while_rewritten(store, rng, writes=100):
    """What both backends must do: a frame read while another thread keeps rewriting its keypoints
    comes back whole every time, all its keypoint arrays there and its points one written set. Why:
    an old uid's files were removed one by one, and a reader in between saw a frame without
    keypoints, or without their pixels: a neighbour that lent an import's triangulation nothing, so two
    imports of one room stored different points (CI). Before the fix this read 0.3 % of frames partial."""
    import threading

    sid = store.create_scene("busy").id
    rec = with_keypoints(record(rng, "f"), rng)
    rec.kp_lifted = rec.kp_xyz.copy()
    fid = store.add_frame(sid, rec)
    sets = [rng.standard_normal(rec.kp_xyz.shape).astype(np.float32) for _ in range(writes)]
    written = {rec.kp_xyz.tobytes()} | {a.tobytes() for a in sets}
    writing, problems, reads = threading.Event(), [], [0]
    writing.set()

    def read():
        n = 0
        while writing.is_set():
            try:
                views = store.load_views(sid, [fid], keypoints_only=n % 2 == 0)
            except Exception as e:      # noqa: BLE001 - whatever it is, the test reports it
                problems.append(repr(e))
                break
            for v in views:
                parts = {k: getattr(v, k) for k in ("kp_xyz", "kp_desc", "kp_uv", "kp_lifted")}
                if any(a is None for a in parts.values()):
                    problems.append(sorted(k for k, a in parts.items() if a is None))
                elif np.asarray(v.kp_xyz, np.float32).tobytes() not in written:
                    problems.append("points of no write")
                elif not np.array_equal(np.asarray(v.kp_uv), rec.kp_uv):
                    problems.append("pixels changed")
            n += 1
        reads[0] += n

    readers = [threading.Thread(target=read) for _ in range(2)]
    for t in readers:
        t.start()
    try:
        for a in sets:
            store.replace_keypoints(sid, fid, a)
            time.sleep(0.01)            # a refinement rewrites a frame once a pass, not back to back
    finally:
        writing.clear()
        for t in readers:
            t.join()
    assert problems == [] and reads[0] >= writes      # the readers ran all along, and read whole frames
    assert np.array_equal(np.asarray(store.load_views(sid, [fid])[0].kp_xyz), sets[-1])
    return sid, fid


def test_a_frame_read_while_its_keypoints_are_rewritten_is_read_whole(tmp_path):
    check_reads_while_rewritten(SceneStore(tmp_path), np.random.default_rng(11))
    assert len(list((tmp_path / "scenes").glob("*/frames/*"))) == 1     # every old uid went


def test_a_scene_whose_frames_are_being_rewritten_is_not_called_damaged(tmp_path):
    """The integrity check reads the frames' rows, then each one's files: a frame rewritten meanwhile
    (a refinement, one every 20-40 ms) has lost its old uid's files, and is checked again under its new
    one. (Read again for all the rows at once, the check found a rewritten frame on both passes while
    the kitchen was being refined, and its scene answered 409 "damaged" to every query for 10 s.) A
    frame really damaged is still found while the others are rewritten."""
    import threading

    rng = np.random.default_rng(13)
    store = SceneStore(tmp_path)
    sid = store.create_scene("refining").id
    fids = [store.add_frame(sid, with_keypoints(record(rng, f"f{i}"), rng)) for i in range(40)]
    points = rng.standard_normal((50, 3)).astype(np.float32)
    writing, said = threading.Event(), []
    writing.set()

    def check():
        while writing.is_set():
            said.append(store.damage(sid))

    checker = threading.Thread(target=check)
    checker.start()
    try:
        for n in range(200):
            store.replace_keypoints(sid, fids[n % len(fids)], points)
    finally:
        writing.clear()
        checker.join()
    assert len(said) >= 5 and set(said) == {None}
    victim = store.meta.frame(sid, fids[7])["uid"]
    (tmp_path / "scenes" / sid / "frames" / victim / "xyz.npy").write_bytes(b"")
    assert "frame" in (store.damage(sid) or "")


def test_replace_keypoints_is_whole_and_leaves_no_temporary_file(tmp_path):
    """The new points are a new uid (the frame's other files hard links to the old ones'); the old
    uid goes. A process killed in the middle leaves a hidden folder, or a whole one that no row names
    yet: the next start sweeps both, and the frame reads as it was."""
    store = SceneStore(tmp_path)
    sid, fid, new = check_replace_keypoints(store, np.random.default_rng(5))
    frames = tmp_path / "scenes" / sid / "frames"
    (only,) = list(frames.iterdir())
    assert only.name == store.meta.frame(sid, fid)["uid"] and store.damage(sid) is None
    shutil.copytree(only, frames / f".{'0' * 32}.tmp")           # killed while writing the new uid
    shutil.copytree(only, frames / ("1" * 32))                   # killed before the row named it
    shutil.copytree(only, frames / f".{'2' * 32}.0123abcd.gone")  # killed while an old uid was removed
    reopened = SceneStore(tmp_path)
    assert [p.name for p in frames.iterdir()] == [only.name]
    assert np.array_equal(np.asarray(reopened.load_views(sid, [fid])[0].kp_xyz), new)


@pytest.mark.parametrize("deleted", ["scene", "frame"])
@pytest.mark.parametrize("when", ["before the new files land", "before the row moves"])
def test_keypoints_written_while_their_frame_is_deleted_leave_nothing_behind(tmp_path, monkeypatch, deleted, when):
    """A refinement replaces a frame's points while a request deletes the frame or its whole scene (a
    DELETE takes no lock against it): the write is refused, what it left goes, and no folder outlives
    its frame or scene (a refinement racing a DELETE once left a scene's folder behind in CI)."""
    rng = np.random.default_rng(6)
    store = SceneStore(tmp_path)
    other = SceneStore(tmp_path)                       # the request that deletes, another handle
    sid = store.create_scene("kp").id
    keep = store.add_frame(sid, with_keypoints(record(rng, "keep"), rng))
    fid = store.add_frame(sid, with_keypoints(record(rng, "f"), rng))
    uid = store.meta.frame(sid, fid)["uid"]
    real = store.blobs.derive_frame

    def delete():
        if deleted == "scene":
            other.delete_scene(sid)
        else:
            other.delete_frame(sid, fid)

    def racing(*args):
        if when == "before the new files land":
            delete()
        real(*args)
        if when == "before the row moves":
            delete()

    monkeypatch.setattr(store.blobs, "derive_frame", racing)
    with pytest.raises(NotFoundError, match="deleted meanwhile"):
        store.replace_keypoints(sid, fid, rng.standard_normal((50, 3)).astype(np.float32))
    if deleted == "scene":
        assert not (tmp_path / "scenes" / sid).exists()
    else:
        frames = tmp_path / "scenes" / sid / "frames"
        assert [p.name for p in frames.iterdir()] == [store.meta.frame(sid, keep)["uid"]] != [uid]
        assert [v.frame_id for v in store.load_views(sid, [keep])] == [keep] and store.damage(sid) is None


def test_a_frame_rewritten_by_another_process_meanwhile_keeps_that_ones_points(tmp_path, monkeypatch):
    """Two writers re-triangulating one frame at once (a refinement whose lease ran out, taken over):
    the row moves once, the later move is refused with ConflictError, and its files go."""
    rng = np.random.default_rng(9)
    store, other = SceneStore(tmp_path), SceneStore(tmp_path)
    sid = store.create_scene("twice").id
    fid = store.add_frame(sid, with_keypoints(record(rng, "f"), rng))
    theirs, ours = (rng.standard_normal((50, 3)).astype(np.float32) for _ in range(2))
    real = store.blobs.derive_frame

    def racing(*args):
        real(*args)
        other.replace_keypoints(sid, fid, theirs)

    monkeypatch.setattr(store.blobs, "derive_frame", racing)
    with pytest.raises(ConflictError, match="rewritten meanwhile"):
        store.replace_keypoints(sid, fid, ours)
    assert np.array_equal(np.asarray(store.load_views(sid, [fid])[0].kp_xyz), theirs)
    frames = tmp_path / "scenes" / sid / "frames"
    assert [p.name for p in frames.iterdir()] == [store.meta.frame(sid, fid)["uid"]]


def test_a_reader_that_read_the_row_before_a_rewrite_reads_it_again(tmp_path, monkeypatch):
    """A query reads a frame's row, then its files; a rewrite between the two (the refiner, another
    worker) has deleted the uid it read. The store reads the row again, rather than calling the scene
    damaged; a frame whose files are gone while its row still names them stays damaged."""
    from pipeline.errors import DamagedSceneError

    rng = np.random.default_rng(7)
    store, other = SceneStore(tmp_path), SceneStore(tmp_path)
    sid = store.create_scene("race").id
    fid = store.add_frame(sid, with_keypoints(record(rng, "f"), rng))
    stale = store.meta.frames(sid)
    new = rng.standard_normal((50, 3)).astype(np.float32)
    other.replace_keypoints(sid, fid, new)
    real = store.meta.frames
    monkeypatch.setattr(store.meta, "frames", lambda scene_id, ids=None: stale)   # as read before the move
    assert np.array_equal(np.asarray(store.load_views(sid, [fid])[0].kp_xyz), new)
    # what triangulation reads: a neighbour's keypoints alone. Its old folder gone must not read as a
    # frame without keypoints (an import's pass on threads then placed points its one thread did not)
    assert np.array_equal(np.asarray(store.load_views(sid, [fid], keypoints_only=True)[0].kp_xyz), new)
    first = iter([stale])                                 # the damage check, its first read stale
    monkeypatch.setattr(store.meta, "frames", lambda scene_id, ids=None: next(first, None) or real(scene_id, ids))
    assert store.damage(sid) is None
    monkeypatch.setattr(store.meta, "frames", real)
    shutil.rmtree(tmp_path / "scenes" / sid / "frames" / store.meta.frame(sid, fid)["uid"])
    with pytest.raises(DamagedSceneError):
        store.load_views(sid, [fid])


def test_opened_frames_are_kept_only_while_their_files_stay_the_same(tmp_path):
    """Queries reuse opened frames (SceneStore.load_views); what another process (a second worker,
    the background refiner) changes on disk must show at the next load all the same."""
    from pipeline.errors import DamagedSceneError

    rng = np.random.default_rng(6)
    store, other = SceneStore(tmp_path), SceneStore(tmp_path)
    scene = store.create_scene("kept")
    rec = with_keypoints(record(rng, "f"), rng)
    fid = store.add_frame(scene.id, rec)
    first = store.load_views(scene.id, [fid])[0]
    assert store.load_views(scene.id, [fid])[0] is first                    # kept
    for writer in (store, other):                                          # this process, then another one
        new = rng.standard_normal(rec.kp_xyz.shape).astype(np.float32)
        writer.replace_keypoints(scene.id, fid, new)
        assert np.array_equal(np.asarray(store.load_views(scene.id, [fid])[0].kp_xyz), new)
    feats = next((tmp_path / "scenes" / scene.id / "frames").iterdir()) / "feats.npy"
    feats.write_bytes(feats.read_bytes()[:-64])                            # damaged in place, not replaced
    with pytest.raises(DamagedSceneError):
        store.load_views(scene.id, [fid])
    other.delete_frame(scene.id, fid)
    with pytest.raises(ConflictError, match="was deleted while this request ran"):   # not damage
        store.load_views(scene.id, [fid])
    other.delete_scene(scene.id)
    with pytest.raises(NotFoundError):
        store.load_views(scene.id, [fid])


def check_refinement_queue(store, other):
    """What both backends' queues must do, ``store`` and ``other`` being two processes on the same
    state (service/refiner.py relies on it): a scene is due once quiet, or at once when it is named
    (a query asked for it); two processes never hold the same frames; frames given back, or whose
    lease ran out, are claimed again; finished ones leave the queue, unless queued again while being
    refined; and so does a deleted frame. ``queued_frames`` says which frames wait and who holds each
    under a running lease (a query waits for what a process is refining), a query's ask reaches the
    process holding the frames, the first ask first, and lasts as long as asked, and a finish says how
    many frames were still the finisher's."""
    rng = np.random.default_rng(8)
    scene = store.create_scene("queue")
    ids = [store.add_frame(scene.id, record(rng, f"f{i}")) for i in range(3)]
    store.queue_refinement(scene.id, ids[:2])
    assert scene.id in other.refining_scenes()
    assert store.claim_refinement("a", quiet_s=60, lease_s=60) is None          # uploaded just now
    nothing_queued = store.create_scene("nothing queued")
    assert store.claim_refinement("a", 60, 60, scene_id=nothing_queued.id) is None
    assert store.claim_refinement("a", 60, 60, scene_id=scene.id) == (scene.id, ids[:2])  # a query asked
    store.release_refinement("a", ids[:2])
    assert store.claim_refinement("a", 0, 60) == (scene.id, ids[:2])
    assert other.claim_refinement("b", 0, 60) is None                           # a holds them
    assert other.queued_frames(scene.id, ids) == {ids[0]: "a", ids[1]: "a"}
    store.queue_refinement(scene.id, [ids[2]])                                  # one more upload
    assert other.queued_frames(scene.id, ids) == {ids[0]: "a", ids[1]: "a", ids[2]: None}
    assert store.asked_refinement("a", scene.id) == []
    other.ask_refinement(scene.id, [ids[1], ids[2]], 60)      # a query elsewhere wants them first
    other.ask_refinement(scene.id, [ids[0], ids[1]], 120)     # ... and another, later (ids[1] keeps its ask)
    assert store.asked_refinement("a", scene.id) == [ids[1], ids[0]]           # a's, the first ask first
    assert other.claim_refinement("b", 0, 60) == (scene.id, [ids[2]])           # the free one only
    assert other.asked_refinement("b", scene.id) == [ids[2]]                    # its ask kept by the claim
    store.ask_refinement(scene.id, [ids[2]], -1)              # a live ask is not shortened
    assert other.asked_refinement("b", scene.id) == [ids[2]]
    other.release_refinement("b", [ids[2]])                                     # b stops: given back
    assert store.claim_refinement("c", 0, -1) == (scene.id, [ids[2]])           # (a lease already out)
    assert store.queued_frames(scene.id, [ids[2]]) == {ids[2]: None}           # free to claim
    assert other.claim_refinement("b", 0, 60) == (scene.id, [ids[2]])           # c is taken for dead
    assert not store.renew_refinement("c", [ids[2]], 60) and store.renew_refinement("a", ids[:2], 60)
    assert store.finish_refinement("a", ids[:2]) == 2
    assert scene.id in store.refining_scenes()
    store.delete_frame(scene.id, ids[2])
    assert scene.id not in other.refining_scenes()
    store.queue_refinement(scene.id, [ids[0]])
    assert store.claim_refinement("a", 0, 60) == (scene.id, [ids[0]])
    other.queue_refinement(scene.id, [ids[0], 10 ** 9])    # a neighbour uploaded: refined again (a
    assert store.finish_refinement("a", [ids[0]]) == 0     # frame that is not there is left out)
    assert store.claim_refinement("b", 0, 60) == (scene.id, [ids[0]])
    store.delete_scene(scene.id)
    assert scene.id not in other.refining_scenes()
    later = store.create_scene("asks end")
    fid = store.add_frame(later.id, record(rng, "g"))
    store.queue_refinement(later.id, [fid])
    assert store.claim_refinement("a", 0, 60) == (later.id, [fid])
    other.ask_refinement(later.id, [fid], 1.0)
    assert store.asked_refinement("a", later.id) == [fid]
    time.sleep(1.1)
    assert store.asked_refinement("a", later.id) == []       # ended: the holder's own order again
    other.ask_refinement(later.id, [fid], 60)                # asked again: live again
    assert store.asked_refinement("a", later.id) == [fid]


def test_refinement_queue(tmp_path):
    check_refinement_queue(SceneStore(tmp_path), SceneStore(tmp_path))


def test_damage_is_checked_again_when_frames_change_and_after_a_while(tmp_path, monkeypatch):
    """Every request asks whether its scene is damaged; the answer is the check's (every frame's
    files), kept until the scene's frames change or DAMAGE_RECHECK_S has passed."""
    import scene_store.store as module

    rng = np.random.default_rng(9)
    store = SceneStore(tmp_path)
    scene = store.create_scene("d")
    fid = store.add_frame(scene.id, record(rng, "a"))
    assert store.get_scene(scene.id).damaged is None
    (feats,) = (tmp_path / "scenes" / scene.id / "frames").glob("*/feats.npy")
    feats.write_bytes(feats.read_bytes()[:-64])
    assert store.get_scene(scene.id).damaged is None                 # the answer of a moment ago
    monkeypatch.setattr(module, "DAMAGE_RECHECK_S", 0.0)
    assert f"frame {fid}" in store.get_scene(scene.id).damaged       # ... until it is checked again
    monkeypatch.setattr(module, "DAMAGE_RECHECK_S", 3600.0)
    store.delete_frame(scene.id, fid)                                # the frames changed: at once
    assert store.get_scene(scene.id).damaged is None
    fid = store.add_frame(scene.id, record(rng, "b"))
    (feats,) = (tmp_path / "scenes" / scene.id / "frames").glob("*/feats.npy")
    feats.write_bytes(b"")
    store.add_frame(scene.id, record(rng, "c"))
    assert f"frame {fid}" in store.get_scene(scene.id).damaged
