"""Bounded load on loopback: concurrent clients, small queue -> only 200s and deliberate 503s."""
import cv2
import pytest

from evaluation.load import run_load


@pytest.mark.slow
def test_concurrent_clients_get_answers_or_back_pressure(tmp_path, server_factory, shared_data):
    from conftest import Api, IclData

    icl = IclData(shared_data / "icl_livingroom1")
    server = server_factory(tmp_path / "data", "--workers", "1")
    import httpx

    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = Api(c).icl_scene("load", icl, range(0, 48, 8))
    image = cv2.imencode(".png", cv2.imread(str(icl.dir / "frame-000020.color.jpg")))[1].tobytes()
    out = run_load(server.url, sid, image, icl.K, clients=6, requests=24, method="top1")
    assert out["unexpected_5xx"] == 0, out
    assert out["status"].get(200, 0) >= 6, out          # the server kept answering under load
    assert set(out["status"]) <= {200, 503}, out


@pytest.mark.slow
def test_sigterm_finishes_in_flight_requests(tmp_path, server_factory, shared_data):
    import signal
    import threading
    import time

    import httpx

    from conftest import Api, IclData

    icl = IclData(shared_data / "icl_livingroom1")
    server = server_factory(tmp_path / "data")
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = Api(c).icl_scene("drain", icl, range(0, 48, 8))
    answers = []

    def slow_request():
        with httpx.Client(base_url=server.url, timeout=120) as c:
            answers.append(Api(c).localize(sid, icl.image(20), icl.K, "sparse"))

    t = threading.Thread(target=slow_request)
    t.start()
    time.sleep(0.15)                      # the request is being computed
    server.proc.send_signal(signal.SIGTERM)
    t.join(timeout=120)
    assert answers and answers[0].status_code == 200 and answers[0].json()["localized"]
    # uvicorn drains, then re-raises the signal it caught: a clean exit reads as -SIGTERM
    assert server.proc.wait(timeout=60) in (0, -signal.SIGTERM)
    assert "Finished server process" in server.log.read_text()
