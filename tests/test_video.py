"""Temporal fusion and sequence state (DSM video mode)."""
import time

import numpy as np
import pytest

from pipeline.camera import Intrinsics
from pipeline.correlation import Temporal, temporal_fusion
from pipeline.errors import InputError
from pipeline.sequences import SequenceState, Sequences

K = Intrinsics(8.0, 8.0, 1.5, 1.5)   # a 4x4-cell camera at level 0 (stride 32 -> 128x128 image)


def _state(scene="s", conf=0.5, ratio=0.5, ts=None):
    feats = [np.zeros((2, 2, 4), np.float16)]
    return SequenceState(scene, feats, np.eye(4), K, conf, ratio, ts, time.monotonic())


def test_fusion_blends_scene_and_temporal_correlation_with_alpha():
    """Two candidates: the scene prefers A, but the previous frame saw the query's feature where B
    projects. With alpha = min(0.2 + 0.4, 1) = 0.6 the fused ranking must flip to B."""
    c = 4
    q = np.zeros(c, np.float32)
    q[0] = 1.0                                         # the query cell's feature: e0
    scene = np.zeros((2, c), np.float32)               # scene features of A and B: q.A = 0.9, q.B = 0.7
    scene[0, :2] = [0.9, np.sqrt(1 - 0.81)]
    scene[1, :3:2] = [0.7, np.sqrt(1 - 0.49)]
    prev = np.zeros((4, 4, c), np.float32)
    prev[..., 1] = 1.0                                 # the previous frame: e1 everywhere ...
    k32 = Intrinsics(K.fx * 32, K.fy * 32, (K.cx + 0.5) * 32 - 0.5, (K.cy + 0.5) * 32 - 0.5)
    # B = (0, 0, 1) projects to the principal point -> cell (1.5, 1.5) rounds to (2, 2)
    prev[2, 2] = [1, 0, 0, 0]                          # ... except where B projects: e0
    pts = np.array([[0.5, 0.5, 1.0], [0.0, 0.0, 1.0]])   # A projects to cell (5.5 -> 6): outside
    t = Temporal([prev], np.eye(4), k32, alpha=min(0.2 + 0.4, 1.0))
    corr = temporal_fusion(scene, pts, t, 0) @ q
    assert corr[0] == pytest.approx(0.9)                           # A: outside the previous frame, kept
    assert corr[1] == pytest.approx(0.6 * 0.7 + 0.4 * 1.0)         # B: 0.82, still below A

    pts[0] = [0.15, 0.0, 1.0]                                      # A now projects to cell (row 2, col 3)
    corr = temporal_fusion(scene, pts, t, 0) @ q                   # where the previous frame saw e1
    assert corr[0] == pytest.approx(0.6 * 0.9)                     # A: 0.54, temporal evidence 0
    assert corr[1] > corr[0]                                       # the ranking flips to B
    no_depth = np.array([[np.nan] * 3, [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(temporal_fusion(scene, no_depth, t, 0)[0], scene[0])   # no point: kept


def test_alpha_from_previous_confidence():
    assert _state(conf=0.2).temporal().alpha == pytest.approx(0.6)
    assert _state(conf=0.9).temporal().alpha == 1.0


def test_sequence_bound_to_its_scene():
    seqs = Sequences()
    assert seqs.previous("walk", "scene-a", None) is None
    seqs.update("walk", _state("scene-a"))
    assert seqs.previous("walk", "scene-a", None) is not None
    with pytest.raises(InputError, match="belongs to scene"):
        seqs.previous("walk", "scene-b", None)
    seqs.update("walk", None)                                      # a failure resets the state ...
    with pytest.raises(InputError):                                # ... but not the binding
        seqs.previous("walk", "scene-b", None)


def test_limits_gap_and_failure_reset():
    seqs = Sequences(max_per_scene=2, max_gap_s=1.0)
    for i in range(3):
        seqs.previous(f"s{i}", "a", None)
        seqs.update(f"s{i}", _state("a"))
    assert len(seqs) == 2 and seqs.previous("s0", "a", None) is None   # least recently used evicted
    seqs.update("g", _state("a", ts=10.0))
    assert seqs.previous("g", "a", 10.5) is not None
    assert seqs.previous("g", "a", 12.0) is None                        # a long gap resets
    seqs.update("w", _state("a", ratio=0.001))                          # localized badly: not kept
    assert seqs.previous("w", "a", None) is None


def test_idle_sequences_expire(monkeypatch):
    import pipeline.sequences as mod

    now = [100.0]
    monkeypatch.setattr(mod.time, "monotonic", lambda: now[0])
    seqs = Sequences(idle_s=5.0)
    seqs.previous("x", "a", None)
    st = _state("a")
    st.seen = now[0]
    seqs.update("x", st)
    now[0] += 6.0
    assert seqs.previous("x", "a", None) is None and len(seqs) == 0


def test_concurrent_sequences_do_not_mix():
    seqs = Sequences()
    a, b = _state("a"), _state("a")
    a.pose = np.diag([1.0, 1.0, 1.0, 1.0])
    b.pose = np.eye(4)
    b.pose[0, 3] = 5.0
    seqs.update("one", a)
    seqs.update("two", b)
    assert seqs.previous("one", "a", None).pose[0, 3] == 0.0
    assert seqs.previous("two", "a", None).pose[0, 3] == 5.0


def test_websocket_stream_fuses_frames_and_survives_bad_ones(tmp_path):
    """One connection = one sequence: the second good frame is fused with the first; a bad frame is
    answered with a 4xx-style error and the stream goes on."""
    import json

    import cv2
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.demo import demo_query
    from service.settings import Settings

    with TestClient(create_app(Settings(data_dir=tmp_path, demo_scene=True))) as c:
        sid = c.get("/v1/scenes").json()[0]["id"]
        with c.websocket_connect(f"/v1/scenes/{sid}/stream") as ws:
            answers = []
            for i in (15, 17):
                rgb, k, _ = demo_query(i)
                ws.send_text(json.dumps({"intrinsics": k.as_dict(), "method": "top1", "timestamp": 0.1 * i}))
                ws.send_bytes(cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes())
                answers.append(json.loads(ws.receive_text()))
            ws.send_text(json.dumps({"intrinsics": {"fx": -1, "fy": 1, "cx": 0, "cy": 0}}))
            ws.send_bytes(b"not an image")
            bad = json.loads(ws.receive_text())
        assert [a["temporal"] for a in answers] == ["none", "fused"] and all(a["localized"] for a in answers)
        assert bad["status"] == 422 and bad["field"] == "intrinsics"
        r = c.post(f"/v1/scenes/{sid}/localize", data={"intrinsics": json.dumps(k.as_dict()), "method": "sparse",
                                                        "sequence_id": "s1"},
                   files={"image": ("q.png", cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes(), "image/png")})
        assert r.status_code == 409 and "temporal" in r.json()["detail"]
