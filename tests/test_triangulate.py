"""Map keypoints triangulated across registered frames (pipeline/triangulate.py) and the disc matching
under it, on the real registration path and the real store."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline import sparse, triangulate
from pipeline.camera import Intrinsics, invert_pose, project_elementwise, transform
from pipeline.frames import RGBDFrame
from pipeline.models import load_models
from pipeline.register import frame_record, register
from scene_store.store import SceneStore


def test_pairs_within_finds_exactly_the_close_pairs():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 100, (300, 2))
    b = rng.uniform(-5, 105, (400, 2))
    a[::17] = np.nan                        # unpredicted points take part in no pair
    b[::23] = np.nan
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    want = set(zip(*np.nonzero(d < 6.0)))
    for small, large in ((a, b), (a[:150], b), (a, b[:100])):   # searched from either side, the same pairs
        ia, ib = sparse.pairs_within(small, large, 6.0)
        sub = {(i, j) for i, j in want if i < len(small) and j < len(large)}
        assert set(zip(ia.tolist(), ib.tolist())) == sub and len(ia) == len(sub) > 50


def test_pairs_within_reads_a_table_or_searches_and_finds_the_same_pairs(monkeypatch):
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 640, (500, 2))
    b = np.concatenate([a[:200] + rng.normal(0, 4, (200, 2)), rng.uniform(0, 640, (300, 2))])
    table = sparse.pairs_within(a, b, 8.0)
    monkeypatch.setattr(sparse, "DENSE_GRID_CELLS", 0)          # every lookup a binary search
    searched = sparse.pairs_within(a, b, 8.0)
    assert all(np.array_equal(x, y) for x, y in zip(table, searched)) and len(table[0]) > 150
    far = np.concatenate([b, [[1e7, -1e7]]])                     # one wild prediction: 10^12 cells
    monkeypatch.undo()
    assert all(np.array_equal(x, y) for x, y in zip(sparse.pairs_within(a, far, 8.0), table))


@pytest.mark.parametrize("groups", [1, 3])
def test_disc_matches_agree_with_a_search_over_every_pair(groups):
    """Per group of scene keypoints (a retrieved frame each), with the twins repeated in every group
    and scene keypoints that are exact copies of others (a tie, which the ratio test refuses), the
    matches of a plain search over every pair, in their order."""
    rng = np.random.default_rng(1)
    q_xy, s_uv = rng.uniform(0, 60, (80, 2)), rng.uniform(0, 60, (90 * groups, 2))
    q_desc = rng.integers(0, 40, (80, 128)).astype(np.uint8)
    s_desc = rng.integers(0, 40, (90 * groups, 128)).astype(np.uint8)
    group = np.repeat(np.arange(groups), 90)
    for g in range(groups):                 # some true twins, close in the image, in every group
        s_desc[90 * g:90 * g + 30] = q_desc[:30]
        s_uv[90 * g:90 * g + 30] = q_xy[:30] + rng.normal(0, 2, (30, 2))
    s_desc[-5:] = s_desc[-10:-5]            # copies: at equal distances from every query keypoint
    s_uv[-5:] = s_uv[-10:-5]
    qi, si = sparse.disc_matches(q_xy, q_desc, s_uv, s_desc, 8.0, 0.9, group if groups > 1 else None)
    near = np.linalg.norm(q_xy[:, None] - s_uv[None], axis=-1) < 8.0
    dist = np.where(near, np.linalg.norm(q_desc[:, None].astype(float) - s_desc[None].astype(float), axis=-1), np.inf)
    want = []
    for g in range(groups):
        for q in range(len(q_xy)):
            row = np.where(group == g, dist[q], np.inf)
            order = np.argsort(row, kind="stable")
            best, second = row[order[0]], row[order[1]]
            if np.isfinite(best) and best < 0.9 * second and best <= dist[:, order[0]].min():
                want.append((q, int(order[0])))
    assert list(zip(qi.tolist(), si.tolist())) == want      # ordered by group, then query keypoint
    assert {(i, 90 * g + i) for i in range(30) for g in range(groups)} & set(want)   # the twins are found


def test_matching_many_images_at_once_gives_each_images_own_matches():
    """``disc_matches_per_image`` (triangulation's one call for all its neighbours) against one
    ``disc_matches`` per image in image order: the same pairs, to the bit, with images of different
    sizes and keypoint spreads, unpredicted and far-out-of-image predictions, an image with no
    keypoints, and twins at distances exactly on the disc's rim."""
    rng = np.random.default_rng(7)
    n, images = 300, 5
    s_desc = rng.integers(0, 40, (n, 128)).astype(np.uint8)
    q_xy, q_desc, predicted = [], [], []
    for i in range(images):
        count = 0 if i == 2 else int(rng.integers(150, 260))
        size = (640.0, 480.0) if i % 2 else (320.0, 900.0)
        xy = rng.uniform(0, 1, (count, 2)) * size
        desc = rng.integers(0, 40, (count, 128)).astype(np.uint8)
        pred = rng.uniform(-30, 1, (n, 2)) * size
        twins = rng.choice(n, min(count, 80), replace=False)
        desc[:len(twins)] = s_desc[twins]                 # true matches, within 8 px ...
        pred[twins] = xy[:len(twins)] + rng.normal(0, 3, (len(twins), 2))
        rim = np.array([[8.0, 0.0], [0.0, -8.0], [6.0, 8.0], [0.0, 7.999]])[:len(twins)]
        pred[twins[:len(rim)]] = xy[:len(rim)] + rim      # ... or on its rim
        pred[::13] = np.nan                               # behind the camera
        pred[5] = [1e7, -1e7]                             # wildly off the image
        q_xy.append(xy), q_desc.append(desc), predicted.append(pred)
    want_q, want_s = [], []
    offset = 0
    for i in range(images):
        qi, si = sparse.disc_matches(q_xy[i], q_desc[i], predicted[i], s_desc, 8.0, 0.9)
        want_q.append(qi + offset), want_s.append(si + n * i)
        offset += len(q_xy[i])
    q_image = np.repeat(np.arange(images), [len(x) for x in q_xy])
    qi, si = sparse.disc_matches_per_image(np.concatenate(q_xy), np.concatenate(q_desc), q_image,
                                           np.concatenate(predicted), np.tile(s_desc, (images, 1)),
                                           np.repeat(np.arange(images), n), 8.0, 0.9)
    np.testing.assert_array_equal(qi, np.concatenate(want_q))
    np.testing.assert_array_equal(si, np.concatenate(want_s))
    assert len(qi) > 200 and len(np.unique(si // n)) == images - 1


def test_descriptor_distances_in_blocks_equal_the_whole_subtraction():
    """More pairs than one block holds, and none: the blocked distances are the plain formula's."""
    rng = np.random.default_rng(8)
    q, s = rng.integers(0, 256, (900, 128)).astype(np.uint8), rng.integers(0, 256, (700, 128)).astype(np.uint8)
    qi, si = rng.integers(0, 900, 2 * sparse.DISTANCE_CHUNK + 17), rng.integers(0, 700, 2 * sparse.DISTANCE_CHUNK + 17)
    diff = np.subtract(q[qi], s[si], dtype=np.float32)
    np.testing.assert_array_equal(sparse.descriptor_distances(q, qi, s, si),
                                  np.sqrt(np.einsum("ij,ij->i", diff, diff)))
    assert sparse.descriptor_distances(q, qi[:0], s, si[:0]).shape == (0,)


def test_a_matching_from_a_nearby_pose_in_a_smaller_disc_filters_the_last_ones_candidates():
    """``ProjectionMatcher``: from a pose that moves no projection by more than the two discs' radii
    differ, the kept candidates are reused and the matches are those of a matching afresh, to the
    bit; from a pose further off, or in a disc no smaller, it matches afresh."""
    from types import SimpleNamespace

    rng = np.random.default_rng(4)
    k = Intrinsics(525.0, 525.0, 320.0, 240.0)
    cam = np.column_stack([rng.uniform(-1.2, 1.2, 900), rng.uniform(-0.9, 0.9, 900), rng.uniform(1.5, 4.0, 900)])
    desc = rng.integers(0, 40, (900, 128)).astype(np.uint8)
    views = [SimpleNamespace(kp_xyz=cam[i::3].astype(np.float32), kp_desc=desc[i::3]) for i in range(3)]
    seen = rng.random(900) < 0.7                           # the query sees most of them, with noise
    u, v, _ = project_elementwise(cam[seen], np.eye(4), k)
    xy = np.column_stack([u, v]) + rng.normal(0, 0.7, (int(seen.sum()), 2))
    q_desc = np.clip(desc[seen].astype(int) + rng.integers(-3, 4, (int(seen.sum()), 128)), 0, 255)
    kp = sparse.Keypoints(xy.astype(np.float32), q_desc.astype(np.uint8))

    def pose(dx: float) -> np.ndarray:                     # the camera moved sideways by dx metres
        p = np.eye(4)
        p[0, 3] = dx
        return p

    def afresh(p, radius):
        return sparse.ProjectionMatcher(kp, views, k).match(p, radius)

    matcher = sparse.ProjectionMatcher(kp, views, k)
    first = matcher.match(pose(0.01), 12.0)                # up to 3.5 px off the query's keypoints
    assert matcher.reused == 0 and len(first[0]) > 300
    matcher.match(pose(0.01), 12.0)                        # the same disc from the same pose: afresh
    assert matcher.reused == 0
    near = matcher.match(pose(0.002), 4.0)                 # every projection moved < 3 px: 4 + 3 < 12
    assert matcher.reused == 1 and len(near[0]) > 300
    for a, b in zip(near, afresh(pose(0.002), 4.0)):
        np.testing.assert_array_equal(a, b)
    matcher.match(pose(0.003), 4.0)                        # the 12 px candidates stay the kept ones
    assert matcher.reused == 2
    far = sparse.ProjectionMatcher(kp, views, k)
    far.match(pose(0.0), 12.0)
    moved = far.match(pose(0.05), 4.0)                    # projections moved up to 17 px: afresh
    assert far.reused == 0
    for a, b in zip(moved, afresh(pose(0.05), 4.0)):
        np.testing.assert_array_equal(a, b)
    no_keypoints = sparse.Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8))
    none = sparse.ProjectionMatcher(no_keypoints, views, k)
    assert [len(x) for x in none.match(pose(0.0), 12.0)] == [0, 0] and none.reused == 0


@pytest.fixture(scope="module")
def models():
    return load_models(threads=1)


@pytest.fixture(scope="module")
def biased_map(tmp_path_factory, demo_room, models):
    """The demo room's map registered through the service's path with a depth camera that reads 4 %
    long (a miscalibrated depth scale), and the exact depth of each frame for the truth."""
    store = SceneStore(tmp_path_factory.mktemp("tri-store"))
    sid = store.create_scene("biased").id
    k = Intrinsics(*demo_room.intrinsics)
    truth = {}
    for i in range(0, 24, 2):
        f = demo_room.frames[i]
        frame = RGBDFrame(f.rgb, (f.depth_m * 1.04).astype(np.float32), f.pose, k, name=f"f{i}")
        fid, ms = register(store, models.backbone, sid, frame)
        assert set(ms) == {"features", "triangulate", "store"}
        _, exact = demo_room.room.render(f.pose, demo_room.intrinsics, f.rgb.shape[1], f.rgb.shape[0])
        truth[fid] = (f, exact)
    return store, sid, truth, k


def _errors(view, exact, k):
    """Distance (m) of each stored keypoint's world point to the surface point at its pixel, by the
    exact depth; NaN where the pixel has no exact depth."""
    kp = sparse.Keypoints(np.asarray(view.kp_uv, np.float32), np.asarray(view.kp_desc))
    ok, pts = sparse.camera_points(kp, exact, k)
    err = np.full(len(kp.xy), np.nan)
    err[ok] = np.linalg.norm(transform(pts, view.pose) - np.asarray(view.kp_xyz, np.float64)[ok], axis=1)
    return err


def test_triangulation_puts_the_map_where_the_poses_see_it(biased_map):
    store, sid, truth, k = biased_map
    ids = sorted(truth)
    views = store.load_views(sid, ids)
    first = _errors(views[0], truth[ids[0]][1], k)
    # the first frame had nobody to triangulate against: all its points are depth-lifted, 4 % off
    assert np.nanmedian(first) > 0.04 and np.mean(first < 0.01) < 0.02
    # later frames (the demo walk moves 0.3-0.5 m between map frames, so only some keypoints are
    # seen twice): a good share now lies on the surface, to millimetres
    later = np.concatenate([_errors(v, truth[i][1], k) for v, i in zip(views[1:], ids[1:])])
    fixed = later < 0.01
    assert fixed.mean() > 0.2, f"only {fixed.mean():.0%} of later keypoints placed within 1 cm"
    assert np.median(later[fixed]) < 0.004


def test_keypoint_pixels_are_stored_and_cameras_stay_in_step(biased_map, demo_room, models):
    store, sid, truth, k = biased_map
    view = store.load_views(sid, [sorted(truth)[3]])[0]
    rec = frame_record(RGBDFrame(truth[sorted(truth)[3]][0].rgb, truth[sorted(truth)[3]][0].depth_m * 1.04,
                                 truth[sorted(truth)[3]][0].pose, k), models.backbone)
    np.testing.assert_allclose(np.asarray(view.kp_uv), rec.kp_uv)
    ids, poses, ks = store.cameras(sid)          # extended frame by frame in the cache ...
    fresh = SceneStore(store.root).cameras(sid)  # ... equal to reading the table anew
    np.testing.assert_array_equal(ids, fresh[0])
    np.testing.assert_allclose(poses, fresh[1])
    np.testing.assert_allclose(ks, fresh[2])


def test_frames_stored_before_pixels_were_kept_still_serve(tmp_path, demo_room, models):
    """A store written before keypoint pixels were kept: its frames load, their pixels come from
    projecting their points back, and a new frame triangulates against them."""
    store = SceneStore(tmp_path)
    sid = store.create_scene("old").id
    k = Intrinsics(*demo_room.intrinsics)
    f0 = demo_room.frames[0]
    rec = frame_record(RGBDFrame(f0.rgb, f0.depth_m, f0.pose, k), models.backbone)
    uv = rec.kp_uv
    rec.kp_uv = None
    fid = store.add_frame(sid, rec)
    old = store.load_views(sid, [fid])[0]
    assert old.kp_uv is None
    np.testing.assert_allclose(triangulate.view_pixels(old), uv, atol=1e-3)
    f2 = demo_room.frames[2]
    new = frame_record(RGBDFrame(f2.rgb, f2.depth_m, f2.pose, k), models.backbone)
    xyz, n = triangulate.triangulate(new.kp_uv, new.kp_xyz, new.kp_desc, new.pose, k, [old])
    assert n > 50 and xyz.shape == new.kp_xyz.shape


def test_neighbours_need_a_baseline_and_a_shared_view():
    pose = np.eye(4)
    near, same, close, far, turned = np.eye(4), np.eye(4), np.eye(4), np.eye(4), np.eye(4)
    near[0, 3] = 0.2
    same[0, 3] = 0.001                      # no baseline: nothing to triangulate with
    close[0, 3] = 0.05                      # a ray under 2° from ours beyond 1.4 m: a wider view's place
    far[0, 3] = 3.0
    turned[:3, :3] = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])   # looks sideways (90°)
    turned[0, 3] = 0.1
    ids = np.array([5, 6, 7, 8, 9])
    assert triangulate.neighbours(pose, ids, np.stack([near, same, close, far, turned])) == [5]


