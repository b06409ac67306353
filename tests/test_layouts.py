"""scene_store.layouts: 7-Scenes / TUM readers and safe archive extraction."""
import io
import math
import shutil
import stat
import tarfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.camera import Intrinsics, parse_pose, quaternion_wxyz
from pipeline.errors import InputError
from pipeline.frames import make_frame
from scene_store.layouts import LayoutFrame, extract_archive, read_layout

NOT_A_LAYOUT = "neither 7-Scenes layout"


def expect_archive_error(fn, *args, match=None, **kwargs):
    with pytest.raises(InputError) as info:
        fn(*args, **kwargs)
    assert info.value.field == "archive"
    if match:
        assert match in info.value.message, info.value.message
    return info.value


def copy_icl_frames(src: Path, dest: Path, n: int, intrinsics: bool = True) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(src / f"frame-{i:06d}.{suffix}", dest)
    if intrinsics:
        shutil.copy(src / "camera-intrinsics.txt", dest)
    return dest


def make_tum(dest: Path, src: Path, rgb_ts, depth_ts, gt_lines, yaml: str | None = None) -> Path:
    """A TUM folder reusing one real rgb/depth pair for every timestamp."""
    (dest / "rgb").mkdir(parents=True)
    (dest / "depth").mkdir()
    first = sorted((src / "rgb").iterdir())[0].stem
    for t in rgb_ts:
        shutil.copy(src / "rgb" / f"{first}.jpg", dest / "rgb" / f"{t}.jpg")
    for t in depth_ts:
        shutil.copy(src / "depth" / f"{first}.png", dest / "depth" / f"{t}.png")
    (dest / "rgb.txt").write_text("# color images\n" + "".join(f"{t} rgb/{t}.jpg\n" for t in rgb_ts))
    (dest / "depth.txt").write_text("# depth\n" + "".join(f"{t} depth/{t}.png\n" for t in depth_ts))
    (dest / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")
    if yaml is not None:
        (dest / "cam.yaml").write_text(yaml)
    return dest


# -------------------------------------------------------------------------------------- 7-Scenes

def test_icl_livingroom(shared_data):
    layout = read_layout(shared_data / "icl_livingroom1")
    assert layout.kind == "7scenes" and len(layout.frames) == 211 and layout.errors == []
    assert layout.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5)
    assert layout.depth_scale == 1000.0
    assert layout.frames.names[:2] == ["frame-000000", "frame-000001"]
    assert layout.frames.names == sorted(layout.frames.names)
    f = layout.frames[5]
    assert isinstance(f, LayoutFrame) and f.name == "frame-000005"
    assert f.pose.shape == (4, 4) and f.image[:2] == b"\xff\xd8" and f.depth[:4] == b"\x89PNG"
    frame = make_frame(f.image, f.depth, f.pose, layout.intrinsics, depth_scale=layout.depth_scale, name=f.name)
    assert frame.rgb.shape == (480, 640, 3) and frame.name == "frame-000005"
    for i in range(0, 211, 10):  # lazily read, one at a time
        parse_pose(layout.frames[i].pose)


def test_kitchen_reports_depth_camera_intrinsics(shared_data):
    layout = read_layout(shared_data / "7scenes_redkitchen")
    assert layout.kind == "7scenes" and len(layout.frames) == 500
    assert layout.intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0)  # the depth camera's, as stored
    assert layout.frames.names[1] == "frame-000002"


def test_7scenes_missing_pieces_and_bad_pose(shared_data, tmp_path):
    d = copy_icl_frames(shared_data / "icl_livingroom1", tmp_path / "s", 4)
    (d / "frame-000001.depth.png").unlink()
    (d / "frame-000002.pose.txt").write_text("1 0 0\n0 1 0\n")
    (d / "frame-000003.pose.txt").write_text("not a pose")
    (d / "frame-000009.pose.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1")
    layout = read_layout(d)
    assert layout.frames.names == ["frame-000000"]
    errors = dict(layout.errors)
    assert set(errors) == {"frame-000001", "frame-000002", "frame-000003", "frame-000009"}
    assert "frame-000001.depth.png" in errors["frame-000001"]
    assert "16 numbers" in errors["frame-000002"]
    assert "4x4" in errors["frame-000003"]
    assert "color" in errors["frame-000009"] and "depth" in errors["frame-000009"]


