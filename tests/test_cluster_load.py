"""Throughput through HAProxy with 8 clients: 2 replicas pinned to one core each against 1 replica
pinned to one core, in the same run (one onnxruntime thread per replica), plus the cost of a cold
frame fetch from the object store. Prints the figures docs/scaling.md quotes; slow."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from cluster_servers import Haproxy, postgres, seaweed  # noqa: F401 (fixtures)
from conftest import REPO, Api, free_port
from test_cluster import MAP, QUERIES, cluster_env, frame_files, k_of, register, room, store_for  # noqa: F401

CLIENTS, PER_CLIENT = 8, 6
ROUNDS = 2


def pinned_replica(cpu: int, data_dir, log):
    port = free_port()
    env = {**os.environ, "DSMLOC_ONNX_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(["taskset", "-c", str(cpu), sys.executable, "-m", "service.cli", "serve", "--host",
                             "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir), "--no-demo"],
                            cwd=REPO, env=env, stdout=open(log, "ab"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, open(log).read()[-3000:]
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return proc, f"127.0.0.1:{port}"
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise AssertionError(f"replica on cpu {cpu} not ready:\n{open(log).read()[-3000:]}")


def run_load(url: str, sid: str, room) -> tuple[float, list[int]]:
    img = {q: frame_files(room, q)[0] for q in QUERIES}

    def client(c: int):
        codes = []
        with httpx.Client(base_url=url, timeout=300) as h:
            for i in range(PER_CLIENT):
                q = QUERIES[(c + i) % len(QUERIES)]
                r = h.post(f"/v1/scenes/{sid}/localize", data={"intrinsics": json.dumps(k_of(room)), "method": "top1"},
                           files={"image": ("q.png", img[q], "image/png")})
                codes.append(r.status_code)
        return codes

    t0 = time.perf_counter()
    with ThreadPoolExecutor(CLIENTS) as pool:
        codes = [c for cs in pool.map(client, range(CLIENTS)) for c in cs]
    return CLIENTS * PER_CLIENT / (time.perf_counter() - t0), codes


@pytest.mark.slow
def test_two_pinned_replicas_against_one_through_haproxy(cluster_env, server_factory, tmp_path, room):
    if (os.cpu_count() or 1) < 2:
        pytest.fail("this benchmark needs 2 cores (one per replica)")
    writer = server_factory(tmp_path / "writer")
    with httpx.Client(base_url=writer.url, timeout=120) as c:
        sid = register(Api(c), room, MAP)
    writer.stop()
    procs, backends, lbs = [], [], {}
    try:
        for cpu in range(2):     # replica 0 serves alone, and beside replica 1
            p, addr = pinned_replica(cpu, tmp_path / f"r{cpu}", tmp_path / f"r{cpu}.log")
            procs.append(p)
            backends.append(addr)
        for addr in backends:   # warm each replica's cache and index (one request each, direct)
            with httpx.Client(base_url=f"http://{addr}", timeout=120) as h:
                assert Api(h).frames(sid) == len(MAP)
                img = frame_files(room, QUERIES[0])[0]
                r = h.post(f"/v1/scenes/{sid}/localize", data={"intrinsics": json.dumps(k_of(room))},
                           files={"image": ("q.png", img, "image/png")})
                assert r.status_code == 200, r.text
        for n in (1, 2):
            (tmp_path / f"lb{n}").mkdir()
            lbs[n] = Haproxy(backends[:n], tmp_path / f"lb{n}")
        # the two set-ups alternate, so that a change in the shared host's load falls on both (one
        # set-up after the other, a CI run measured the single replica at twice its usual rate)
        results = {1: [], 2: []}
        for _ in range(ROUNDS):
            for n in (1, 2):
                rate, codes = run_load(lbs[n].url, sid, room)
                assert set(codes) == {200}, codes
                results[n].append(rate)
        # the cost of a cold frame fetch: object store -> local cache, against a cached read
        store = store_for(tmp_path, cluster_env, "probe")
        ids = [f.id for f in store.list_frames(sid)]
        t0 = time.perf_counter()
        store.load_views(sid, ids)
        cold_ms = 1e3 * (time.perf_counter() - t0) / len(ids)
        t0 = time.perf_counter()
        store.load_views(sid, ids)
        warm_ms = 1e3 * (time.perf_counter() - t0) / len(ids)
        store.close()
    finally:
        for lb in lbs.values():
            lb.close()
        for p in procs:
            p.terminate()
            p.wait(30)
    one, two = float(np.mean(results[1])), float(np.mean(results[2]))
    speedup = two / one
    print(f"\ncluster load, {CLIENTS} clients x {PER_CLIENT} localize (top1) through HAProxy, {ROUNDS} rounds "
          f"alternating: 1 replica on 1 core {one:.2f} req/s, 2 replicas on 1 core each {two:.2f} req/s, "
          f"speedup {speedup:.2f}x; cold frame fetch {cold_ms:.1f} ms/frame, cached {warm_ms:.2f} ms/frame")
    assert speedup > 1.3, results       # 1.8x+ on an idle 2-core host; shared CI cores make it noisier
