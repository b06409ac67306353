"""Import of the ScanNet and COLMAP layouts (scene_store.layouts), on folders written here from a
generated room: the reader's poses and intrinsics against the room's truth, bad frames as per-frame job
errors that leave the rest imported, and the imported scene localizing an unregistered photo."""
import io
import json
import math
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import demo_map, distort, png_bytes
from pipeline.camera import Intrinsics, invert_pose, pose_errors, quaternion_wxyz
from scene_store.layouts import colmap_camera, read_layout

MAP = range(0, 48, 2)          # the demo's registered frames; odd ones are the queries
QUERY = 17


def _mm(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.where(depth_m > 0, np.round(depth_m * 1000.0), 0), 0, 65535).astype(np.uint16)


def write_scannet(room, folder: Path, frames=MAP) -> Path:
    """The SensReader export: colour JPEGs at 640x480, depth at half resolution (its own camera, so the
    import must reproject it), 4x4 intrinsics and camera-to-world pose files."""
    fx, fy, cx, cy = room.intrinsics
    k_depth = Intrinsics(fx / 2, fy / 2, cx / 2, cy / 2)      # every 2nd pixel: depth (r, c) is image (2r, 2c)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for i in frames:
        f = room.frames[i]
        cv2.imwrite(str(folder / "color" / f"{i}.jpg"), f.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(folder / "depth" / f"{i}.png"), _mm(f.depth_m[::2, ::2]))
        np.savetxt(folder / "pose" / f"{i}.txt", f.pose, fmt="%.9f")
    for name, k in (("intrinsic_color.txt", Intrinsics(fx, fy, cx, cy)), ("intrinsic_depth.txt", k_depth)):
        m = np.eye(4)
        m[:3, :3] = k.matrix()
        np.savetxt(folder / "intrinsic" / name, m, fmt="%.6f")
    return folder


def write_colmap(room, folder: Path, frames=MAP, cameras=None) -> Path:
    """A COLMAP workspace: ``sparse/0/cameras.txt`` + ``images.txt`` (world-to-camera quaternions,
    COLMAP's pixel convention: the top-left pixel's centre is (0.5, 0.5)), ``images/``, ``depth/`` (mm).
    ``cameras``: CAMERA_ID -> (MODEL, extra params after the pinhole ones); image i uses camera
    ``sorted(cameras)[i % len(cameras)]``, and is recorded through that camera's lens (image and depth)."""
    fx, fy, cx, cy = room.intrinsics
    cameras = cameras or {1: ("PINHOLE", [])}
    model = folder / "sparse" / "0"
    for d in (model, folder / "images", folder / "depth"):
        d.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:"]
    for cid, (name, extra) in sorted(cameras.items()):
        pinhole = [fx, fy, cx + 0.5, cy + 0.5] if name in ("PINHOLE", "OPENCV") else [fx, cx + 0.5, cy + 0.5]
        lines.append(" ".join(str(v) for v in [cid, name, 640, 480, *pinhole, *extra]))
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    ids = sorted(cameras)
    out = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for n, i in enumerate(frames):
        f = room.frames[i]
        w2c = invert_pose(f.pose)
        q, t = quaternion_wxyz(w2c[:3, :3]), w2c[:3, 3]
        name = f"room/{i:04d}.jpg"
        out.append(" ".join(str(v) for v in [100 + i, *q, *t, ids[n % len(ids)], name]))
        out.append("" if n % 2 else "12.5 33.0 -1 400.25 17.5 5")       # 2D points: empty or not
        (folder / "images" / "room").mkdir(exist_ok=True)
        (folder / "depth" / "room").mkdir(exist_ok=True)
        cam, extra = cameras[ids[n % len(ids)]]
        k, dist = colmap_camera(cam, [*([fx, fy] if cam in ("PINHOLE", "OPENCV") else [fx]), cx + 0.5, cy + 0.5, *extra])
        lens = Intrinsics(k.fx, k.fy, k.cx, k.cy, dist if any(dist) else ())
        cv2.imwrite(str(folder / "images" / name), distort(f.rgb, lens)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(folder / "depth" / "room" / f"{i:04d}.png"), _mm(distort(f.depth_m, lens, nearest=True)))
    (model / "images.txt").write_text("\n".join(out) + "\n")
    return folder


