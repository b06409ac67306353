"""Reading scene data in the 7-Scenes, TUM RGB-D, ScanNet (exported) and COLMAP (text model + depth)
layouts, from a folder or an uploaded archive.

The reader only *finds* frames and returns their raw bytes and poses; each frame is then validated by
:func:`pipeline.frames.make_frame`, the same path as an HTTP upload. A frame with a missing piece (no
depth, no pose, no timestamp match) becomes an entry in :attr:`SceneLayout.errors`, not an exception,
so one bad frame does not sink a 500-frame import.

Intrinsics found in the data are reported as they are; the *caller* decides precedence: explicit form
fields > file. Careful with ``camera-intrinsics.txt``: in real 7-Scenes it holds the *depth* camera's
intrinsics (585, unregistered depth; the RGB camera is 525), while in ICL-NUIM-style exports it is the
RGB camera's (depth registered). The file cannot tell which, so the caller must.

Archives (:func:`extract_archive`) are untrusted: no absolute paths, no ``..``, no links or devices,
and the member count and unpacked bytes are capped *while* extracting (zip/tar bombs); a zip's declared
member count and central-directory size are checked before it is parsed.
"""
from __future__ import annotations

import bisect
import io
import math
import os
import re
import shutil
import stat
import tarfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.camera import Intrinsics, rotation_from_quaternion_wxyz
from pipeline.errors import InputError

DEFAULT_MAX_MEMBERS = 20_000
"""Members per archive; 7-Scenes' 1000-frame sequence has 3001."""
DEFAULT_MAX_TOTAL_BYTES = 8 << 30
"""Unpacked bytes per archive (8 GiB); a 1000-frame 640x480 sequence is about 120 MB."""
CENTRAL_DIRECTORY_BYTES_PER_MEMBER = 1024
"""A zip's central directory may hold this many bytes per allowed member (46-byte header + name +
extra field; 7-Scenes' names are ~25 bytes): ``zipfile`` reads the whole directory into memory and
builds an object per entry before the first member is looked at, so its size is checked first."""
DEFAULT_MAX_DT = 0.02
"""TUM association tolerance in seconds (the TUM tools use 0.02 s)."""

SEVEN_SCENES_DEPTH_SCALE = 1000.0  # millimetres
TUM_DEPTH_SCALE = 5000.0  # 1/5 mm

_NOT_A_LAYOUT = ("neither 7-Scenes layout (frame-XXXXXX.color/.depth/.pose) nor TUM layout "
                 "(rgb.txt, depth.txt, groundtruth.txt) nor ScanNet export (color/, depth/, pose/) nor "
                 "COLMAP text model (cameras.txt, images.txt, depth/) found")
_SEVEN_SCENES_FILE = re.compile(r"(frame-(\d+))\.(color\.(?:jpg|jpeg|png)|depth\.png|pose\.txt)",
                                re.IGNORECASE)
_NUMBER = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"


@dataclass
class LayoutFrame:
    """One frame as raw bytes, validated later by make_frame."""
    name: str
    image: bytes
    depth: bytes
    pose: np.ndarray  # 4x4 camera-to-world, metres (not yet checked for rigidity)
    intrinsics: Intrinsics | None = None  # this frame's own (COLMAP: per camera); None = the layout's


@dataclass
class _FrameRef:
    name: str
    image_path: Path
    depth_path: Path
    pose: np.ndarray
    intrinsics: Intrinsics | None = None


class LazyFrames(Sequence):
    """The frames of a layout, each read from disk only when indexed, so memory stays at one frame.

    Indexing raises ``InputError("archive", ...)`` if a file vanished or became unreadable since the
    layout was scanned.
    """

    def __init__(self, refs: list[_FrameRef]):
        self._refs = refs

    def __len__(self) -> int:
        return len(self._refs)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return LazyFrames(self._refs[i])
        ref = self._refs[i]
        try:
            return LayoutFrame(ref.name, ref.image_path.read_bytes(), ref.depth_path.read_bytes(),
                               ref.pose.copy(), ref.intrinsics)
        except OSError as e:
            raise InputError("archive", f"{ref.name}: cannot read {e.filename}: {e.strerror}") from None

    @property
    def names(self) -> list[str]:
        return [r.name for r in self._refs]

    @property
    def own_intrinsics(self) -> bool:
        """Whether every frame carries its own intrinsics (so the layout needs none)."""
        return all(r.intrinsics is not None for r in self._refs)

    @property
    def poses(self) -> list[np.ndarray]:
        """The pose files' 4x4 matrices as read, without reading any image."""
        return [r.pose.copy() for r in self._refs]


