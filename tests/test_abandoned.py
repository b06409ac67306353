"""A localize request whose client hangs up while it waits for its turn is never computed, over real
HTTP: uvicorn in this process (so that the test can take the only computing place itself) and a raw
socket that sends a whole request, then closes."""
import socket
import threading
import time

import httpx
import pytest
import uvicorn

from service.app import create_app
from service.settings import Settings
from tests.conftest import free_port, metric_sample

ICL_K = '{"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}'


def _until(condition, what: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"not reached in {timeout_s} s: {what}"
        time.sleep(0.02)


@pytest.fixture
def live(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", demo_scene=False, onnx_threads=1, localize_concurrency=1,
                        localize_queue=2, localize_wait_s=60)
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=free_port(), log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    _until(lambda: server.started, "server started", 120)
    yield app, f"http://127.0.0.1:{server.config.port}", server.config.port
    server.should_exit = True
    thread.join(30)


def _raw_localize(photo: bytes) -> bytes:
    """One complete ``POST /localize`` as bytes (an ICL photo; no scene registered, which does not
    matter: the request is abandoned before it would look)."""
    req = httpx.Request("POST", "http://127.0.0.1/localize",
                        files={"image": ("q.jpg", photo, "image/jpeg")}, data={"intrinsics": ICL_K})
    body = req.read()
    head = "".join(f"{k}: {v}\r\n" for k, v in req.headers.items() if k.lower() != "host")
    return f"POST /localize HTTP/1.1\r\nhost: 127.0.0.1\r\n{head}\r\n".encode() + body


def test_a_client_that_hangs_up_while_queued_is_not_computed(live, shared_data):
    app, url, port = live
    photo = (shared_data / "icl_livingroom1" / "frame-000005.color.jpg").read_bytes()
    gate = app.state.runtime.gate
    # the test holds the only computing place, so the request cannot have been computed: it either
    # still waits (occupied 2) or has given its place up (occupied 1)
    with gate.turn():
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(_raw_localize(photo))
        _until(lambda: gate.occupied == 2, "the request waits for its turn")
        sock.close()                           # the client gives up
        _until(lambda: gate.occupied == 1, "the abandoned request gave its place back")
    metrics = httpx.get(url + "/metrics").text
    assert metric_sample(metrics, 'dsmloc_http_requests_total{method="POST",route="/localize",status="499"}') == 1
    # a client that stays gets its answer once the place is free (no scene here: a clean 4xx)
    r = httpx.post(url + "/localize", files={"image": ("q.jpg", photo, "image/jpeg")}, data={"intrinsics": ICL_K},
                   timeout=60)
    assert 400 <= r.status_code < 500, r.text
    assert gate.occupied == 0