def test_7scenes_png_colour_and_no_intrinsics(shared_data, tmp_path):
    d = copy_icl_frames(shared_data / "icl_livingroom1", tmp_path / "s", 1, intrinsics=False)
    (d / "frame-000000.color.jpg").rename(d / "frame-000000.color.png")  # content sniffed later anyway
    layout = read_layout(d)
    assert len(layout.frames) == 1 and layout.intrinsics is None


@pytest.mark.parametrize("text, match", [
    ("525 0 319.5\n0 525 239.5\n", "9 numbers"),
    ("525 0 319.5\n0 525 239.5\n0 0 x\n", "3x3"),
    ("525 0 319.5\n0 525 239.5\n1 0 1\n", "pinhole"),
    ("0 0 319.5\n0 525 239.5\n0 0 1\n", "positive"),
])
def test_7scenes_bad_intrinsics_file(shared_data, tmp_path, text, match):
    d = copy_icl_frames(shared_data / "icl_livingroom1", tmp_path / "s", 1)
    (d / "camera-intrinsics.txt").write_text(text)
    e = expect_archive_error(read_layout, d, match=match)
    assert "camera-intrinsics.txt" in e.message


def test_neither_layout(tmp_path):
    (tmp_path / "readme.txt").write_text("hello")
    expect_archive_error(read_layout, tmp_path, match=NOT_A_LAYOUT)
    (tmp_path / "rgb.txt").write_text("")
    expect_archive_error(read_layout, tmp_path, match="missing depth.txt, groundtruth.txt")
    expect_archive_error(read_layout, tmp_path / "nope", match="not a folder")


# ------------------------------------------------------------------------------------------- TUM

def test_tum_cabinet(shared_data):
    d = shared_data / "tum_fr3_cabinet"
    layout = read_layout(d)
    assert layout.kind == "tum" and len(layout.frames) == 58 and layout.errors == []
    assert layout.intrinsics == Intrinsics(535.4, 539.2, 320.1, 247.6)
    assert layout.depth_scale == 5000.0
    assert layout.frames.names[0] == "1341841278.8427"
    gt = [ln.split() for ln in (d / "groundtruth.txt").read_text().splitlines() if not ln.startswith("#")]
    first = layout.frames[0]
    assert np.allclose(first.pose[:3, 3], [-2.5508, 0.9872, 1.1019])
    qx, qy, qz, qw = map(float, gt[0][4:8])
    q = np.array([qw, qx, qy, qz]) / math.hypot(qw, qx, qy, qz)
    assert np.allclose(quaternion_wxyz(first.pose[:3, :3]), q * np.sign(q[0]), atol=1e-9)
    for i in range(len(layout.frames)):
        pose = layout.frames[i].pose
        assert np.allclose(parse_pose(pose), pose, atol=1e-9)  # rigid already
    f = make_frame(first.image, first.depth, first.pose, layout.intrinsics, depth_scale=layout.depth_scale)
    assert 0.3 < np.median(f.depth_m[f.depth_m > 0]) < 5.0  # metres, so 5000/m was applied


def test_tum_quaternion_order_is_xyzw(shared_data, tmp_path):
    s = math.sqrt(0.5)
    # qx qy qz qw = 90 degrees about +z: x axis -> y axis
    d = make_tum(tmp_path / "t", shared_data / "tum_fr3_cabinet", ["1.0"], ["1.0"],
                 [f"1.0 1 2 3 0 0 {s} {s}"])
    pose = read_layout(d).frames[0].pose
    assert np.allclose(pose, [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], atol=1e-12)