def _triangulated_share(view) -> float:
    """Share of a stored frame's keypoints whose point is not the depth-lifted one: a depth-lifted point
    projects back onto its pixel exactly, a triangulated one only to within a pixel or two."""
    u, v, _ = project_elementwise(np.asarray(view.kp_xyz, np.float64), invert_pose(view.pose), view.intrinsics)
    return float(np.mean(np.hypot(u - view.kp_uv[:, 0], v - view.kp_uv[:, 1]) > 1e-3))


def test_an_import_triangulates_its_first_frames_against_the_later_ones(tmp_path, demo_room, models):
    """An import triangulates its frames once all are stored, against both sides, so the walk's first
    frame that shares a view with another is triangulated too, as a frame registered alone is not."""
    from dataclasses import replace

    from pipeline.register import import_layout
    from scene_store.layouts import read_layout
    from scenegen.scene import write_7scenes_layout

    write_7scenes_layout(replace(demo_room, frames=demo_room.frames[0:16:2]), tmp_path / "seq")
    store = SceneStore(tmp_path / "store")
    sid = store.create_scene("imported").id
    job = import_layout(store, models.backbone, store.create_job(sid, 0), read_layout(tmp_path / "seq"),
                        Intrinsics(*demo_room.intrinsics), None, None, 10 ** 8)
    assert job.status == "done" and len(job.frame_ids) == 8, job.errors
    ids, poses, _ = store.cameras(sid)
    # the first frame that sees the same place as some other, but as none registered before it
    n = next(i for i in range(len(ids)) if triangulate.neighbours(poses[i], ids, poses)
             and not triangulate.neighbours(poses[i], ids[:i], poses[:i]))
    first = store.load_views(sid, [int(ids[n])])[0]
    assert _triangulated_share(first) > 0.15
    # the same frame registered on its own, before any other: all its points lifted from depth
    alone = SceneStore(tmp_path / "alone")
    sid2 = alone.create_scene("alone").id
    f = demo_room.frames[2 * n]
    k = Intrinsics(*demo_room.intrinsics)
    fid, _ = register(alone, models.backbone, sid2, RGBDFrame(f.rgb, f.depth_m, f.pose, k))
    assert _triangulated_share(alone.load_views(sid2, [fid])[0]) == 0.0


