"""API keys: with keys configured, no key -> 401, read key on admin routes -> 403, nothing touched."""
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    s = Settings(data_dir=tmp_path_factory.mktemp("auth"), demo_scene=False, read_keys="r1,r2", admin_keys="a1")
    with TestClient(create_app(s)) as c:
        yield c


def auth(key):
    return {"Authorization": f"Bearer {key}"}


def test_open_routes_need_no_key(client):
    assert client.get("/healthz").status_code == 200
    assert client.get("/metrics").status_code == 200


def test_missing_or_wrong_key_is_401_and_touches_nothing(client):
    for headers in ({}, auth("nope"), {"Authorization": "Basic a1"}):
        r = client.post("/v1/scenes", json={"name": "x"}, headers=headers)
        assert r.status_code == 401 and "API key" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
        assert client.get("/v1/scenes", headers=headers).status_code == 401
    assert client.get("/v1/scenes", headers=auth("a1")).json() == []


def test_read_key_reads_but_cannot_write(client):
    assert client.get("/v1/scenes", headers=auth("r2")).status_code == 200
    r = client.post("/v1/scenes", json={"name": "x"}, headers=auth("r1"))
    assert r.status_code == 403 and "admin key" in r.json()["detail"]
    assert client.get("/v1/scenes", headers=auth("r1")).json() == []


def test_admin_key_does_everything(client):
    r = client.post("/v1/scenes", json={"name": "x"}, headers=auth("a1"))
    assert r.status_code == 201
    sid = r.json()["id"]
    assert client.get(f"/v1/scenes/{sid}", headers=auth("r1")).status_code == 200
    assert client.delete(f"/v1/scenes/{sid}", headers=auth("r1")).status_code == 403
    assert client.delete(f"/v1/scenes/{sid}", headers=auth("a1")).status_code == 204


def test_back_pressure_gate_sheds_load():
    from service.errors import Busy
    from service.limits import Gate

    gate = Gate(concurrency=1, queue=0)
    with gate.turn():
        assert gate.occupied == 1
        with pytest.raises(Busy):
            with gate.turn():
                pass
    assert gate.occupied == 0
    with gate.turn():   # released again
        pass


def test_a_request_waits_for_its_turn_only_so_long():
    import threading
    import time

    from service.errors import Busy
    from service.limits import Gate

    gate = Gate(concurrency=1, queue=1, wait_s=0.2)
    entered = threading.Event()

    def hold():
        with gate.turn():
            entered.set()
            time.sleep(1.0)

    t = threading.Thread(target=hold)
    t.start()
    entered.wait(5)
    t0 = time.monotonic()
    with pytest.raises(Busy):
        with gate.turn():
            pass
    assert time.monotonic() - t0 > 0.15 and t.is_alive()   # waited, then gave up while the turn was still taken
    t.join()
    assert gate.occupied == 0


def test_a_waiting_request_whose_client_left_gives_its_place_back():
    from service.errors import ClientGone
    from service.limits import Gate

    gate = Gate(concurrency=1, queue=1, wait_s=60)
    asked = []

    def gone():
        asked.append(1)
        return len(asked) >= 3          # the client hangs up while the request waits

    with gate.turn():
        with pytest.raises(ClientGone):
            with gate.turn(gone):
                raise AssertionError("computed for a client that left")
        assert gate.occupied == 1 and len(asked) == 3
    with pytest.raises(ClientGone):     # its turn comes at once, but the client has already left
        with gate.turn(lambda: True):
            raise AssertionError("computed for a client that left")
    assert gate.occupied == 0
