"""Load test: concurrent localize clients against a running server, for a fixed number of requests.

    python -m evaluation.load URL SCENE_ID IMAGE --intrinsics fx,fy,cx,cy [--clients 4] [--requests 40]

Loopback or your own test hosts only. Prints throughput, latency p50/p99 and the status counts; exits
non-zero if any 5xx other than a deliberate 503 (back-pressure) came back.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import Counter

import httpx
import numpy as np


def run_load(url: str, scene_id: str, image: bytes, intrinsics: dict, clients: int, requests: int,
             method: str = "dsm", timeout_s: float = 120) -> dict:
    lat, codes, lock = [], Counter(), threading.Lock()
    todo = iter(range(requests))

    def client():
        with httpx.Client(base_url=url, timeout=timeout_s) as c:
            while True:
                with lock:
                    if next(todo, None) is None:
                        return
                t0 = time.perf_counter()
                r = c.post(f"/v1/scenes/{scene_id}/localize", files={"image": ("q.png", image, "image/png")},
                           data={"intrinsics": json.dumps(intrinsics), "method": method})
                with lock:
                    lat.append(time.perf_counter() - t0)
                    codes[r.status_code] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    ok = np.array(lat) * 1e3
    return {"clients": clients, "requests": requests, "wall_s": round(wall, 2),
            "throughput_per_s": round(requests / wall, 2), "p50_ms": round(float(np.percentile(ok, 50)), 1),
            "p99_ms": round(float(np.percentile(ok, 99)), 1), "status": dict(codes),
            "unexpected_5xx": sum(n for code, n in codes.items() if code >= 500 and code != 503)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("url")
    ap.add_argument("scene_id")
    ap.add_argument("image")
    ap.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--method", default="dsm")
    args = ap.parse_args(argv)
    fx, fy, cx, cy = map(float, args.intrinsics.split(","))
    with open(args.image, "rb") as f:
        image = f.read()
    out = run_load(args.url, args.scene_id, image, {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, args.clients,
                   args.requests, args.method)
    print(json.dumps(out))
    return 1 if out["unexpected_5xx"] else 0


if __name__ == "__main__":
    sys.exit(main())