def test_frames_registered_in_a_batch_wait_for_the_pass_over_both_sides(tmp_path, demo_room, models):
    """An import's frames are stored as depth lifted them, and only its last pass triangulates them,
    once (``register_frames``); ``one_sided=True`` also triangulates each against the frames before it
    as it is stored, the work that pass redid."""
    from pipeline.register import register_frames, retriangulate

    store = SceneStore(tmp_path)
    k = Intrinsics(*demo_room.intrinsics)
    makers = [lambda f=f: RGBDFrame(f.rgb, f.depth_m, f.pose, k) for f in demo_room.frames[0:12:2]]
    shares = {}
    for one_sided in (False, True):
        sid = store.create_scene(f"walk-{one_sided}").id
        ids = [fid for fid, _ in register_frames(store, models.backbone, sid, makers, one_sided=one_sided)]
        shares[one_sided] = [_triangulated_share(v) for v in store.load_views(sid, ids, keypoints_only=True)]
        if not one_sided:
            assert retriangulate(store, sid, ids) > 0
            after = [_triangulated_share(v) for v in store.load_views(sid, ids, keypoints_only=True)]
    assert shares[False] == [0.0] * 6
    assert shares[True][0] == 0.0 and max(shares[True]) > 0.1       # the first had none before it
    assert max(after) > 0.1


