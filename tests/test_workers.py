"""Two worker processes on one data dir: one request registers while another localizes."""
import json
import threading

import httpx
import numpy as np
import pytest

from conftest import Api, IclData, metric_sample


@pytest.mark.slow
def test_two_workers_register_and_localize_at_once(tmp_path, server_factory, shared_data):
    icl = IclData(shared_data / "icl_livingroom1")
    server = server_factory(tmp_path / "data", "--workers", "2")
    with httpx.Client(base_url=server.url, timeout=120) as c:
        api = Api(c)
        sid = api.icl_scene("shared", icl, range(0, 60, 12))
        statuses = {"register": [], "localize": []}

        def register():
            with httpx.Client(base_url=server.url, timeout=120) as c2:
                for i in range(66, 150, 12):
                    statuses["register"].append(Api(c2).post_frame(
                        sid, icl.image(i), icl.depth(i), icl.pose(i), icl.K).status_code)

        def localize():
            with httpx.Client(base_url=server.url, timeout=120) as c3:
                for i in (6, 30, 42, 18, 54, 6, 30):
                    r = Api(c3).localize(sid, icl.image(i), icl.K, "top1")
                    statuses["localize"].append((r.status_code, r.json().get("localized"), i, r.json()))

        threads = [threading.Thread(target=register), threading.Thread(target=localize)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=600)
        assert statuses["register"] == [201] * 7
        assert all(code == 200 and ok for code, ok, _, _ in statuses["localize"]), statuses["localize"]
        for _, _, i, answer in statuses["localize"]:
            est = np.array(answer["pose"]["camera_to_world"])
            assert np.linalg.norm(est[:3, 3] - icl.pose(i)[:3, 3]) < 0.05
        # every worker sees every frame: each process reloads the index when the scene's version moved
        counts = {c.get(f"/v1/scenes/{sid}").json()["frames"] for _ in range(6)}
        assert counts == {12}
        r = api.localize(sid, icl.image(138), icl.K, "top1")   # a frame near one registered meanwhile
        assert r.status_code == 200 and r.json()["localized"], json.dumps(r.json())[:300]
        # /metrics, whichever worker answers, counts the requests of both
        seen = {metric_sample(c.get("/metrics").text, 'dsmloc_localize_total{method="top1",outcome="localized"}')
                for _ in range(6)}
        assert seen == {8.0}, seen

