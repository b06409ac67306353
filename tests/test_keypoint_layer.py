"""A scene's keypoint layer (``pipeline.sparse.KEYPOINT_KINDS``), over the real HTTP service and the real
store on disk: chosen when the scene is created and shown with it, refused when it is no layer, read as
SIFT from a database made before there was a choice, and used for the scene's frames and its queries.
The store's own contract, on both backends, is ``test_store.check_keypoint_layers``."""
import importlib.util

import cv2
import numpy as np
import pytest

from conftest import Api, make_client, png_bytes
from pipeline import sparse
from pipeline.camera import pose_errors
from service.demo import demo_query
from test_store import old_database

MAP = range(8, 28, 2)       # demo frames registered (as test_generated_scene's room), around query 17
QUERY = 17


def test_a_scene_is_created_with_its_layer_and_shows_it(tmp_path):
    client, _ = make_client(tmp_path / "store")
    with client:
        r = client.post("/v1/scenes", json={"name": "learned", "keypoints": "aliked"})
        assert r.status_code == 201, r.text
        learned = r.json()
        assert learned["keypoints"] == "aliked"
        default = client.post("/v1/scenes", json={"name": "plain"}).json()
        assert default["keypoints"] == "sift"
        assert client.get(f"/v1/scenes/{learned['id']}").json()["keypoints"] == "aliked"
    client, _ = make_client(tmp_path / "store")          # a restarted server reads it back
    with client:
        listed = {s["id"]: s["keypoints"] for s in client.get("/v1/scenes").json()}
    assert listed == {learned["id"]: "aliked", default["id"]: "sift"}


def test_the_api_names_the_layers_the_pipeline_has():
    """service.schemas spells the layers out (the client imports no pipeline); they must be these."""
    from typing import get_args

    from service.schemas import KeypointLayer

    assert set(get_args(KeypointLayer)) == set(sparse.KEYPOINT_KINDS)


def test_the_server_default_applies_where_a_scene_is_created_without_a_layer(tmp_path):
    """DSMLOC_DEFAULT_KEYPOINTS: an operator makes every new scene aliked; a client that names a layer
    still gets it. A value that is no layer stops the server from starting, rather than later."""
    from pydantic import ValidationError

    from service.settings import Settings

    client, _ = make_client(tmp_path / "store", default_keypoints="aliked")
    with client:
        assert client.post("/v1/scenes", json={"name": "plain"}).json()["keypoints"] == "aliked"
        assert client.post("/v1/scenes", json={"name": "fast", "keypoints": "sift"}).json()["keypoints"] == "sift"
    with pytest.raises(ValidationError, match="default_keypoints"):
        Settings(data_dir=tmp_path / "other", default_keypoints="orb")


@pytest.mark.parametrize("body, field", [
    ({"name": "x", "keypoints": "orb"}, "keypoints"),
    ({"name": "x", "keypoints": "SIFT"}, "keypoints"),
    ({"name": "x", "keypoints": 64}, "keypoints"),
    ({"name": "x", "keypoints": None}, "keypoints"),
    ({"name": "x", "keypoint": "aliked"}, "keypoint"),     # misspelt: not silently a SIFT scene
])
def test_a_bad_layer_is_a_422_naming_the_field_and_creates_nothing(fresh, body, field):
    r = fresh.c.post("/v1/scenes", json=body)
    assert r.status_code == 422, r.text
    assert any(field in map(str, e["loc"]) for e in r.json()["detail"]), r.text
    assert fresh.c.get("/v1/scenes").json() == []
    assert list((fresh.data_dir / "scenes").iterdir()) == []


def test_a_database_from_before_the_layers_serves_its_scenes_as_sift(tmp_path):
    sid = old_database(tmp_path / "store")
    client, _ = make_client(tmp_path / "store")
    with client:
        r = client.get(f"/v1/scenes/{sid}")
        assert r.status_code == 200, r.text
        assert r.json()["keypoints"] == "sift"
        assert client.post("/v1/scenes", json={"name": "new", "keypoints": "aliked"}).status_code == 201


def _register_demo(a: Api, room, keypoints: str) -> str:
    """A scene of the demo room's frames ``MAP`` with the given layer, uploaded one by one and refined."""
    r = a.c.post("/v1/scenes", json={"name": f"room-{keypoints}", "keypoints": keypoints})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    k = dict(zip(("fx", "fy", "cx", "cy"), room.intrinsics))
    for i in MAP:
        f = room.frames[i]
        mm = np.round(f.depth_m * 1000).astype(np.uint16)
        r = a.post_frame(sid, png_bytes(f.rgb), cv2.imencode(".png", mm)[1].tobytes(), f.pose, k, name=f"f{i}")
        assert r.status_code == 201, r.text
    return a.settle(sid)


def _localized_cm(a: Api, sid: str | None, method: str) -> tuple[float, dict]:
    """The demo query localized over HTTP: its translation error in cm, and the answer."""
    rgb, k, truth = demo_query(QUERY)
    r = a.localize(sid, png_bytes(rgb), k.as_dict(), method=method)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["localized"], body
    return 100 * pose_errors(np.array(body["pose"]["camera_to_world"]), truth)[0], body


@pytest.fixture
def layers_asked(monkeypatch):
    """The layer of every keypoint extraction, in order (``sparse.extract`` recorded, not replaced)."""
    real, kinds = sparse.extract, []

    def extract(rgb, k, kind=sparse.DEFAULT_KEYPOINTS):
        kinds.append(kind)
        return real(rgb, k, kind)

    monkeypatch.setattr(sparse, "extract", extract)
    return kinds


@pytest.mark.skipif(importlib.util.find_spec("pipeline.aliked") is None,
                    reason="pipeline/aliked.py (the ALIKED-t16 extractor) is not in this tree yet")
def test_an_aliked_scene_registers_and_localizes_with_aliked_keypoints(fresh, demo_room, layers_asked, monkeypatch):
    """The learned layer end to end: frames uploaded to an "aliked" scene store ALIKED's 64-long
    descriptors, and the demo query is localized from them within a few cm, by the keypoints alone and
    by dsm. A query without a scene starts with the default layer and extracts again once retrieval
    has chosen this one (SIFT's descriptors would match none of its frames')."""
    sid = _register_demo(fresh, demo_room, "aliked")
    assert layers_asked == ["aliked"] * len(MAP)
    store = fresh.app.state.runtime.store
    views = store.load_views(sid, [f.id for f in store.list_frames(sid)], keypoints_only=True)
    assert {np.asarray(v.kp_desc).shape[1] for v in views} == {sparse.KEYPOINT_KINDS["aliked"]}
    gates = []                      # the last disc's distance gate is RootSIFT's: never applied here
    real_match = sparse.ProjectionMatcher.match

    def match(self, pose, radius_px, ratio=0.9, distance_gate=0.0):
        gates.append(distance_gate)
        return real_match(self, pose, radius_px, ratio, distance_gate)

    monkeypatch.setattr(sparse.ProjectionMatcher, "match", match)
    for method in ("sparse", "dsm"):
        layers_asked.clear()
        error_cm, _ = _localized_cm(fresh, sid, method)
        assert layers_asked == ["aliked"] and error_cm < 2, (method, error_cm)
    assert gates and set(gates) == {0.0}
    layers_asked.clear()
    error_cm, body = _localized_cm(fresh, None, "sparse")
    assert body["scene_id"] == sid and error_cm < 2, error_cm
    assert layers_asked == ["sift", "aliked"]
