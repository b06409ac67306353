"""The floors command's two measurements on a generated room (no timing asserts: the figures are the
machine's; what is checked is what they are made of)."""
import numpy as np

from evaluation.floors import extractor_cpu, retriangulation_ab
from pipeline.camera import Intrinsics
from pipeline.frames import RGBDFrame
from pipeline.models import load_models
from pipeline.register import register_frames
from scene_store.store import SceneStore


def test_extractors_and_the_threaded_last_step_of_an_import(tmp_path, demo_room):
    models = load_models(threads=1)
    k = Intrinsics(*demo_room.intrinsics)
    ext = extractor_cpu([f.rgb for f in demo_room.frames[:2]], k, models.backbone)
    assert set(ext) == {"sift", "aliked", "backbone"}
    assert all(row["cpu_ms"] > 0 and row["wall_ms"] > 0 for row in ext.values())
    store = SceneStore(tmp_path / "store")
    sid = store.create_scene("walk").id
    makers = [lambda f=f: RGBDFrame(f.rgb, f.depth_m, f.pose, k) for f in demo_room.frames[0:20:2]]
    ids = [fid for fid, _ in register_frames(store, models.backbone, sid, makers)]
    before = [v.kp_xyz.copy() for v in store.load_views(sid, ids, keypoints_only=True)]
    ab = retriangulation_ab(tmp_path / "store", 10, workers=3)
    assert len(ab[1]) == len(ab[3]) == 2 and ab["identical"] and ab["points"] > 0
    # the copies were triangulated, the store measured from was not touched
    after = SceneStore(tmp_path / "store").load_views(sid, ids, keypoints_only=True)
    assert all(np.array_equal(a, b.kp_xyz) for a, b in zip(before, after))