def test_the_map_is_the_same_whichever_way_its_frames_came(tmp_path, demo_room, models):
    """Frames uploaded one by one are triangulated against the frames before them as they come, then
    refined against both sides; an import stores them as depth lifted them and triangulates them once.
    Every pass over both sides starts from the depth-lifted points, so the two end with the same map."""
    from pipeline.register import register_frames, retriangulate

    store = SceneStore(tmp_path)
    k = Intrinsics(*demo_room.intrinsics)
    frames = [RGBDFrame(f.rgb, f.depth_m, f.pose, k) for f in demo_room.frames[0:16:2]]
    uploaded = store.create_scene("uploaded").id
    up_ids = [register(store, models.backbone, uploaded, f)[0] for f in frames]
    on_arrival = [v.kp_xyz.copy() for v in store.load_views(uploaded, up_ids, keypoints_only=True)]
    retriangulate(store, uploaded, up_ids)
    imported = store.create_scene("imported").id
    im_ids = [fid for fid, _ in register_frames(store, models.backbone, imported, [lambda f=f: f for f in frames])]
    retriangulate(store, imported, im_ids[::-1], workers=2)
    up = store.load_views(uploaded, up_ids, keypoints_only=True)
    im = store.load_views(imported, im_ids, keypoints_only=True)
    assert all(np.array_equal(a.kp_xyz, b.kp_xyz) for a, b in zip(up, im))
    assert not all(np.array_equal(a, b.kp_xyz) for a, b in zip(on_arrival, up))   # the refinement moved some
    assert all(np.array_equal(a.kp_lifted, b.kp_lifted) for a, b in zip(up, im))