def tar_folder(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(folder, arcname=folder.name)
    return buf.getvalue()


def import_folder(api, name: str, folder: Path, **form) -> tuple[str, dict]:
    sid = api.create_scene(name)
    r = api.c.post(f"/v1/scenes/{sid}/import", data=form,
                   files={"archive": (f"{folder.name}.tar.gz", tar_folder(folder), "application/gzip")})
    assert r.status_code == 202, r.text
    return sid, api.wait_job(r.json()["id"])


def assert_tmp_swept(data_dir: Path, timeout_s: float = 10) -> None:
    """The unpacked upload is removed (just after the job's last record is written, hence the wait)."""
    import time

    deadline = time.monotonic() + timeout_s
    while any((data_dir / "tmp").iterdir()):
        assert time.monotonic() < deadline, list((data_dir / "tmp").iterdir())
        time.sleep(0.05)


def assert_localizes(api, sid, room, method="dsm"):
    from service.demo import demo_query

    rgb, k, truth = demo_query(QUERY)
    r = api.localize(sid, png_bytes(rgb), k.as_dict(), method=method)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["localized"], body
    dt, dr = pose_errors(np.array(body["pose"]["camera_to_world"]), truth)
    assert dt < 0.05 and dr < 2.0, (dt, dr)


# ------------------------------------------------------------------------------------------ readers
def test_colmap_cameras_map_onto_opencv_coefficients():
    k, d = colmap_camera("SIMPLE_RADIAL", [500.0, 320.5, 240.5, 0.01])
    assert k == Intrinsics(500, 500, 320, 240) and d == [0.01, 0, 0, 0]
    k, d = colmap_camera("OPENCV", [500, 510, 320.5, 240.5, 0.1, -0.2, 0.003, 0.004])
    assert k == Intrinsics(500, 510, 320, 240) and d == [0.1, -0.2, 0.003, 0.004]
    assert colmap_camera("RADIAL", [500, 320.5, 240.5, 0.1, 0.2])[1] == [0.1, 0.2, 0, 0]
    assert colmap_camera("FULL_OPENCV", [5, 5, 1, 1, 1, 2, 3, 4, 5, 6, 7, 8])[1] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert colmap_camera("PINHOLE", [500, 510, 0.5, 0.5]) == (Intrinsics(500, 510, 0, 0), [])
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not supported"):
        colmap_camera("OPENCV_FISHEYE", [1, 1, 1, 1, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="has 4 parameters"):
        colmap_camera("PINHOLE", [500, 500, 320])


def test_scannet_reader_poses_and_both_cameras(demo_room, tmp_path):
    d = write_scannet(demo_room, tmp_path / "scene0000_00", frames=[0, 2, 10])
    layout = read_layout(d)
    assert layout.kind == "scannet" and layout.errors == [] and layout.depth_scale == 1000
    assert layout.frames.names == ["0", "2", "10"]                    # numeric order, not text order
    fx, fy, cx, cy = demo_room.intrinsics
    assert layout.intrinsics.as_dict() == pytest.approx(dict(fx=fx, fy=fy, cx=cx, cy=cy), abs=1e-6)
    assert layout.depth_intrinsics.as_dict() == pytest.approx(dict(fx=fx / 2, fy=fy / 2, cx=cx / 2, cy=cy / 2), abs=1e-6)
    np.testing.assert_allclose(layout.frames[2].pose, demo_room.frames[10].pose, atol=1e-8)


def test_colmap_reader_converts_world_to_camera_and_pixel_convention(demo_room, tmp_path):
    d = write_colmap(demo_room, tmp_path / "ws", frames=[4, 0, 2],
                     cameras={1: ("PINHOLE", []), 2: ("SIMPLE_RADIAL", [0.0])})
    layout = read_layout(d)
    assert layout.kind == "colmap" and layout.errors == [], layout.errors
    assert layout.frames.names == ["room/0000.jpg", "room/0002.jpg", "room/0004.jpg"]
    for n, i in enumerate([0, 2, 4]):
        raw = layout.frames[n]
        np.testing.assert_allclose(raw.pose, demo_room.frames[i].pose, atol=1e-8)
        assert raw.intrinsics.as_dict() == pytest.approx(Intrinsics(*demo_room.intrinsics).as_dict())  # cx_colmap - 0.5


# ------------------------------------------------------------------------------ import + localize
def test_scannet_import_localizes(fresh, demo_room, tmp_path):
    d = write_scannet(demo_room, tmp_path / "scene0000_00")
    sid, job = import_folder(fresh, "scannet", d)
    assert job["status"] == "done" and job["errors"] == [] and job["registered"] == len(MAP), job
    frames = fresh.c.get(f"/v1/scenes/{sid}/frames").json()
    assert frames[0]["intrinsics"] == pytest.approx(Intrinsics(*demo_room.intrinsics).as_dict())
    assert_localizes(fresh, sid, demo_room)


def test_colmap_import_localizes_with_pinhole_and_distorted_cameras(fresh, demo_room, tmp_path):
    cams = {1: ("PINHOLE", []), 2: ("SIMPLE_RADIAL", [0.0]), 3: ("OPENCV", [0.0, 0.0, 0.0, 0.0]),
            4: ("OPENCV", [0.05, -0.01, 0.0, 0.001])}
    d = write_colmap(demo_room, tmp_path / "ws", cameras=cams)
    sid, job = import_folder(fresh, "colmap", d)
    assert job["status"] == "done" and job["registered"] == len(MAP) and job["errors"] == [], job
    names = sorted(f["name"] for f in fresh.c.get(f"/v1/scenes/{sid}/frames").json())
    assert names == sorted(f"room/{i:04d}.jpg" for i in MAP)
    assert_localizes(fresh, sid, demo_room)


# ------------------------------------------------------------------------------------- bad input
def test_scannet_bad_frames_are_job_errors_and_the_rest_imports(fresh, demo_room, tmp_path):
    d = write_scannet(demo_room, tmp_path / "s", frames=[0, 2, 4, 6, 8])
    (d / "depth" / "2.png").unlink()
    (d / "pose" / "4.txt").write_text("-inf -inf -inf -inf\n" * 4)        # ScanNet's lost tracking
    (d / "pose" / "6.txt").write_text("1 0 0\n0 1 0\n")
    (d / "color" / "8.jpg").write_bytes(b"not a jpeg")
    sid, job = import_folder(fresh, "bad-scannet", d)
    errors = {e["frame"]: e["error"] for e in job["errors"]}
    assert set(errors) == {"2", "4", "6", "8"}, job
    assert "missing depth/2.png" in errors["2"]
    assert "not finite" in errors["4"] and "expected 16 numbers" in errors["6"]
    assert errors["8"].startswith("image:"), errors["8"]
    assert job["status"] == "done" and job["registered"] == 1 and job["done"] == job["total"] == 5, job
    assert [f["name"] for f in fresh.c.get(f"/v1/scenes/{sid}/frames").json()] == ["0"]
    assert_tmp_swept(fresh.data_dir)


def test_colmap_bad_lines_are_job_errors_and_the_rest_imports(fresh, demo_room, tmp_path):
    d = write_colmap(demo_room, tmp_path / "ws", frames=[0, 2, 4, 6, 8])
    images = (d / "sparse/0/images.txt").read_text().splitlines()
    data = [n for n, ln in enumerate(images) if ln and not ln.startswith("#") and "room/" in ln]
    cols = images[data[1]].split()
    images[data[1]] = " ".join(cols[:1] + ["nan"] + cols[2:])               # frame 2: bad quaternion
    cols = images[data[2]].split()
    images[data[2]] = " ".join(cols[:8] + ["9"] + cols[9:])                 # frame 4: unknown camera
    (d / "sparse/0/images.txt").write_text("\n".join(images) + "\n")
    (d / "depth/room/0006.png").unlink()                                   # frame 6: no depth
    (d / "images/room/0008.jpg").unlink()                                  # frame 8: no image
    sid, job = import_folder(fresh, "bad-colmap", d)
    errors = {e["frame"]: e["error"] for e in job["errors"]}
    assert set(errors) == {f"room/{i:04d}.jpg" for i in (2, 4, 6, 8)}, job
    assert "finite, non-zero quaternion" in errors["room/0002.jpg"]
    assert "camera 9 is not in cameras.txt" in errors["room/0004.jpg"]
    assert "no depth map" in errors["room/0006.jpg"] and "no such file" in errors["room/0008.jpg"]
    assert job["registered"] == 1 and [f["name"] for f in fresh.c.get(f"/v1/scenes/{sid}/frames").json()] \
        == ["room/0000.jpg"]


def test_colmap_binary_model_and_bad_camera_file(tmp_path):
    from pipeline.errors import InputError

    (tmp_path / "b" / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "b" / "sparse" / "0" / "cameras.bin").write_bytes(b"\0" * 8)
    with pytest.raises(InputError, match="model_converter --output_type TXT"):
        read_layout(tmp_path / "b")
    d = tmp_path / "t"
    d.mkdir()
    (d / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320\n2 KANNALA 640 480 1 2 3 4\n"
                                   "3 PINHOLE 640 480 -5 5 3 3\n4 PINHOLE 640 480 5 five 3 3\n5 PINHOLE\n")
    (d / "images.txt").write_text("".join(f"{i} 1 0 0 0 0 0 0 {i} f{i}.jpg\n\n" for i in (1, 2, 3, 4, 5)))
    errors = dict(read_layout(d).errors)
    assert "has 4 parameters" in errors["f1.jpg"] and "KANNALA is not supported" in errors["f2.jpg"]
    assert "fx and fy must be positive" in errors["f3.jpg"], errors
    assert "cameras.txt:4: camera parameters must be finite numbers" in errors["f4.jpg"]
    assert "cameras.txt:5: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]" in errors["f5.jpg"]


def test_a_colmap_model_of_only_distorted_cameras_is_undistorted_at_registration(fresh, demo_room, tmp_path):
    """Every map image seen through a strong lens: the scene still places an unregistered pinhole photo,
    so registration undid the lens of images and depth alike; a lens that folds over is a frame error."""
    d = write_colmap(demo_room, tmp_path / "ws", cameras={1: ("SIMPLE_RADIAL", [0.2])})
    sid, job = import_folder(fresh, "distorted", d)
    assert job["status"] == "done" and job["registered"] == len(MAP) and job["errors"] == [], job
    assert_localizes(fresh, sid, demo_room)
    d2 = write_colmap(demo_room, tmp_path / "ws2", frames=[0, 2], cameras={1: ("PINHOLE", [])})
    cams = d2 / "sparse/0/cameras.txt"
    cams.write_text(cams.read_text().replace(" PINHOLE 640 480 ", " OPENCV 640 480 ").rstrip() + " -1.0 0 0 0\n")
    sid2, job2 = import_folder(fresh, "folding", d2)
    assert job2["registered"] == 0 and len(job2["errors"]) == 2, job2
    assert all("folds over" in e["error"] for e in job2["errors"]), job2
    assert_tmp_swept(fresh.data_dir)


@pytest.mark.parametrize("text, match", [("1 2 3", "expected a 3x3 or 4x4 matrix, got 3"),
                                         ("500 0 320 0 500 240 0 0 2", "not a pinhole matrix"),
                                         ("a b c", "not a matrix of numbers")])
def test_scannet_bad_calibration_file_is_refused_before_any_frame(demo_room, tmp_path, text, match):
    from pipeline.errors import InputError

    d = write_scannet(demo_room, tmp_path / "s", frames=[0])
    (d / "intrinsic" / "intrinsic_depth.txt").write_text(text)
    with pytest.raises(InputError) as e:
        read_layout(d)
    assert e.value.field == "archive" and e.value.message.startswith("intrinsic/intrinsic_depth.txt: ") \
        and match in e.value.message, e.value.message