@dataclass
class SceneLayout:
    kind: str  # "7scenes", "tum", "scannet" or "colmap"
    frames: LazyFrames
    intrinsics: Intrinsics | None  # as found in the data; see the module docstring for precedence
    depth_scale: float | None  # depth units per metre: 1000 (7-Scenes, ScanNet, COLMAP), 5000 or DepthMapFactor (TUM)
    errors: list[tuple[str, str]] = field(default_factory=list)  # (frame name, message)
    depth_intrinsics: Intrinsics | None = None  # the depth camera's, when the data says (ScanNet); None = registered


# --------------------------------------------------------------------------------------------------
# Layout reading
# --------------------------------------------------------------------------------------------------

def read_layout(folder: Path, max_dt: float = DEFAULT_MAX_DT) -> SceneLayout:
    """Find the frames of a 7-Scenes, TUM, ScanNet or COLMAP layout in ``folder``.

    7-Scenes is tried first (any ``frame-XXXXXX.*`` file), then TUM, then ScanNet (``color/``, ``depth/``,
    ``pose/`` folders), then COLMAP (``cameras.txt`` + ``images.txt`` here or in ``sparse/0/``). ``max_dt`` (seconds) bounds the
    TUM timestamp association. Raises ``InputError("archive", ...)`` when neither layout is present
    or a calibration file is malformed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("archive", f"{folder.name or folder}: not a folder")
    files = {p.name: p for p in folder.iterdir() if p.is_file()}
    if any(_SEVEN_SCENES_FILE.fullmatch(n) for n in files):
        return _read_7scenes(folder, files)
    tum_files = ("rgb.txt", "depth.txt", "groundtruth.txt")
    present = [n for n in tum_files if n in files]
    if len(present) == len(tum_files):
        return _read_tum(folder, files, max_dt)
    if present:
        missing = ", ".join(n for n in tum_files if n not in files)
        raise InputError("archive", f"{_NOT_A_LAYOUT}: TUM layout incomplete, missing {missing}")
    dirs = {p.name for p in folder.iterdir() if p.is_dir()}
    if {"color", "depth", "pose"} <= dirs:
        return _read_scannet(folder)
    model = _colmap_model_dir(folder)
    if model is not None:
        return _read_colmap(folder, model)
    raise InputError("archive", _NOT_A_LAYOUT)


def _numbers(text: str) -> list[float]:
    return [float(x) for x in text.split()]


def _read_7scenes(folder: Path, files: dict[str, Path]) -> SceneLayout:
    pieces: dict[str, dict[str, Path]] = {}
    order: dict[str, int] = {}
    errors: list[tuple[str, str]] = []
    for fname, path in files.items():
        m = _SEVEN_SCENES_FILE.fullmatch(fname)
        if not m:
            continue
        name, kind = m.group(1), m.group(3).split(".")[0].lower()
        order[name] = int(m.group(2))
        slot = pieces.setdefault(name, {})
        if kind in slot:
            slot["duplicate"] = path
        slot[kind] = path
    refs = []
    for name in sorted(pieces, key=lambda n: (order[n], n)):
        slot = pieces[name]
        if "duplicate" in slot:
            errors.append((name, "more than one colour image (e.g. both .color.jpg and .color.png)"))
            continue
        missing = [f"{name}.{k}" + {"color": ".jpg/.png", "depth": ".png", "pose": ".txt"}[k]
                   for k in ("color", "depth", "pose") if k not in slot]
        if missing:
            errors.append((name, f"missing {', '.join(missing)}"))
            continue
        try:
            values = _numbers(slot["pose"].read_text(errors="replace"))
        except ValueError:
            errors.append((name, f"{slot['pose'].name}: not a 4x4 matrix of numbers"))
            continue
        except OSError as e:
            errors.append((name, f"{slot['pose'].name}: cannot read: {e.strerror}"))
            continue
        if len(values) != 16:
            errors.append((name, f"{slot['pose'].name}: expected 16 numbers (4x4), got {len(values)}"))
            continue
        refs.append(_FrameRef(name, slot["color"], slot["depth"], np.array(values).reshape(4, 4)))
    intrinsics = None
    if "camera-intrinsics.txt" in files:
        intrinsics = _read_k_matrix(files["camera-intrinsics.txt"])
    return SceneLayout("7scenes", LazyFrames(refs), intrinsics, SEVEN_SCENES_DEPTH_SCALE, errors)


def _read_k_matrix(path: Path) -> Intrinsics:
    """A 3x3 pinhole matrix ``[[fx 0 cx] [0 fy cy] [0 0 1]]`` in pixels."""
    try:
        k = np.array(_numbers(path.read_text(errors="replace")), dtype=np.float64)
    except ValueError:
        raise InputError("archive", f"{path.name}: not a 3x3 matrix of numbers") from None
    if k.size != 9:
        raise InputError("archive", f"{path.name}: expected 9 numbers (3x3 matrix), got {k.size}")
    k = k.reshape(3, 3)
    if not np.all(np.isfinite(k)) or np.abs(k[2] - [0, 0, 1]).max() > 1e-9 or abs(k[0, 1]) > 1e-9 \
            or abs(k[1, 0]) > 1e-9:
        raise InputError("archive", f"{path.name}: not a pinhole matrix [[fx 0 cx] [0 fy cy] [0 0 1]]")
    return _intrinsics_from(path.name, k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def _intrinsics_from(source: str, fx, fy, cx, cy, distortion=None) -> Intrinsics:
    try:
        return Intrinsics.parse({"fx": fx, "fy": fy, "cx": cx, "cy": cy, "distortion": distortion})
    except InputError as e:
        raise InputError("archive", f"{source}: {e.message}") from None


def _inside(folder: Path, rel: str) -> Path | None:
    """``folder/rel`` if it is a file that stays inside ``folder`` (rgb.txt could say ../../etc)."""
    root = folder.resolve()
    p = (root / rel).resolve()
    return p if p.is_relative_to(root) and p.is_file() else None


def _read_list(path: Path, ncols: int, errors: list[tuple[str, str]]) -> list[tuple[float, str, list[str]]]:
    """(timestamp, timestamp text, other columns) per data line, sorted by time; bad lines -> errors."""
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        try:
            t = float(cols[0])
            if len(cols) < ncols or not math.isfinite(t):
                raise ValueError
        except ValueError:
            errors.append((f"{path.name}:{lineno}", f"expected {ncols} columns starting with a timestamp, "
                                                    f"got {line[:80]!r}"))
            continue
        rows.append((t, cols[0], cols[1:]))
    rows.sort(key=lambda r: r[0])
    return rows


def _nearest(times: list[float], t: float, max_dt: float) -> int | None:
    i = bisect.bisect_left(times, t)
    best = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t),
               default=None)
    return best if best is not None and abs(times[best] - t) <= max_dt else None


def _tum_pose(cols: list[str]) -> np.ndarray | None:
    """``tx ty tz qx qy qz qw`` (camera-to-world, metres) -> 4x4; None if not 7 finite numbers."""
    try:
        tx, ty, tz, qx, qy, qz, qw = (float(c) for c in cols[:7])
    except ValueError:
        return None
    q = np.array([qw, qx, qy, qz])  # the file's order is x y z w; camera.py wants w x y z
    if not np.all(np.isfinite(q)) or not np.all(np.isfinite([tx, ty, tz])) or np.linalg.norm(q) < 1e-6:
        return None
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_quaternion_wxyz(q)
    pose[:3, 3] = [tx, ty, tz]
    return pose


def _read_tum(folder: Path, files: dict[str, Path], max_dt: float) -> SceneLayout:
    errors: list[tuple[str, str]] = []
    rgb = _read_list(files["rgb.txt"], 2, errors)
    depth = _read_list(files["depth.txt"], 2, errors)
    gt = _read_list(files["groundtruth.txt"], 8, errors)
    depth_t, gt_t = [r[0] for r in depth], [r[0] for r in gt]
    refs = []
    for t, name, (rel, *_) in rgb:
        di, gi = _nearest(depth_t, t, max_dt), _nearest(gt_t, t, max_dt)
        if di is None or gi is None:
            what = " and ".join(w for w, i in (("depth", di), ("groundtruth pose", gi)) if i is None)
            errors.append((name, f"no {what} within {max_dt} s of this rgb timestamp"))
            continue
        pose = _tum_pose(gt[gi][2])
        if pose is None:
            errors.append((name, f"groundtruth line at {gt[gi][1]}: expected tx ty tz qx qy qz qw "
                                 "(finite, non-zero quaternion)"))
            continue
        image_path, depth_path = _inside(folder, rel), _inside(folder, depth[di][2][0])
        if image_path is None or depth_path is None:
            bad = rel if image_path is None else depth[di][2][0]
            errors.append((name, f"{bad}: no such file inside the scene folder"))
            continue
        refs.append(_FrameRef(name, image_path, depth_path, pose))
    intrinsics, depth_scale = _read_tum_yaml(folder)
    return SceneLayout("tum", LazyFrames(refs), intrinsics, depth_scale, errors)


def _read_tum_yaml(folder: Path) -> tuple[Intrinsics | None, float]:
    """Intrinsics (with the lens's ``Camera.k1, k2, p1, p2[, k3]`` when given) and DepthMapFactor from
    the first ``*.yaml``/``*.yml`` (sorted) that has Camera.fx.

    ORB-SLAM style files (``Camera.fx: 535.4``, ``Camera1.fx`` in v3); parsed with regexes so we need no
    YAML library (and OpenCV's ``%YAML:1.0`` header trips PyYAML anyway).
    """
    for path in sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in (".yaml", ".yml")):
        text = path.read_text(errors="replace")
        values = {}
        for key in ("fx", "fy", "cx", "cy"):
            m = re.search(rf"^\s*Camera1?\.{key}\s*:\s*{_NUMBER}\s*(?:#.*)?$", text, re.MULTILINE)
            if m:
                values[key] = float(m.group(1))
        if not values:
            continue
        if len(values) < 4:
            missing = ", ".join(f"Camera.{k}" for k in ("fx", "fy", "cx", "cy") if k not in values)
            raise InputError("archive", f"{path.name}: missing {missing}")
        lens = {}
        for key in ("k1", "k2", "p1", "p2", "k3"):
            m = re.search(rf"^\s*Camera1?\.{key}\s*:\s*{_NUMBER}\s*(?:#.*)?$", text, re.MULTILINE)
            if m:
                lens[key] = float(m.group(1))
        distortion = [lens.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")[:5 if "k3" in lens else 4]]
        intrinsics = _intrinsics_from(path.name, **values, distortion=distortion if lens else None)
        m = re.search(rf"^\s*DepthMapFactor\s*:\s*{_NUMBER}", text, re.MULTILINE)
        scale = float(m.group(1)) if m else TUM_DEPTH_SCALE
        if not (math.isfinite(scale) and scale > 0):
            raise InputError("archive", f"{path.name}: DepthMapFactor must be positive, got {scale}")
        return intrinsics, scale
    return None, TUM_DEPTH_SCALE


# --------------------------------------------------------------------------------------------------
# ScanNet (the SensReader export) and COLMAP (text model + a depth folder)
# --------------------------------------------------------------------------------------------------

SCANNET_DEPTH_SCALE = 1000.0  # millimetres
COLMAP_DEPTH_SCALE = 1000.0  # the depth/ PNGs we accept: uint16 millimetres (form field depth_scale overrides)
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _numbered(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """``N.ext`` files of ``folder`` by frame number N (ScanNet's ``color/0.jpg``, ``pose/0.txt``)."""
    out = {}
    for p in folder.iterdir():
        if p.is_file() and p.stem.isdigit() and p.suffix.lower() in suffixes:
            out.setdefault(int(p.stem), p)
    return out


def _read_matrix_file(path: Path, what: str) -> np.ndarray:
    """A 3x3 or 4x4 pinhole matrix file (ScanNet's ``intrinsic_*.txt`` are 4x4) -> its 3x3 part."""
    try:
        m = np.array(_numbers(path.read_text(errors="replace")), dtype=np.float64)
    except ValueError:
        raise InputError("archive", f"{what}: not a matrix of numbers") from None
    if m.size not in (9, 16):
        raise InputError("archive", f"{what}: expected a 3x3 or 4x4 matrix, got {m.size} numbers")
    m = m.reshape(3, 3) if m.size == 9 else m.reshape(4, 4)[:3, :3]
    if not np.all(np.isfinite(m)) or np.abs(m[2] - [0, 0, 1]).max() > 1e-9 or abs(m[0, 1]) > 1e-9 \
            or abs(m[1, 0]) > 1e-9:
        raise InputError("archive", f"{what}: not a pinhole matrix [[fx 0 cx] [0 fy cy] [0 0 1]]")
    return m


def _read_scannet(folder: Path) -> SceneLayout:
    """ScanNet's exported layout (``SensReader --export_color_images --export_depth_images --export_poses
    --export_intrinsics``): ``color/N.jpg``, ``depth/N.png`` (uint16 mm, the depth camera's own 640x480),
    ``pose/N.txt`` (4x4 camera-to-world; ``-inf`` where tracking was lost), ``intrinsic/intrinsic_color.txt``
    and ``intrinsic_depth.txt`` (4x4). The depth camera is taken to sit at the colour camera (ScanNet's
    ``extrinsic_depth.txt`` is the identity); its depth is reprojected into the colour image."""
    colors = _numbered(folder / "color", _IMAGE_SUFFIXES)
    depths = _numbered(folder / "depth", (".png",))
    poses = _numbered(folder / "pose", (".txt",))
    errors: list[tuple[str, str]] = []
    refs = []
    for n in sorted(set(colors) | set(depths) | set(poses)):
        name = str(n)
        missing = [w for w, d in (("color/N.jpg", colors), ("depth/N.png", depths), ("pose/N.txt", poses))
                   if n not in d]
        if missing:
            errors.append((name, f"missing {', '.join(m.replace('N', name) for m in missing)}"))
            continue
        pose_file = f"pose/{poses[n].name}"
        try:
            values = _numbers(poses[n].read_text(errors="replace"))
        except ValueError:
            errors.append((name, f"{pose_file}: not a 4x4 matrix of numbers"))
            continue
        if len(values) != 16:
            errors.append((name, f"{pose_file}: expected 16 numbers (4x4), got {len(values)}"))
            continue
        if not all(math.isfinite(v) for v in values):
            errors.append((name, f"{pose_file}: pose is not finite (ScanNet writes -inf where tracking was lost)"))
            continue
        refs.append(_FrameRef(name, colors[n], depths[n], np.array(values).reshape(4, 4)))
    intrinsics = depth_intrinsics = None
    for fname in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        path = folder / "intrinsic" / fname
        if path.is_file():
            m = _read_matrix_file(path, f"intrinsic/{fname}")
            k = _intrinsics_from(f"intrinsic/{fname}", m[0, 0], m[1, 1], m[0, 2], m[1, 2])
            if fname == "intrinsic_color.txt":
                intrinsics = k
            else:
                depth_intrinsics = k
    return SceneLayout("scannet", LazyFrames(refs), intrinsics, SCANNET_DEPTH_SCALE, errors, depth_intrinsics)


COLMAP_MODELS = {
    # name: (parameter names, fx fy cx cy from params, OpenCV distortion [k1 k2 p1 p2 (k3 k4 k5 k6)] from params)
    "SIMPLE_PINHOLE": (("f", "cx", "cy"), lambda p: (p[0], p[0], p[1], p[2]), lambda p: []),
    "PINHOLE": (("fx", "fy", "cx", "cy"), lambda p: tuple(p[:4]), lambda p: []),
    "SIMPLE_RADIAL": (("f", "cx", "cy", "k"), lambda p: (p[0], p[0], p[1], p[2]), lambda p: [p[3], 0.0, 0.0, 0.0]),
    "RADIAL": (("f", "cx", "cy", "k1", "k2"), lambda p: (p[0], p[0], p[1], p[2]),
               lambda p: [p[3], p[4], 0.0, 0.0]),
    "OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), lambda p: tuple(p[:4]), lambda p: list(p[4:8])),
    "FULL_OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
                    lambda p: tuple(p[:4]), lambda p: list(p[4:12])),
}
"""COLMAP's camera models that OpenCV's pinhole + Brown-Conrady model expresses exactly (the fisheye and
thin-prism ones do not, and are refused by name)."""


def colmap_camera(model: str, params: Sequence[float]) -> tuple[Intrinsics, list[float]]:
    """A COLMAP camera -> (pinhole intrinsics in this project's pixel convention, OpenCV distortion
    coefficients ``[k1, k2, p1, p2(, k3, k4, k5, k6)]``; ``[]`` for the pinhole models).

    COLMAP puts the top-left pixel's *corner* at (0, 0), so its centre is (0.5, 0.5); here the centre is
    (0, 0): ``cx = cx_colmap - 0.5``. Raises ``ValueError`` with a message for unknown models or a wrong
    parameter count."""
    if model not in COLMAP_MODELS:
        raise ValueError(f"camera model {model} is not supported (supported: {', '.join(COLMAP_MODELS)})")
    names, pinhole, distortion = COLMAP_MODELS[model]
    if len(params) != len(names):
        raise ValueError(f"camera model {model} has {len(names)} parameters ({' '.join(names)}), got {len(params)}")
    fx, fy, cx, cy = pinhole(params)
    k = _intrinsics_from(f"camera model {model}", fx, fy, cx - 0.5, cy - 0.5)
    return k, [float(c) for c in distortion(params)]


_COLMAP_BINARY = ("cameras.bin", "images.bin")


def _colmap_model_dir(folder: Path) -> Path | None:
    """Where ``cameras.txt`` and ``images.txt`` are: the folder itself, ``sparse/0/`` or ``sparse/``
    (COLMAP's workspace layout). A binary model alone is refused with the command that converts it."""
    for d in (folder, folder / "sparse" / "0", folder / "sparse"):
        if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
            return d
    for d in (folder, folder / "sparse" / "0", folder / "sparse"):
        if any((d / n).is_file() for n in _COLMAP_BINARY):
            raise InputError("archive", f"{_NOT_A_LAYOUT}: COLMAP binary model found; export it as text "
                                        "(colmap model_converter --output_type TXT)")
    return None


def _colmap_cameras(path: Path) -> dict[str, tuple[Intrinsics, list[float], str] | str]:
    """CAMERA_ID -> (intrinsics, distortion, model), or an error message for that camera."""
    cams: dict[str, tuple[Intrinsics, list[float], str] | str] = {}
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        cols = line.split()
        if not cols or cols[0].startswith("#"):
            continue
        where = f"cameras.txt:{lineno}"
        if len(cols) < 4:
            cams.setdefault(cols[0], f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
            continue
        try:
            params = [float(c) for c in cols[4:]]
        except ValueError:
            params = []
        if len(params) != len(cols) - 4 or not all(math.isfinite(v) for v in params):
            cams[cols[0]] = f"{where}: camera parameters must be finite numbers"
            continue
        try:
            k, dist = colmap_camera(cols[1], params)
        except ValueError as e:
            cams[cols[0]] = f"{where}: {e}"
        except InputError as e:
            cams[cols[0]] = f"{where}: {e.message}"
        else:
            cams[cols[0]] = (k, dist, cols[1])
    return cams


def _colmap_pose(cols: list[str]) -> np.ndarray | None:
    """``QW QX QY QZ TX TY TZ`` (world-to-camera) -> 4x4 camera-to-world; None if not 7 finite numbers."""
    try:
        qw, qx, qy, qz, tx, ty, tz = (float(c) for c in cols)
    except ValueError:
        return None
    q, t = np.array([qw, qx, qy, qz]), np.array([tx, ty, tz])
    if not np.all(np.isfinite(q)) or not np.all(np.isfinite(t)) or np.linalg.norm(q) < 1e-6:
        return None
    r = rotation_from_quaternion_wxyz(q)
    pose = np.eye(4)
    pose[:3, :3] = r.T
    pose[:3, 3] = -r.T @ t
    return pose


def _colmap_depth(folder: Path, name: str) -> Path | None:
    """``depth/<name with its suffix replaced by .png>`` (subfolders of the image name kept)."""
    return _inside(folder, str(Path("depth") / Path(name).with_suffix(".png")))


def _read_colmap(folder: Path, model: Path) -> SceneLayout:
    """A COLMAP text model (``cameras.txt``, ``images.txt``; ``points3D.txt`` is not needed) in the folder
    or in ``sparse/0/``, images in ``images/`` (or beside the model), and depth maps the user adds in
    ``depth/``: one uint16 PNG per image, in millimetres, registered to that image (same size, same
    camera), named after the image with ``.png`` (``images/a/0001.jpg`` -> ``depth/a/0001.png``).

    ``images.txt`` holds two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (the
    world-to-camera rotation as a quaternion and translation) and its 2D points (ignored, may be empty).
    Every frame carries its own camera's intrinsics, with the lens's OpenCV coefficients for the
    distorted models (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV): registration undistorts the image and
    its depth map (:mod:`pipeline.lens`); a lens that folds over inside the image is that frame's error."""
    cams = _colmap_cameras(model / "cameras.txt")
    errors: list[tuple[str, str]] = []
    refs = []
    lines = iter(enumerate((model / "images.txt").read_text(errors="replace").splitlines(), 1))
    for lineno, line in lines:
        cols = line.split()
        if not cols or cols[0].startswith("#"):
            continue
        next(lines, None)  # the image's POINTS2D line, possibly empty
        if len(cols) < 10:
            errors.append((f"images.txt:{lineno}", "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"))
            continue
        name = " ".join(cols[9:])
        pose = _colmap_pose(cols[1:8])
        if pose is None:
            errors.append((name, f"images.txt:{lineno}: expected QW QX QY QZ TX TY TZ (finite, non-zero quaternion)"))
            continue
        cam = cams.get(cols[8])
        if cam is None:
            errors.append((name, f"images.txt:{lineno}: camera {cols[8]} is not in cameras.txt"))
            continue
        if isinstance(cam, str):
            errors.append((name, cam))
            continue
        k, dist, model_name = cam
        if any(c != 0 for c in dist):      # undistorted at registration (pipeline.lens), like any lens
            try:
                k = Intrinsics.parse({**k.as_dict(), "distortion": dist})
            except InputError as e:
                errors.append((name, f"camera {cols[8]} ({model_name}): {e.message}"))
                continue
        image = _inside(folder, str(Path("images") / name)) or _inside(model, name)
        if image is None:
            errors.append((name, f"images/{name}: no such file inside the scene folder"))
            continue
        depth = _colmap_depth(folder, name)
        if depth is None:
            errors.append((name, f"{Path('depth') / Path(name).with_suffix('.png')}: no depth map for this "
                                 "image (uint16 PNG in mm, named after the image)"))
            continue
        refs.append(_FrameRef(name, image, depth, pose, k))
    refs.sort(key=lambda r: r.name)
    used = {r.intrinsics for r in refs}
    intrinsics = next(iter(used)) if len(used) == 1 else None
    return SceneLayout("colmap", LazyFrames(refs), intrinsics, COLMAP_DEPTH_SCALE, errors)


# --------------------------------------------------------------------------------------------------
# Archive extraction
# --------------------------------------------------------------------------------------------------

def extract_archive(data_or_path, dest: Path, max_members: int = DEFAULT_MAX_MEMBERS,
                    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES) -> Path:
    """Safely unpack a zip or tar (plain, gz, bz2, xz) into the empty folder ``dest``.

    ``data_or_path``: the archive's bytes, a path, or a seekable binary file object. Rejected with
    ``InputError("archive", ...)``: absolute or ``..`` member paths, symlinks, hardlinks, devices and
    FIFOs, encrypted zip members, duplicate names, more than ``max_members`` members, more than
    ``max_total_bytes`` unpacked (counted as bytes are written, so lying headers do not help), and
    corrupt archives. On error ``dest`` is emptied again. macOS ``__MACOSX/`` and ``.DS_Store`` are
    skipped. Returns the folder holding the layout: ``dest``, or the single top-level folder (repeatedly,
    so ``scene/seq-01/`` works).
    """
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise ValueError(f"extract_archive needs an empty destination, {dest} is not")
    if isinstance(data_or_path, (bytes, bytearray, memoryview)):
        f, owned = io.BytesIO(data_or_path), True
    elif isinstance(data_or_path, (str, os.PathLike)):
        f, owned = open(data_or_path, "rb"), True
    else:
        f, owned = data_or_path, False
    try:
        head = f.read(4)
        f.seek(0)
        if head[:2] == b"PK":
            _extract_zip(f, dest, max_members, max_total_bytes)
        else:
            _extract_tar(f, dest, max_members, max_total_bytes)
    except InputError:
        _empty(dest)
        raise
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, ValueError, NotImplementedError,
            RuntimeError) as e:  # zlib/lzma/bz2 errors are OSError or ValueError subclasses (or EOFError)
        _empty(dest)
        raise InputError("archive", f"corrupt or unsupported archive: {e}") from None
    finally:
        if owned:
            f.close()
    root = dest
    while True:
        entries = list(root.iterdir())
        if not entries:
            raise InputError("archive", "archive contains no files")
        if len(entries) == 1 and entries[0].is_dir():
            root = entries[0]
        else:
            return root


def _empty(dest: Path) -> None:
    for p in dest.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _member_parts(name: str) -> list[str] | None:
    """Path components of a member name, or None for members to skip; InputError if it escapes."""
    n = name.replace("\\", "/")
    if "\x00" in n:
        raise InputError("archive", f"member name {name!r} contains a NUL byte")
    if n.startswith("/") or re.match(r"[A-Za-z]:", n):
        raise InputError("archive", f"member {name!r} has an absolute path")
    parts = [p for p in n.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise InputError("archive", f"member {name!r} points outside the archive ('..')")
    if not parts or parts[0] == "__MACOSX" or parts[-1] == ".DS_Store":
        return None
    return parts


def _mkdir(dest: Path, parts: list[str]) -> None:
    try:
        dest.joinpath(*parts).mkdir(parents=True, exist_ok=True)
    except OSError as e:  # e.g. a file of that name came first; never echo server paths
        raise InputError("archive", f"folder {'/'.join(parts)!r} cannot be created: {e.strerror}") from None


class _Budget:
    """Counts members and unpacked bytes across the whole archive."""

    def __init__(self, max_members: int, max_total_bytes: int):
        self.members_left, self.bytes_left = max_members, max_total_bytes
        self.max_members, self.max_total_bytes = max_members, max_total_bytes

    def member(self) -> None:
        self.members_left -= 1
        if self.members_left < 0:
            raise InputError("archive", f"more than {self.max_members} members")

    def _too_big(self) -> InputError:
        return InputError("archive", f"unpacks to more than {self.max_total_bytes} bytes")

    def declare(self, size: int) -> None:
        if size > self.bytes_left:
            raise self._too_big()

    def copy(self, src, dest_dir: Path, parts: list[str]) -> None:
        target = dest_dir.joinpath(*parts)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            out = open(target, "xb")
        except FileExistsError:
            raise InputError("archive", f"member {'/'.join(parts)!r} appears twice, or as a file "
                                        "and a folder") from None
        except OSError as e:
            raise InputError("archive",
                             f"member {'/'.join(parts)!r} cannot be created: {e.strerror}") from None
        with out:
            while chunk := src.read(1 << 20):
                self.bytes_left -= len(chunk)
                if self.bytes_left < 0:
                    raise self._too_big()
                out.write(chunk)


def _zip_directory(f) -> tuple[int, int]:
    """(entries, central directory bytes) that a zip's end-of-central-directory record declares
    (ZIP64 where the classic fields overflow); ``BadZipFile`` without one."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    tail_len = min(size, 22 + 65535)          # the record, plus a comment of at most 64 KiB
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise zipfile.BadZipFile("no end of central directory record")
    entries = int.from_bytes(tail[at + 10:at + 12], "little")
    cd_size = int.from_bytes(tail[at + 12:at + 16], "little")
    if (entries == 0xFFFF or cd_size == 0xFFFFFFFF) and at >= 20 and tail[at - 20:at - 16] == b"PK\x06\x07":
        f.seek(int.from_bytes(tail[at - 12:at - 4], "little"))
        rec = f.read(56)
        if rec[:4] != b"PK\x06\x06" or len(rec) < 56:
            raise zipfile.BadZipFile("corrupt ZIP64 end of central directory record")
        entries = int.from_bytes(rec[32:40], "little")
        cd_size = int.from_bytes(rec[40:48], "little")
    f.seek(0)
    return entries, cd_size


def _extract_zip(f, dest: Path, max_members: int, max_total_bytes: int) -> None:
    budget = _Budget(max_members, max_total_bytes)
    entries, cd_size = _zip_directory(f)
    if entries > max_members:
        raise InputError("archive", f"more than {max_members} members ({entries} declared)")
    if cd_size > CENTRAL_DIRECTORY_BYTES_PER_MEMBER * max_members:
        raise InputError("archive", f"central directory of {cd_size} bytes is larger than "
                                    f"{CENTRAL_DIRECTORY_BYTES_PER_MEMBER * max_members} for {max_members} members")
    with zipfile.ZipFile(f) as zf:
        for info in zf.infolist():
            budget.member()
            parts = _member_parts(info.filename)
            mode = info.external_attr >> 16  # Unix st_mode when made on Unix, else 0
            if stat.S_ISLNK(mode):
                raise InputError("archive",
                                 f"member {info.filename!r} is a symbolic link; links are not allowed")
            if parts is None:
                continue
            if info.is_dir():
                _mkdir(dest, parts)
                continue
            if stat.S_IFMT(mode) not in (0, stat.S_IFREG):
                raise InputError("archive", f"member {info.filename!r} is not a regular file")
            if info.flag_bits & 0x1:
                raise InputError("archive", f"member {info.filename!r} is encrypted")
            budget.declare(info.file_size)
            with zf.open(info) as src:
                budget.copy(src, dest, parts)


def _extract_tar(f, dest: Path, max_members: int, max_total_bytes: int) -> None:
    budget = _Budget(max_members, max_total_bytes)
    try:
        tf = tarfile.open(fileobj=f, mode="r:*")
    except tarfile.ReadError:
        raise InputError("archive",
                         "not a zip or tar archive (.zip, .tar, .tar.gz, .tar.bz2, .tar.xz)") from None
    with tf:
        for m in tf:  # one header at a time: the member limit also bounds header parsing
            budget.member()
            parts = _member_parts(m.name)
            if m.issym() or m.islnk():
                kind = "symbolic link" if m.issym() else "hard link"
                raise InputError("archive", f"member {m.name!r} is a {kind}; links are not allowed")
            if not (m.isdir() or m.isfile()):
                raise InputError("archive", f"member {m.name!r} is a device, FIFO or other special file")
            if parts is None:
                continue
            if m.isdir():
                _mkdir(dest, parts)
                continue
            budget.declare(m.size)
            src = tf.extractfile(m)
            with src:
                budget.copy(src, dest, parts)