def test_tum_association(shared_data, tmp_path):
    gt = ["1.000 0 0 0 0 0 0 1", "2.000 5 0 0 0 0 0 1", "3.000 9 0 0 0 0 0 1", "4.0 0 0 0 0 0 0 0"]
    d = make_tum(tmp_path / "t", shared_data / "tum_fr3_cabinet",
                 rgb_ts=["3.5", "2.010", "1.000", "4.0"], depth_ts=["0.995", "1.004", "2.015", "4.0"],
                 gt_lines=gt, yaml="%YAML:1.0\nCamera.fx: 500\nCamera.fy: 501\nCamera.cx: 319.5\n"
                                    "Camera.cy: 239.5 # comment\nDepthMapFactor: 1000.0\n")
    layout = read_layout(d)
    assert layout.frames.names == ["1.000", "2.010"]  # sorted by time
    assert layout.frames[0].pose[0, 3] == 0 and layout.frames[1].pose[0, 3] == 5
    assert layout.frames[0].depth == (d / "depth" / "1.004.png").read_bytes()  # nearest of two
    errors = dict(layout.errors)
    assert "no depth and groundtruth pose within 0.02 s" in errors["3.5"]
    assert "quaternion" in errors["4.0"]
    assert layout.intrinsics == Intrinsics(500, 501, 319.5, 239.5) and layout.depth_scale == 1000.0
    loose = read_layout(d, max_dt=0.6)
    assert "3.5" in loose.frames.names