def _imported_walk(root, room, models, frames):
    """A store at ``root`` with one scene of the room's ``frames``, stored as an import stores them
    (depth-lifted points, before its last pass): (store, scene id, frame ids)."""
    from pipeline.register import register_frames

    store = SceneStore(root)
    sid = store.create_scene("walk").id
    k = Intrinsics(*room.intrinsics)
    makers = [lambda f=f: RGBDFrame(f.rgb, f.depth_m, f.pose, k) for f in (room.frames[i] for i in frames)]
    return store, sid, [fid for fid, _ in register_frames(store, models.backbone, sid, makers)]


def test_the_final_triangulation_on_threads_places_every_point_as_on_one(tmp_path, demo_room, models):
    """An import spreads its last step over threads (register.IMPORT_WORKERS): the frames are
    independent, so the map is the same to the bit, whatever the threads' order."""
    import shutil

    from pipeline.register import retriangulate

    store, sid, ids = _imported_walk(tmp_path / "one", demo_room, models, range(0, 20, 2))
    shutil.copytree(tmp_path / "one", tmp_path / "three")
    other = SceneStore(tmp_path / "three")
    before = [v.kp_xyz.copy() for v in store.load_views(sid, ids, keypoints_only=True)]
    n_one = retriangulate(store, sid, ids)
    n_three = retriangulate(other, sid, ids[::-1], workers=3)
    one = store.load_views(sid, ids, keypoints_only=True)
    three = other.load_views(sid, ids, keypoints_only=True)
    assert n_one == n_three > 0
    assert all(np.array_equal(a.kp_xyz, b.kp_xyz) for a, b in zip(one, three))
    assert not all(np.array_equal(a, b.kp_xyz) for a, b in zip(before, one))   # (the pass did move points)


def test_a_frame_deleted_during_the_pass_is_passed_over_and_the_others_are_refined(tmp_path, demo_room, models):
    """A client deletes a frame while the map is refined (an import's last step, or the refiner's
    batch): the pass goes on without it, as a frame and as a neighbour, and the frames after the
    DELETE get the points a pass over the map without that frame gives. Before, the deleted frame's
    read ended the pass, and the refiner dropped the rest of its batch unrefined."""
    import shutil

    from pipeline.register import retriangulate

    store, sid, ids = _imported_walk(tmp_path / "during", demo_room, models, range(0, 16, 2))
    shutil.copytree(tmp_path / "during", tmp_path / "before")
    gone, done = ids[3], []

    def deleting(fid):             # a DELETE once the first frame is done (the frame is its neighbour)
        done.append(fid)
        if len(done) == 1:
            store.delete_frame(sid, gone)

    assert retriangulate(store, sid, ids, done=deleting) > 0
    assert done == ids and gone not in [f.id for f in store.list_frames(sid)]   # each passed, it too
    without = SceneStore(tmp_path / "before")
    without.delete_frame(sid, gone)
    retriangulate(without, sid, ids)
    rest = [f for f in ids[1:] if f != gone]
    got, want = (s.load_views(sid, rest, keypoints_only=True) for s in (store, without))
    assert all(np.array_equal(a.kp_xyz, b.kp_xyz) for a, b in zip(got, want))
    assert max(_triangulated_share(v) for v in got) > 0.1


