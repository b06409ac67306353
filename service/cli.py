"""``dsmloc`` command line: serve, benchmark, a demo query photo, and a client of a running service
(``scenes``, ``import``, ``localize``: :mod:`service.client`)."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import get_args

from .schemas import KeypointLayer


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


# ------------------------------------------------------------------------------------------ client
EXIT_NOT_LOCALIZED = 1
EXIT_ERROR = 2


def _fail(message: str):
    """A usage problem found by the CLI itself: one line on stderr, exit status 2 like the API's errors."""
    print(f"dsmloc: {message}", file=sys.stderr)
    raise SystemExit(EXIT_ERROR)


def _client(args):
    from .client import Client

    return Client(args.url, args.key)


def _floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        _fail(f"{what}: expected comma-separated numbers, got {text!r}")


def _intrinsics(text: str | None, what: str):
    from evaluation.bench import parse_intrinsics   # the bench's FX,FY,CX,CY form, checked the same way

    return parse_intrinsics(text, what)


def _need_scene(c, id_or_name: str):
    scene = c.find_scene(id_or_name)
    if scene is None:
        _fail(f"no scene with id or name {id_or_name!r} (dsmloc scenes lists them)")
    return scene


def scenes_cmd(args) -> None:
    with _client(args) as c:
        scenes = c.scenes()
    if args.json:
        print(json.dumps([s.model_dump() for s in scenes], indent=1))
        return
    print(f"{'id':<34} {'frames':>6}  {'keypoints':<9}  name")
    for s in scenes:
        print(f"{s.id:<34} {s.frames:>6}  {s.keypoints:<9}  {s.name}"
              f"{'  (damaged: ' + s.damaged + ')' if s.damaged else ''}")


def localize_cmd(args) -> int:
    k = _intrinsics(args.intrinsics, "--intrinsics")
    with _client(args) as c:
        sid = None if args.scene is None else _need_scene(c, args.scene).id
        body = c.localize_raw(sid, args.image, k, method=args.method,
                              distortion=_floats(args.distortion, "--distortion"), sequence_id=args.sequence_id,
                              timestamp=args.timestamp)
    if args.json:
        print(json.dumps(body))
    elif body["localized"]:
        p = body["pose"]
        print(f"localized in scene {body['scene_id']} ({body['method']}): centre "
              f"{', '.join(f'{v:.4f}' for v in p['translation'])} m, quaternion wxyz "
              f"{', '.join(f'{v:.5f}' for v in p['quaternion_wxyz'])}; {body['inliers']} inliers, "
              f"{body['timings_ms'].get('total', sum(body['timings_ms'].values())):.0f} ms")
    else:
        print(f"not localized ({body['method']}): {body.get('reason')}")
    return 0 if body["localized"] else EXIT_NOT_LOCALIZED


def _bar(done: int, total: int, width: int = 30) -> str:
    filled = width * done // total if total else width
    return "[" + "#" * filled + "." * (width - filled) + "]"


def import_cmd(args) -> int:
    from .client import pack_folder

    k = _intrinsics(args.intrinsics, "--intrinsics")
    dk = _intrinsics(args.depth_intrinsics, "--depth-intrinsics")
    if not args.path.exists():
        _fail(f"{args.path}: no such file or folder")
    err = sys.stderr
    with _client(args) as c:
        scene = c.find_scene(args.scene)
        if scene is None:
            scene = c.create_scene(args.scene, args.keypoints)     # None: the server's default layer
            print(f"created scene {scene.name!r} ({scene.id}, {scene.keypoints} keypoints)", file=err)
        elif args.keypoints not in (None, scene.keypoints):   # fixed at creation: say so before uploading
            _fail(f"--keypoints {args.keypoints}: scene {scene.id} already exists with {scene.keypoints} keypoints "
                  "(a scene's layer is fixed when it is created; import into a new scene name)")

        def uploaded(sent, total):
            err.write(f"\rupload {_bar(sent, total)} {sent / 1e6:.1f}/{total / 1e6:.1f} MB")
            err.flush()

        with tempfile.TemporaryFile() as tmp:
            if args.path.is_dir():
                print(f"packing {args.path} ...", file=err)
                pack_folder(args.path, tmp)
                archive, name = tmp, f"{args.path.resolve().name}.tar.gz"
            else:
                archive, name = args.path, args.path.name
            job = c.import_archive(scene.id, archive, k, dk, args.depth_scale, on_upload=uploaded, filename=name)
        err.write("\n")

        def progress(j):
            err.write(f"\rimport {_bar(j.done, j.total)} {j.done}/{j.total} frames, {len(j.errors)} error(s)")
            err.flush()

        job = c.wait_job(job.id, progress, poll_s=0.3)
        err.write("\n")
    if args.json:
        print(job.model_dump_json())
    else:
        for e in job.errors:
            print(f"  {e.get('frame')}: {e.get('error')}", file=err)
        print(f"import {job.status}: {job.registered} of {job.total} frames registered in scene {scene.id}")
    return 0 if job.status == "done" else EXIT_ERROR


