"""evaluation.scale's grown scene: moved copies of real frame records in a real store on disk."""
import numpy as np

from evaluation.scale import COPY_OFFSET_M, _records, grow, moved_copy
from pipeline.camera import Intrinsics
from scene_store.store import FrameRecord, SceneStore


def _record(rng, name):
    feats = [rng.normal(size=(h, w, 64)).astype(np.float32) for h, w in ((15, 20), (30, 40), (60, 80))]
    xyz = [rng.normal(size=(h, w, 3)).astype(np.float32) for h, w in ((15, 20), (30, 40), (60, 80))]
    d = rng.normal(size=4096).astype(np.float32)
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3)
    return FrameRecord(feats, xyz, d / np.linalg.norm(d), pose, Intrinsics(500, 500, 320, 240), 640, 480, name,
                       rng.normal(size=(10, 3)).astype(np.float32), rng.integers(0, 255, (10, 128)).astype(np.uint8))


def test_grown_scene_is_moved_copies_with_one_consistent_index(tmp_path):
    rng = np.random.default_rng(0)
    src = SceneStore(tmp_path / "src")
    scene = src.create_scene("source")
    for i in range(3):
        src.add_frame(scene.id, _record(rng, f"f{i}"))
    base = _records(src, scene.id)
    work = SceneStore(tmp_path / "work")
    grown = work.create_scene("grown")
    assert grow(work, grown.id, base, 7, log=lambda _m: None) == 7
    views = work.load_views(grown.id, [f.id for f in work.list_frames(grown.id)])
    for i, v in enumerate(views):                      # copy i // 3 of frame i % 3
        copy, b = divmod(i, 3)
        assert np.allclose(v.pose[:3, 3], base[b].pose[:3, 3] + [copy * COPY_OFFSET_M, 0, 0])
        assert np.allclose(v.xyz[2], base[b].xyz[2] + np.float32([copy * COPY_OFFSET_M, 0, 0]), atol=1e-4)
        assert np.array_equal(v.feats[1], base[b].feats[1])
        assert np.allclose(v.kp_xyz, np.asarray(base[b].kp_xyz) + [copy * COPY_OFFSET_M, 0, 0], atol=1e-4)
    # the index was rebuilt once, holds every frame, and the original frame still wins its own descriptor
    ids = [f.id for f in work.list_frames(grown.id)]
    assert work.index(grown.id).ntotal == 7
    hits = work.search(grown.id, base[1].descriptor, 3)
    assert hits[0][0] == ids[1] and hits[0][1] > 0.999 and hits[1][1] < 0.95
    assert SceneStore(tmp_path / "work").index(grown.id).ntotal == 7      # persisted, consistent on reload
    assert moved_copy(base[0], 0) is base[0]