def test_tum_paths_must_stay_inside(shared_data, tmp_path):
    d = make_tum(tmp_path / "scene", shared_data / "tum_fr3_cabinet", ["1.0"], ["1.0"],
                 ["1.0 0 0 0 0 0 0 1"])
    (tmp_path / "secret.jpg").write_bytes(b"secret")
    (d / "rgb.txt").write_text("1.0 ../secret.jpg\n2.0 rgb/missing.jpg\nbad line\n")
    (d / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    (d / "depth.txt").write_text("1.0 depth/1.0.png\n2.0 depth/1.0.png\n")
    layout = read_layout(d)
    assert len(layout.frames) == 0
    errors = dict(layout.errors)
    assert "../secret.jpg" in errors["1.0"] and "rgb/missing.jpg" in errors["2.0"]
    assert "rgb.txt:3" in errors


def test_tum_yaml_missing_keys(shared_data, tmp_path):
    d = make_tum(tmp_path / "t", shared_data / "tum_fr3_cabinet", ["1.0"], ["1.0"], ["1.0 0 0 0 0 0 0 1"],
                 yaml="Camera.fx: 500\nCamera.fy: 500\n")
    expect_archive_error(read_layout, d, match="Camera.cx")


# -------------------------------------------------------------------------------------- archives

def test_zip_with_top_folder(shared_data, tmp_path):
    src = copy_icl_frames(shared_data / "icl_livingroom1", tmp_path / "src", 3)
    archive = tmp_path / "scene.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("__MACOSX/livingroom/._frame-000000.color.jpg", b"junk")
        for p in sorted(src.iterdir()):
            zf.write(p, f"livingroom/{p.name}")
        zf.writestr("livingroom/.DS_Store", b"junk")
    for data in (archive, archive.read_bytes(), open(archive, "rb")):
        dest = tmp_path / f"out-{type(data).__name__}"
        root = extract_archive(data, dest)
        assert root == dest / "livingroom"
        layout = read_layout(root)
        assert layout.frames.names == ["frame-000000", "frame-000001", "frame-000002"]
        assert layout.frames[2].image == (src / "frame-000002.color.jpg").read_bytes()
        assert not (dest / "__MACOSX").exists() and not (root / ".DS_Store").exists()


@pytest.mark.parametrize("mode", ["w:gz", "w:bz2", "w:xz", "w"])
def test_tar_tum_flat(shared_data, tmp_path, mode):
    cab = shared_data / "tum_fr3_cabinet"
    rgb = [ln for ln in (cab / "rgb.txt").read_text().splitlines() if not ln.startswith("#")][:3]
    times = [ln.split()[0] for ln in rgb]
    src = make_tum(tmp_path / "src", cab, times, times,
                   [ln for ln in (cab / "groundtruth.txt").read_text().splitlines()[2:5]])
    shutil.copy(cab / "TUM3.yaml", src)
    archive = tmp_path / "scene.tar"
    with tarfile.open(archive, mode) as tf:
        for p in sorted(src.rglob("*")):
            tf.add(p, p.relative_to(src).as_posix(), recursive=False)
    root = extract_archive(archive.read_bytes(), tmp_path / "out")
    assert root == tmp_path / "out"
    layout = read_layout(root)
    assert layout.kind == "tum" and len(layout.frames) == 3 and layout.errors == []
    assert layout.intrinsics.fx == 535.4


def zip_bytes(entries) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        warnings.simplefilter("ignore")  # duplicate names are made on purpose
        for info, data in entries:
            zf.writestr(info, data)
    return buf.getvalue()


def tar_bytes(members) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for info, data in members:
            info.size = len(data) if data is not None else 0
            tf.addfile(info, io.BytesIO(data) if data else None)
    return buf.getvalue()


def tar_info(name, kind=tarfile.REGTYPE, linkname=""):
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, linkname
    return info


def zip_symlink(name, target):
    info = zipfile.ZipInfo(name)
    info.create_system = 3
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return info, target


@pytest.mark.parametrize("data, match", [
    (zip_bytes([("ok.txt", b"x"), ("../evil.txt", b"x")]), "outside"),
    (zip_bytes([("a/../../evil.txt", b"x")]), "outside"),
    (zip_bytes([("/etc/evil", b"x")]), "absolute"),
    (zip_bytes([("C:\\evil", b"x")]), "absolute"),
    (zip_bytes([("..\\evil", b"x")]), "outside"),
    (zip_bytes([zip_symlink("link", b"/etc/passwd")]), "symbolic link"),
    (zip_bytes([("a.txt", b"x"), ("a.txt", b"y")]), "twice"),
    (tar_bytes([(tar_info("../evil.txt"), b"x")]), "outside"),
    (tar_bytes([(tar_info("/abs.txt"), b"x")]), "absolute"),
    (tar_bytes([(tar_info("link", tarfile.SYMTYPE, "/etc/passwd"), None)]), "symbolic link"),
    (tar_bytes([(tar_info("f.txt"), b"x"), (tar_info("hard", tarfile.LNKTYPE, "f.txt"), None)]), "hard link"),
    (tar_bytes([(tar_info("dev", tarfile.CHRTYPE), None)]), "device"),
    (tar_bytes([(tar_info("fifo", tarfile.FIFOTYPE), None)]), "device"),
    (b"plain text, not an archive at all", "not a zip or tar"),
    (b"PK\x03\x04 but then garbage", "corrupt"),
    (zip_bytes([]), "no files"),
    (zip_bytes([("__MACOSX/x", b"")]), "no files"),
])
def test_archive_rejected(tmp_path, data, match):
    dest = tmp_path / "out"
    expect_archive_error(extract_archive, data, dest, match=match)
    assert list(dest.iterdir()) == []  # nothing left behind, nothing written outside
    assert not (tmp_path / "evil.txt").exists()


def test_archive_too_many_members(tmp_path):
    data = zip_bytes([(f"f{i}.txt", b"x") for i in range(10)])
    expect_archive_error(extract_archive, data, tmp_path / "a", max_members=5, match="more than 5 members")
    assert extract_archive(data, tmp_path / "b", max_members=10) == tmp_path / "b"
    tdata = tar_bytes([(tar_info(f"f{i}.txt"), b"x") for i in range(10)])
    expect_archive_error(extract_archive, tdata, tmp_path / "c", max_members=9, match="members")


def test_archive_too_many_bytes(tmp_path):
    bomb = zip_bytes([("zeros.bin", bytes(5_000_000))])  # ~5 kB compressed
    assert len(bomb) < 20_000
    expect_archive_error(extract_archive, bomb, tmp_path / "a", max_total_bytes=1_000_000, match="bytes")
    two = zip_bytes([("a.bin", bytes(600)), ("b.bin", bytes(600))])
    expect_archive_error(extract_archive, two, tmp_path / "b", max_total_bytes=1000, match="more than 1000 bytes")
    tbomb = tar_bytes([(tar_info("zeros.bin"), bytes(2_000_000))])
    expect_archive_error(extract_archive, tbomb, tmp_path / "c", max_total_bytes=1_000_000, match="bytes")
    assert (extract_archive(two, tmp_path / "d", max_total_bytes=1200) / "b.bin").stat().st_size == 600


def test_archive_needs_empty_destination(tmp_path):
    (tmp_path / "x").write_text("already here")
    with pytest.raises(ValueError):
        extract_archive(zip_bytes([("a", b"1")]), tmp_path)


def _patch_eocd(data: bytes, entries: int | None = None, cd_size: int | None = None) -> bytes:
    at = data.rfind(b"PK\x05\x06")
    out = bytearray(data)
    if entries is not None:
        out[at + 8:at + 12] = entries.to_bytes(2, "little") * 2      # entries on this disk, and in all
    if cd_size is not None:
        out[at + 12:at + 16] = cd_size.to_bytes(4, "little")
    return bytes(out)


def _as_zip64(data: bytes, entries: int) -> bytes:
    """``data`` with a ZIP64 end record (declaring ``entries``) and locator in front of its end record,
    whose classic fields then say 0xFFFF / 0xFFFFFFFF as a ZIP64 writer's do."""
    at = data.rfind(b"PK\x05\x06")
    cd_size = int.from_bytes(data[at + 12:at + 16], "little")
    cd_offset = int.from_bytes(data[at + 16:at + 20], "little")
    le = lambda v, n: v.to_bytes(n, "little")
    rec = (b"PK\x06\x06" + le(44, 8) + le(45, 2) + le(45, 2) + le(0, 4) + le(0, 4) + le(entries, 8)
           + le(entries, 8) + le(cd_size, 8) + le(cd_offset, 8))
    locator = b"PK\x06\x07" + le(0, 4) + le(at, 8) + le(1, 4)
    eocd = b"PK\x05\x06" + le(0, 2) + le(0, 2) + le(0xFFFF, 2) + le(0xFFFF, 2) + le(0xFFFFFFFF, 4) \
        + le(0xFFFFFFFF, 4) + le(0, 2)
    return data[:at] + rec + locator + eocd


def test_zip_directory_is_bounded_before_it_is_parsed(tmp_path):
    """zipfile would read a declared central directory whole and build an object per entry: the
    declared sizes are refused first, from the end record alone."""
    data = zip_bytes([(f"f{i}.txt", b"x") for i in range(3)])
    expect_archive_error(extract_archive, _patch_eocd(data, entries=60_000), tmp_path / "a",
                         match="more than 20000 members")
    expect_archive_error(extract_archive, _patch_eocd(data, cd_size=3_000_000_000), tmp_path / "b",
                         match="central directory")
    expect_archive_error(extract_archive, _patch_eocd(data, cd_size=1_000_000), tmp_path / "c", max_members=100,
                         match="central directory of 1000000 bytes")
    # ZIP64: the classic fields say "see the ZIP64 record", whose count is the one that counts
    assert extract_archive(_as_zip64(data, 3), tmp_path / "d") == tmp_path / "d"     # zipfile agrees
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["f0.txt", "f1.txt", "f2.txt"]
    expect_archive_error(extract_archive, _as_zip64(data, 60_000), tmp_path / "z", match="60000 declared")
    expect_archive_error(extract_archive, data[:-22], tmp_path / "e", match="corrupt")
