"""Tests of the procedural RGB-D generator: geometry consistency, determinism, formats.

Small images (160x120) keep the whole file to a few seconds on a 2-core machine.
"""
import numpy as np
import pytest

from scenegen import Room, SyntheticScene, default_intrinsics, generate_scene, write_7scenes_layout

W, H = 160, 120


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return generate_scene(seed=3, n_frames=24, width=W, height=H)


def _reproject(depth_a, pose_a, pose_b, intr):
    """Back-project A's depth to world with its pose, then into camera B: (u_b, v_b, z_pred)."""
    fx, fy, cx, cy = intr
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = depth_a.astype(np.float64)
    pts_a = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    world = pts_a @ pose_a[:3, :3].T + pose_a[:3, 3]
    pts_b = (world - pose_b[:3, 3]) @ pose_b[:3, :3]  # R^T (X - C)
    zb = pts_b[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = fx * pts_b[..., 0] / zb + cx
        vb = fy * pts_b[..., 1] / zb + cy
    return ub, vb, zb


@pytest.mark.parametrize("pair", [(0, 1), (4, 6), (10, 12), (1, 23)])
def test_depth_reprojects_consistently(scene, pair):
    """Back-project A's depth to world, project into B and compare with B's rendered depth.

    B's depth is sampled at the projected sub-pixel position by bilinear interpolation of
    *inverse* depth (exact on planes). Points hidden in B show up as z_pred > z_B and are skipped;
    the remaining, visible points must agree to < 1 cm for the large majority, and to < 1 mm
    where all four neighbouring B pixels lie on the same face as the point (no edge straddling).
    """
    a, b = (scene.frames[i] for i in pair)
    ub, vb, z_pred = _reproject(a.depth_m, a.pose, b.pose, scene.intrinsics)
    inside = (z_pred > 0.05) & (ub >= 0) & (ub <= W - 1) & (vb >= 0) & (vb <= H - 1)
    assert inside.mean() > 0.2, "frames should overlap"
    u, v, zp = ub[inside], vb[inside], z_pred[inside]
    u0 = np.minimum(np.floor(u).astype(int), W - 2)
    v0 = np.minimum(np.floor(v).astype(int), H - 2)
    fu, fv = u - u0, v - v0
    inv = 1.0 / b.depth_m.astype(np.float64)
    inv_b = ((1 - fu) * (1 - fv) * inv[v0, u0] + fu * (1 - fv) * inv[v0, u0 + 1]
             + (1 - fu) * fv * inv[v0 + 1, u0] + fu * fv * inv[v0 + 1, u0 + 1])
    z_b = 1.0 / inv_b
    visible = zp < z_b + 0.02
    assert visible.mean() > 0.5
    err = np.abs(zp - z_b)[visible]
    assert np.mean(err < 0.01) > 0.95, np.percentile(err, [50, 90, 99])
    # same-face neighbourhoods: geometry must agree to float precision
    face_a = scene.room.raycast(a.pose, scene.intrinsics, W, H).face[inside]
    face_b = scene.room.raycast(b.pose, scene.intrinsics, W, H).face
    same = np.ones(len(u), bool)
    for dv in (0, 1):
        for du in (0, 1):
            same &= face_b[v0 + dv, u0 + du] == face_a
    assert same.sum() > 100
    err_same = np.abs(zp - z_b)[same]
    assert np.mean(err_same < 1e-3) > 0.99, np.percentile(err_same, [50, 99, 100])


def test_determinism():
    s1 = generate_scene(seed=11, n_frames=3, width=W, height=H, kinect_noise=True)
    s2 = generate_scene(seed=11, n_frames=3, width=W, height=H, kinect_noise=True)
    for f1, f2 in zip(s1.frames, s2.frames):
        assert np.array_equal(f1.rgb, f2.rgb)
        assert np.array_equal(f1.depth_m, f2.depth_m)
        assert np.array_equal(f1.pose, f2.pose)
    s3 = generate_scene(seed=12, n_frames=3, width=W, height=H)
    assert not np.array_equal(s1.frames[0].rgb, s3.frames[0].rgb)


def test_shapes_dtypes_and_rigid_poses(scene):
    fx, fy, cx, cy = scene.intrinsics
    assert (cx, cy) == ((W - 1) / 2, (H - 1) / 2) and fx == fy > 0
    assert len(scene.frames) == 24
    size = scene.room.layout.size
    for fr in scene.frames:
        assert fr.rgb.shape == (H, W, 3) and fr.rgb.dtype == np.uint8
        assert fr.depth_m.shape == (H, W) and fr.depth_m.dtype == np.float32
        assert fr.pose.shape == (4, 4) and fr.pose.dtype == np.float64
        r = fr.pose[:3, :3]
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
        assert np.array_equal(fr.pose[3], [0, 0, 0, 1])
        c = fr.pose[:3, 3]
        assert np.all(c >= 0.5 - 1e-9) and np.all(c[:2] <= size[:2] - 0.5 + 1e-9)
        assert 1.0 <= c[2] <= 1.8
        assert np.all(fr.depth_m > 0) and np.isfinite(fr.depth_m).all()
        assert fr.rgb.std() > 20  # textured, not flat
    # the sequence is smooth: consecutive camera centres are close
    steps = [np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]) for a, b in zip(scene.frames, scene.frames[1:])]
    assert max(steps) < 1.0