def _client_args(p) -> None:
    p.add_argument("--url", default=os.environ.get("DSMLOC_URL", "http://127.0.0.1:8000"),
                   help="the service (default: DSMLOC_URL or http://127.0.0.1:8000)")
    p.add_argument("--key", default=os.environ.get("DSMLOC_API_KEY"),
                   help="API key, sent as 'Authorization: Bearer' (default: DSMLOC_API_KEY)")
    p.add_argument("--json", action="store_true", help="print the API's answer as JSON")


def run_client(func, args) -> None:
    """The API's errors as one line on stderr and exit status 2, never a traceback."""
    from pipeline.errors import InputError

    from .client import ApiError

    try:
        code = func(args)
    except ApiError as e:
        print(f"dsmloc: {e}", file=sys.stderr)
        code = EXIT_ERROR
    except InputError as e:
        print(f"dsmloc: {e.field}: {e.message}", file=sys.stderr)
        code = EXIT_ERROR
    sys.exit(code or 0)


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
    c = sub.add_parser("scenes", help="list the scenes of a running service")
    _client_args(c)
    c.set_defaults(func=scenes_cmd, client=True)
    c = sub.add_parser("localize", help="localize a photo with a running service")
    c.add_argument("image", type=Path)
    c.add_argument("--scene", help="scene id or name (default: retrieval picks the scene)")
    c.add_argument("--intrinsics", required=True, metavar="FX,FY,CX,CY", help="the photo's camera, pixels")
    c.add_argument("--distortion", metavar="K1,K2,P1,P2[,K3...]", help="OpenCV lens distortion coefficients")
    c.add_argument("--method", help="dsm (server default), top1 or sparse")
    c.add_argument("--sequence-id", help="a video stream's id (frames fused with the previous one)")
    c.add_argument("--timestamp", type=float, help="the frame's time in seconds (with --sequence-id)")
    _client_args(c)
    c.set_defaults(func=localize_cmd, client=True)
    c = sub.add_parser("import", help="upload a scan folder or archive to a running service and wait for the import")
    c.add_argument("path", type=Path, metavar="DIR_OR_ARCHIVE",
                   help="7-Scenes, TUM, ScanNet or COLMAP layout, as a folder or a zip/tar")
    c.add_argument("--scene", required=True, help="scene id or name; a new scene of that name when none exists")
    c.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="image camera, overrides the data's")
    c.add_argument("--depth-intrinsics", metavar="FX,FY,CX,CY", help="depth camera, when depth is not registered")
    c.add_argument("--depth-scale", type=float, help="depth units per metre (default: the layout's)")
    c.add_argument("--keypoints", choices=get_args(KeypointLayer),
                   help="a new scene's keypoint layer, fixed once it is created: sift (default, the fast one) "
                        "or aliked (more precise across viewpoint gaps, about twice the CPU per frame and "
                        "per query); an existing scene must already have it")
    _client_args(c)
    c.set_defaults(func=import_cmd, client=True)
    b = sub.add_parser("bench", help="run the evaluation protocol on a 7-Scenes-layout folder (see --help)",
                       add_help=False)
    b.set_defaults(func=None)
    args, rest = ap.parse_known_args(argv)
    if args.cmd == "bench":
        from evaluation.bench import main as bench_main

        sys.exit(bench_main(rest))
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    if getattr(args, "client", False):
        run_client(args.func, args)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