def upload(api, sid: str, room, frames) -> list[int]:
    """The room's ``frames`` POSTed one by one, as a client without an archive does; their ids."""
    import cv2

    from conftest import png_bytes

    k = dict(zip(("fx", "fy", "cx", "cy"), room.intrinsics))
    ids = []
    for i in frames:
        f = room.frames[i]
        mm = np.clip(np.round(f.depth_m * 1000.0), 0, 65535).astype(np.uint16)
        r = api.post_frame(sid, png_bytes(f.rgb), cv2.imencode(".png", mm)[1].tobytes(), f.pose, k)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    return ids


def test_frames_uploaded_one_by_one_are_refined_once_the_scene_is_quiet(tmp_path, demo_room):
    """Over HTTP: the service triangulates uploaded frames again, against their neighbours on both
    sides, once no frame has come for DSMLOC_REFINE_AFTER_S; the scene says so while it does."""
    from conftest import Api, make_client, metric_sample

    client, app = make_client(tmp_path, refine_after_s=1.0)
    with client:
        api = Api(client, tmp_path, app)
        sid = api.create_scene("uploaded")
        ids = upload(api, sid, demo_room, range(0, 16, 2))
        assert api.scene(sid)["refining"] is True
        refiner = app.state.runtime.refiner
        assert refiner.wait_idle(60)
        assert api.scene(sid)["refining"] is False
        store = app.state.runtime.store
        cams, poses, _ = store.cameras(sid)
        n = next(i for i in range(len(cams)) if triangulate.neighbours(poses[i], cams, poses)
                 and not triangulate.neighbours(poses[i], cams[:i], poses[:i]))
        assert _triangulated_share(store.load_views(sid, [int(cams[n])])[0]) > 0.15
        assert metric_sample(client.get("/metrics").text, "dsmloc_map_refined_frames_total") == len(ids)


def test_a_query_starts_the_refinement_with_the_frames_it_used(tmp_path, demo_room):
    """A client that localizes right after its last upload does not wait for the quiet: the query is
    taken to end the uploads, and the frames it retrieved are triangulated again before the others."""
    from conftest import Api, make_client, png_bytes

    client, app = make_client(tmp_path, refine_after_s=3600.0)       # the quiet alone would never come
    with client:
        api = Api(client, tmp_path, app)
        sid = api.create_scene("uploaded")
        ids = upload(api, sid, demo_room, range(0, 24, 2))
        store = app.state.runtime.store
        written, replace = [], store.replace_keypoints
        store.replace_keypoints = lambda s, f, xyz: (written.append(f), replace(s, f, xyz))[1]
        k = dict(zip(("fx", "fy", "cx", "cy"), demo_room.intrinsics))
        r = api.localize(sid, png_bytes(demo_room.frames[21].rgb), k, method="top1")
        assert r.status_code == 200, r.text
        used = [f["frame_id"] for f in r.json()["retrieved_frames"]]
        assert sorted(used) != ids[:len(used)]            # (ids order alone would not pass what follows)
        api.settle(sid, timeout_s=60)
        assert sorted(written) == sorted(set(written)) and set(written) <= set(ids)
        first = [f for f in written if f in used]
        assert first and written[:len(first)] == first    # the query's frames first, then the rest
        assert len(written) > len(first)


@pytest.mark.parametrize("wait_s", [30.0, 0.0])
def test_a_query_right_after_the_uploads_answers_as_on_the_settled_map(tmp_path, demo_room, wait_s):
    """A query on a map still being refined waits for the frames it chose (DSMLOC_REFINE_WAIT_S), and
    its pose is then the one the settled map gives, to the bit; the wait shows in its timings. Without
    the wait (0) the same query, on frames triangulated against the frames before them alone, gives
    another pose: what the wait is for."""
    from conftest import Api, make_client, png_bytes

    client, app = make_client(tmp_path, refine_after_s=3600.0, refine_wait_s=wait_s)   # no quiet: the query
    k = dict(zip(("fx", "fy", "cx", "cy"), demo_room.intrinsics))
    query = png_bytes(demo_room.frames[21].rgb)
    with client:
        api = Api(client, tmp_path, app)
        sid = api.create_scene("uploaded")
        upload(api, sid, demo_room, range(0, 24, 2))
        first = api.localize(sid, query, k, method="sparse").json()
        used = [f["frame_id"] for f in first["retrieved_frames"]]
        if wait_s:                          # answered once its frames were refined, the rest maybe not yet
            assert "settle" in first["timings_ms"] and not app.state.runtime.store.queued_frames(sid, used)
        else:
            assert "settle" not in first["timings_ms"]
        api.settle(sid, timeout_s=60)
        settled = api.localize(sid, query, k, method="sparse").json()
        assert "settle" not in settled["timings_ms"]
    assert first["localized"] and settled["localized"]
    assert (first["pose"]["camera_to_world"] == settled["pose"]["camera_to_world"]) == bool(wait_s)


