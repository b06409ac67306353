"""The store across a restart, on the generated demo room (so a clone without ../shared/data tests it too):
the same scenes, frames and poses come back, and the same photo gets the same answer."""
import cv2
import numpy as np

from conftest import Api, demo_map, make_client, png_bytes
from service.demo import demo_query


def test_restart_keeps_scenes_frames_and_answers(tmp_path, demo_room):
    room = demo_map(demo_room, range(8, 28, 2))
    k = dict(zip(("fx", "fy", "cx", "cy"), room.intrinsics))
    rgb, qk, _ = demo_query(17)
    client, _ = make_client(tmp_path / "store")
    with client:
        a = Api(client)
        sid = a.create_scene("room")
        for i, f in enumerate(room.frames):
            mm = np.round(f.depth_m * 1000).astype(np.uint16)
            assert a.post_frame(sid, png_bytes(f.rgb), cv2.imencode(".png", mm)[1].tobytes(), f.pose, k,
                                name=f"f{i}").status_code == 201
        a.settle(sid)
        before = (client.get("/v1/scenes").json(), client.get(f"/v1/scenes/{sid}/frames").json())
        first = a.localize(sid, png_bytes(rgb), qk.as_dict(), method="dsm").json()
    assert first["localized"], first
    client, _ = make_client(tmp_path / "store")
    with client:
        a = Api(client)
        assert (client.get("/v1/scenes").json(), client.get(f"/v1/scenes/{sid}/frames").json()) == before
        again = a.localize(sid, png_bytes(rgb), qk.as_dict(), method="dsm").json()
    assert again["pose"] == first["pose"] and again["retrieved_frames"] == first["retrieved_frames"]