def test_kinect_noise_corrupts_depth():
    clean = generate_scene(seed=2, n_frames=2, width=W, height=H)
    noisy = generate_scene(seed=2, n_frames=2, width=W, height=H, kinect_noise=True)
    d0, d1 = clean.frames[0].depth_m, noisy.frames[0].depth_m
    assert np.array_equal(clean.frames[0].rgb, noisy.frames[0].rgb)
    assert np.all(d1[d0 > 4.5] == 0)
    holes = (d1 == 0) & (d0 <= 4.5)
    assert 0.001 < holes.mean() < 0.3
    both = (d1 > 0)
    err = np.abs(d1[both] - d0[both])
    assert 0 < np.median(err) < 0.05


def test_write_7scenes_layout(tmp_path, scene):
    import cv2
    small = SyntheticScene(frames=scene.frames[:2], intrinsics=scene.intrinsics, seed=scene.seed)
    write_7scenes_layout(small, tmp_path)
    k = np.loadtxt(tmp_path / "camera-intrinsics.txt")
    assert np.allclose(k, [[scene.intrinsics[0], 0, scene.intrinsics[2]], [0, scene.intrinsics[1], scene.intrinsics[3]], [0, 0, 1]])
    for i, fr in enumerate(small.frames):
        bgr = cv2.imread(str(tmp_path / f"frame-{i:06d}.color.png"))
        assert np.array_equal(bgr[..., ::-1], fr.rgb)
        d = cv2.imread(str(tmp_path / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and np.abs(d / 1000.0 - fr.depth_m).max() <= 0.0005 + 1e-6
        assert np.allclose(np.loadtxt(tmp_path / f"frame-{i:06d}.pose.txt"), fr.pose, atol=1e-9)


def test_room_renders_arbitrary_pose():
    room = Room.build(9)
    size = room.layout.size
    from scenegen import look_pose
    pose = look_pose(np.array([size[0] / 2, size[1] / 2, 1.7]), yaw=0.3, pitch=-0.2)
    rgb, depth = room.render(pose, default_intrinsics(W, H, 70.0), W, H)
    assert rgb.shape == (H, W, 3) and depth.shape == (H, W)
    with pytest.raises(ValueError):
        outside = pose.copy()
        outside[:3, 3] = [-1.0, 1.0, 1.0]
        room.render(outside, default_intrinsics(W, H), W, H)


def test_photo_textures_are_free_and_only_where_asked():
    """Training rooms may mix in scikit-image's CC0 / public-domain photographs; the demo room
    (photos=False) must not change, and a photo room is as deterministic as any other."""
    from scenegen import generate_scene
    from scenegen.photos import PHOTOS, load_photos, photo_patch

    assert all(lic.startswith(("CC0", "public domain")) for lic, _ in PHOTOS.values())
    photos = load_photos()
    assert len(photos) == len(PHOTOS) and all(p.dtype == np.uint8 and p.shape[2] == 3 for p in photos)
    patch = photo_patch(np.random.default_rng(0), photos, 37, 91)
    assert patch.shape == (37, 91, 3) and patch.dtype == np.float32 and patch.std() > 5
    plain = generate_scene(11, n_frames=2)
    a = generate_scene(11, n_frames=2, photos=True)
    b = generate_scene(11, n_frames=2, photos=True)
    assert all(np.array_equal(x.rgb, y.rgb) for x, y in zip(a.frames, b.frames))
    assert not all(np.array_equal(x.rgb, y.rgb) for x, y in zip(a.frames, plain.frames))
    assert all(np.array_equal(x.depth_m, y.depth_m) for x, y in zip(a.frames, plain.frames))  # same room


def test_a_changed_second_pass_moves_only_what_it_says():
    """``changes``: the second half sees some movable objects taken away or turned; the first half is
    the unchanged room's, frame for frame, and the second half's other surfaces render as before."""
    plain = generate_scene(seed=200009, n_frames=12, width=W, height=H)
    changed = generate_scene(seed=200009, n_frames=12, width=W, height=H, changes=3)
    assert changed.changed_from == 6 and len(changed.changes) == 3
    for a, b in zip(plain.frames[:6], changed.frames[:6]):
        np.testing.assert_array_equal(a.rgb, b.rgb)
    before, after = plain.room.layout.boxes, changed.changed_room.layout.boxes
    moved = [i for i, (x, y) in enumerate(zip(before, after)) if x.yaw != y.yaw or not np.array_equal(x.centre, y.centre)]
    assert len(moved) == 3 and all(before[i].name in ("item", "crate", "bench") for i in moved)
    for i in moved:
        what = next(c for c in changed.changes if c.startswith(f"{before[i].name} {i} "))
        if what.endswith("removed"):
            assert after[i].centre[2] < -5                       # sunk below the floor
        else:
            assert after[i].yaw != before[i].yaw and np.array_equal(after[i].centre, before[i].centre)
            later = np.array([f.pose[:3, 3] for f in changed.frames[6:]])
            assert after[i].distance(later).min() >= 0.1
    # the textures of every box are the unchanged room's (seeded per box)
    np.testing.assert_array_equal(plain.room.atlas, changed.changed_room.atlas)
    assert any(not np.array_equal(a.depth_m, b.depth_m) for a, b in zip(plain.frames[6:], changed.frames[6:]))
    again = generate_scene(seed=200009, n_frames=12, width=W, height=H, changes=3)
    assert again.changes == changed.changes
    np.testing.assert_array_equal(again.frames[-1].rgb, changed.frames[-1].rgb)
    # a change after the last frame: nothing to keep clear of, every frame the unchanged room's
    late = generate_scene(seed=200009, n_frames=12, width=W, height=H, changes=3, changed_from=12)
    assert len(late.changes) == 3
    np.testing.assert_array_equal(late.frames[-1].rgb, plain.frames[-1].rgb)