def test_a_frame_uploaded_after_the_refinement_has_its_neighbours_refined_again(tmp_path, demo_room):
    """Uploads after a query has started the refinement (a robot mapping while others localize): the
    frames a new one neighbours are queued again, so they are refined with it as well."""
    from conftest import Api, make_client, png_bytes

    client, app = make_client(tmp_path, refine_after_s=3600.0)
    k = dict(zip(("fx", "fy", "cx", "cy"), demo_room.intrinsics))
    with client:
        api = Api(client, tmp_path, app)
        sid = api.create_scene("mapping")
        first = upload(api, sid, demo_room, range(0, 12, 2))
        assert api.localize(sid, png_bytes(demo_room.frames[5].rgb), k, method="top1").status_code == 200
        api.settle(sid, timeout_s=60)
        store = app.state.runtime.store
        written, replace = [], store.replace_keypoints
        store.replace_keypoints = lambda s, f, xyz: (written.append(f), replace(s, f, xyz))[1]
        (later,) = upload(api, sid, demo_room, [11])
        assert api.scene(sid)["refining"] is True
        assert api.localize(sid, png_bytes(demo_room.frames[9].rgb), k, method="top1").status_code == 200
        api.settle(sid, timeout_s=60)
        ids, poses, _ = store.cameras(sid)
        near = triangulate.neighbours(poses[list(ids).index(later)], ids, poses)
        assert near and set(written) <= {later, *near} <= {later, *first}
        assert set(written) & set(first)                  # earlier frames, refined again with the new one


def test_a_frame_refined_elsewhere_meanwhile_is_queued_again_when_the_older_result_lands(tmp_path):
    """Two processes on one store, uploads still coming: a frame re-queued while process a refines
    it is claimed, refined with the new neighbour and finished by process b; a's older points then
    land, and the frame is queued once more so that the last refinement has every neighbour."""
    from service.refiner import MapRefiner
    from test_store import record

    a, b = SceneStore(tmp_path), SceneStore(tmp_path)
    sid = a.create_scene("two processes").id
    f, g = (a.add_frame(sid, record(np.random.default_rng(i), f"f{i}")) for i in range(2))
    refiner = MapRefiner(a, quiet_s=3600.0)
    refiner.shutdown()                                 # its loop stopped: the steps below are ours
    a.queue_refinement(sid, [f, g])
    assert a.claim_refinement(refiner.owner, 0, 60) == (sid, [f, g])
    b.queue_refinement(sid, [f])                       # a neighbour of f uploaded through b
    assert b.claim_refinement("b", 0, 60) == (sid, [f])
    b.finish_refinement("b", [f])
    refiner._refined(sid, g)                           # g: still a's, finished
    assert b.claim_refinement("b", 0, 60) is None
    refiner._refined(sid, f)                           # f: a's result is older than b's
    assert b.claim_refinement("b", 0, 60) == (sid, [f])


def test_a_query_waits_for_frames_any_process_is_refining_and_asks_for_them_first(tmp_path):
    """MapRefiner.settle: a frame another process holds (its lease running) is asked for through the
    store, so that its holder refines it first, and waited for up to the cap (this holder never ends
    it); the same frame given back (free) is claimed by this process's idle loop, refined first, and
    waited for until it leaves the queue; nothing queued, no wait."""
    import time

    from service.refiner import MapRefiner
    from test_store import record

    store = SceneStore(tmp_path)
    sid = store.create_scene("two processes").id
    fid = store.add_frame(sid, record(np.random.default_rng(0), "f"))
    refiner = MapRefiner(store, quiet_s=3600.0)       # its loop idle: no scene is ever quiet enough
    try:
        store.queue_refinement(sid, [fid])
        assert store.claim_refinement("another process", 0, 60) == (sid, [fid])
        t0 = time.monotonic()
        assert refiner.settle(sid, [fid], timeout_s=0.3) is True
        assert time.monotonic() - t0 >= 0.3 and store.queued_frames(sid, [fid]) == {fid: "another process"}
        assert store.asked_refinement("another process", sid) == [fid]
        store.release_refinement("another process", [fid])
        assert store.queued_frames(sid, [fid]) == {fid: None}
        assert refiner.settle(sid, [fid], timeout_s=30) is True
        assert store.queued_frames(sid, [fid]) == {}
        assert refiner.settle(sid, [fid], timeout_s=30) is False          # nothing queued: no wait
    finally:
        refiner.shutdown()


