"""``dsmloc`` command line: serve, benchmark, and a demo query photo."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path


def serve(args) -> None:
    import uvicorn

    from .app import create_app
    from .observability import configure_logging
    from .settings import Settings

    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "data_dir": args.data_dir,
                                   "workers": args.workers}.items() if v is not None}
    if args.no_demo:
        overrides["demo_scene"] = False
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    if settings.workers > 1:
        # worker processes build their own app from the environment: hand the overrides down that way
        for key, value in overrides.items():
            os.environ[f"DSMLOC_{key.upper()}"] = str(value).lower() if isinstance(value, bool) else str(value)
        # the workers (fresh interpreters) write their metrics here, so that any one of them can
        # answer /metrics for all; a fresh folder per start, or counts would carry over between runs
        metrics_dir = tempfile.mkdtemp(prefix="dsmloc-metrics-")
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = metrics_dir
        try:
            uvicorn.run("service.app:create_app", factory=True, host=settings.host, port=settings.port,
                        workers=settings.workers, log_level=settings.log_level, timeout_graceful_shutdown=30)
        finally:
            shutil.rmtree(metrics_dir, ignore_errors=True)
    else:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                    log_level=settings.log_level, timeout_graceful_shutdown=30)


def demo_image(args) -> None:
    import cv2

    from .demo import demo_query

    rgb, k, pose = demo_query(args.index)
    cv2.imwrite(str(args.out), rgb[:, :, ::-1])
    print(json.dumps({"image": str(args.out), "intrinsics": k.as_dict(), "camera_to_world": pose.tolist()}))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="dsmloc", description="Camera localization by dense scene matching.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="run the HTTP service")
    s.add_argument("--host")
    s.add_argument("--port", type=int)
    s.add_argument("--data-dir", type=Path, help="scene store folder (default: DSMLOC_DATA_DIR or "
                                                 "~/.local/share/dsmloc; the demo scene is registered on first start)")
    s.add_argument("--no-demo", action="store_true", help="do not register the demo scene")
    s.add_argument("--workers", type=int, help="worker processes sharing the data dir (default 1)")
    s.set_defaults(func=serve)
    d = sub.add_parser("demo-image", help="write an unregistered photo of the demo room and print its intrinsics")
    d.add_argument("out", type=Path, nargs="?", default=Path("demo-query.png"))
    d.add_argument("--index", type=int, default=17, help="an odd frame index of the demo trajectory")
    d.set_defaults(func=demo_image)
    b = sub.add_parser("bench", help="run the evaluation protocol on a 7-Scenes-layout folder (see --help)",
                       add_help=False)
    b.set_defaults(func=None)
    args, rest = ap.parse_known_args(argv)
    if args.cmd == "bench":
        from evaluation.bench import main as bench_main

        sys.exit(bench_main(rest))
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