def test_a_query_on_one_process_has_the_frame_another_is_refining_done_first_and_waits(tmp_path):
    """Two processes on one store (two replicas of a cluster): a claims the scene's queue and works
    through it; a query on b asks for its frame through the store, a refines that one next, ahead of
    its own order, and b waits for it, not for the rest. So b answers on the settled frames, as a
    query on a would."""
    import time

    from service.refiner import MapRefiner
    from test_store import record

    class Slow(MapRefiner):          # a frame takes 0.4 s here, so that a's queue outlasts the query
        def _refined(self, scene_id, frame_id):
            time.sleep(0.4)
            super()._refined(scene_id, frame_id)

    sa, sb = SceneStore(tmp_path), SceneStore(tmp_path)
    sid = sa.create_scene("two replicas").id
    rng = np.random.default_rng(0)
    ids = [sa.add_frame(sid, record(rng, f"f{i}")) for i in range(8)]
    a, b = Slow(sa, quiet_s=0.05), MapRefiner(sb, quiet_s=3600.0)
    try:
        sa.queue_refinement(sid, ids)
        deadline = time.monotonic() + 30
        while set(sb.queued_frames(sid, ids).values()) != {a.owner}:        # a holds every frame
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert b.settle(sid, [ids[-1]], timeout_s=30) is True
        left = sb.queued_frames(sid, ids)
        assert ids[-1] not in left and len(left) >= len(ids) - 3, left     # the asked one, then a's order
    finally:
        a.shutdown()
        b.shutdown()


def test_a_query_waiting_for_its_frames_gives_its_place_back_meanwhile(tmp_path):
    """The route passes its Gate's ``aside`` to MapRefiner.settle: while a query waits on frames
    another process refines, a request behind it computes (one place here), and the waiting query
    takes a place again once its frames are done."""
    import threading
    import time

    from service.limits import Gate
    from service.refiner import MapRefiner
    from test_store import record

    store = SceneStore(tmp_path)
    sid = store.create_scene("one place").id
    fid = store.add_frame(sid, record(np.random.default_rng(0), "f"))
    refiner, gate = MapRefiner(store, quiet_s=3600.0), Gate(concurrency=1, queue=1, wait_s=10)
    waited = []

    def query():
        with gate.turn():
            waited.append(refiner.settle(sid, [fid], timeout_s=60, aside=gate.aside))

    try:
        store.queue_refinement(sid, [fid])
        assert store.claim_refinement("another process", 0, 60) == (sid, [fid])
        first = threading.Thread(target=query)
        first.start()
        deadline = time.monotonic() + 30
        while not store.asked_refinement("another process", sid):       # it is waiting now
            assert first.is_alive() and time.monotonic() < deadline
            time.sleep(0.01)
        with gate.turn():                  # the next request's turn (Busy after 10 s without one)
            assert first.is_alive() and waited == []
        assert store.finish_refinement("another process", [fid]) == 1    # its frame refined elsewhere
        first.join(30)
        assert waited == [True] and gate.occupied == 0
    finally:
        refiner.shutdown()


def test_frames_left_unrefined_by_one_process_are_refined_by_another(tmp_path, demo_room):
    """The refinement queue is the store's: a second worker on the same data says ``refining`` for
    frames the first one took, and refines them, here while the first one (which would wait an hour
    of quiet) is still up, and after it has stopped."""
    from conftest import Api, make_client, metric_sample

    first, first_app = make_client(tmp_path, refine_after_s=3600.0)
    with first:
        a = Api(first, tmp_path, first_app)
        sid = a.create_scene("uploaded")
        ids = upload(a, sid, demo_room, range(0, 16, 2))
        second, second_app = make_client(tmp_path, refine_after_s=0.2)
        with second:
            b = Api(second, tmp_path, second_app)
            assert [s["refining"] for s in second.get("/v1/scenes").json()] == [True]
            b.settle(sid, timeout_s=60)
            assert a.scene(sid)["refining"] is False                  # the first worker sees it too
            assert metric_sample(second.get("/metrics").text, "dsmloc_map_refined_frames_total") == len(ids)
            assert metric_sample(first.get("/metrics").text, "dsmloc_map_refined_frames_total", 0) == 0
        (new,) = upload(a, sid, demo_room, [16])
        assert a.scene(sid)["refining"] is True
    again, again_app = make_client(tmp_path, refine_after_s=0.2)      # the first worker has stopped
    with again:
        Api(again, tmp_path, again_app).settle(sid, timeout_s=60)
        cams, poses, _ = again_app.state.runtime.store.cameras(sid)   # the new frame and those it neighbours
        near = triangulate.neighbours(poses[list(cams).index(new)], cams, poses)
        assert metric_sample(again.get("/metrics").text, "dsmloc_map_refined_frames_total") == 1 + len(near)
