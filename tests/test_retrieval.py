"""Co-visibility retrieval: the geometry on a constructed rig, the store's camera table, and the
pipeline choosing the frames that see the query on real data."""
from dataclasses import replace

import numpy as np
import pytest

from pipeline.camera import Intrinsics
from pipeline.features import l2_normalise, vlad
from pipeline.frames import decode_image
from pipeline.localize import prepare
from pipeline.methods import method_config
from pipeline.retrieval import MAX_POINTS, covisible, subsample
from scene_store.store import SceneStore
from tests.test_store import record

K = np.array([500.0, 500.0, 319.5, 239.5])


def test_vlad_is_the_residual_sum_per_word_normalised():
    """The run-sum VLAD against its definition: per word, the sum of its descriptors' residuals; then
    intra-normalised, signed square root, L2. Two words get no descriptor at all (their block stays 0)."""
    rng = np.random.default_rng(7)
    codebook = l2_normalise(rng.normal(size=(16, 8)).astype(np.float32))
    desc = l2_normalise(rng.normal(size=(500, 8)).astype(np.float32))
    desc = desc[np.argmax(desc @ codebook.T, axis=1) >= 2]          # words 0 and 1 left empty
    assign = np.argmax(desc @ codebook.T, axis=1)
    sums = np.zeros_like(codebook)
    for i, word in enumerate(assign):
        sums[word] += desc[i] - codebook[word]
    expected = l2_normalise(sums, axis=1).reshape(-1)
    expected = l2_normalise(np.sign(expected) * np.sqrt(np.abs(expected)))
    got = vlad(desc, codebook)
    assert got.dtype == np.float32 and got.shape == (16 * 8,)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert not got[:16].any()


def look_at(centre, target=(0.0, 0.0, 0.0)):
    """Camera-to-world pose (OpenCV axes) at ``centre`` looking at ``target``, world z up."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = centre
    return pose


def ring(angles_deg, radius):
    return np.stack([look_at(np.array([radius * np.cos(np.radians(a)), radius * np.sin(np.radians(a)), 0.0]))
                     for a in angles_deg])


def test_frames_ranked_by_shared_view_and_bounded_by_angle_and_scale():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.2, 0.2, (400, 3))                       # a small object at the origin
    angles = [0, 10, 20, 25, 40, 90, 180]
    poses = np.concatenate([ring(angles, 2.0), ring([5], 4.0)])       # plus one at twice the distance
    away = look_at(np.array([2.0, 0.0, 0.0]), target=(4.0, 0.0, 0.0))  # same place, looking away
    poses = np.concatenate([poses, away[None]])
    ids = np.arange(100, 100 + len(poses))
    ks = np.tile(K, (len(poses), 1))
    hits = covisible(ids, poses, ks, points, centre=np.array([2.0, 0.0, 0.0]), n=10)
    got = [fid for fid, _ in hits]
    # 0, 10, 20, 25 degrees see the object under less than 30 degrees; 40, 90, 180 do not; the far
    # camera (distance ratio 2) and the one looking away see nothing usable
    assert got[:4] == [100, 101, 102, 103]
    assert set(got) == {100, 101, 102, 103}
    shares = [s for _, s in hits]
    assert shares[0] == pytest.approx(1.0) and all(0 < s <= 1 for s in shares)
    assert covisible(ids, poses, ks, points, np.array([2.0, 0.0, 0.0]), n=2) == hits[:2]


def test_the_nearer_viewpoint_wins_when_both_frames_see_everything():
    """A frame from 1.4x the distance sees the whole object, as one from the query's distance 12
    degrees around does: the share alone ties them, the soft rule prefers the view more like the
    query's (the kitchen's second pass was matched to frames a metre behind it)."""
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.2, 0.2, (400, 3))
    behind, around = look_at(np.array([2.8, 0.0, 0.0])), ring([12], 2.0)[0]
    poses = np.stack([behind, around])
    ks = np.tile(K, (2, 1))
    hard = covisible(np.array([1, 2]), poses, ks, points, np.array([2.0, 0.0, 0.0]), n=2, soft=False)
    soft = covisible(np.array([1, 2]), poses, ks, points, np.array([2.0, 0.0, 0.0]), n=2)
    assert [s for _, s in hard] == [pytest.approx(1.0), pytest.approx(1.0)] and hard[0][0] == 1
    assert soft[0][0] == 2 and soft[0][1] > 0.5 > soft[1][1] > 0


def test_cover_adds_the_frame_that_sees_what_the_first_ones_miss():
    """Three near-twin frames see the left half of the query's view, one frame a little further back
    sees the right half: ranked by share the twins fill the first places; chosen to cover, the second
    frame is the one that sees the other half, and the twins follow."""
    rng = np.random.default_rng(2)
    left = rng.uniform(-0.05, 0.05, (200, 3)) + [0.0, 0.4, 0.0]
    right = rng.uniform(-0.05, 0.05, (200, 3)) + [0.0, -0.4, 0.0]
    points = np.concatenate([left, right])
    twins = [look_at(np.array([1.0, 0.1 + d, 0.0]), target=(0.0, 0.4, 0.0)) for d in (0.0, 0.02, 0.04)]
    other = look_at(np.array([1.2, -0.1, 0.0]), target=(0.0, -0.4, 0.0))
    poses, ids = np.stack(twins + [other]), np.array([1, 2, 3, 4])
    ks, centre = np.tile(K, (4, 1)), np.array([1.0, 0.0, 0.0])
    ranked = covisible(ids, poses, ks, points, centre, n=4)
    assert [f for f, _ in ranked] == [1, 2, 3, 4]
    covered = covisible(ids, poses, ks, points, centre, n=4, cover=True)
    assert [f for f, _ in covered] == [1, 4, 2, 3]
    assert dict(covered) == pytest.approx(dict(ranked))      # the same shares, another order
    assert covisible(ids, poses, ks, points, centre, n=2, cover=True) == covered[:2]


def test_no_points_or_no_frames_give_nothing():
    poses = ring([0], 2.0)
    assert covisible(np.array([1]), poses, K[None], np.zeros((0, 3)), np.zeros(3), 5) == []
    assert covisible(np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 4)), np.ones((3, 3)), np.zeros(3), 5) == []


def test_subsample_is_even_and_bounded():
    pts = np.arange(3000 * 3, dtype=float).reshape(-1, 3)
    sub = subsample(pts)
    assert sub.shape == (MAX_POINTS, 3) and sub.dtype == np.float32
    np.testing.assert_array_equal(sub[0], pts[0])
    np.testing.assert_array_equal(sub[-1], pts[-1])
    np.testing.assert_array_equal(subsample(pts[:10]), pts[:10])


def test_store_camera_table_follows_the_scene(tmp_path):
    rng = np.random.default_rng(1)
    store = SceneStore(tmp_path)
    sid = store.create_scene("s").id
    rec = record(rng, "a")
    rec.pose = look_at(np.array([1.0, 2.0, 0.5]))
    a = store.add_frame(sid, rec)
    ids, poses, ks = store.cameras(sid)
    assert ids.tolist() == [a]
    np.testing.assert_allclose(poses[0], rec.pose, atol=1e-12)
    np.testing.assert_allclose(ks[0], [500, 500, 319.5, 239.5])
    b = store.add_frame(sid, record(rng, "b"))
    assert store.cameras(sid)[0].tolist() == [a, b]                  # the cache follows the version
    store.delete_frame(sid, a)
    assert store.cameras(sid)[0].tolist() == [b]
    assert SceneStore(tmp_path).cameras(sid)[0].tolist() == [b]       # and another process sees it


@pytest.mark.parametrize("q", [45, 99])
def test_dsm_matches_against_the_frames_that_see_the_query(api, icl, q):
    """ICL frames every 6th are registered; the co-visible frames of a query are its neighbours in the
    walk, whatever appearance retrieval ranked first."""
    r = api.localize(api.icl_scene, icl.image(q), icl.K, method="dsm")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["localized"] and body["retrieval"] == "covisible"
    by_id = {fid: i for i, fid in api.icl_ids.items()}
    first = by_id[body["retrieved_frames"][0]["frame_id"]]
    assert abs(first - q) <= 12, (q, first)
    assert "covisible_retrieval" in body["timings_ms"]


def test_dsm_keeps_the_best_appearance_frames_beside_the_co_visible_ones(api, icl):
    """Of ``dsm``'s 5 frames, the first 3 are the co-visible ranking's and the last 2 the best of the
    appearance ranking's that those 3 do not hold (``covisible_keep``), so that a first estimate gone
    astray cannot take every frame with it."""
    rt = api.app.state.runtime
    conf = method_config("dsm", rt.models)
    assert conf.covisible_keep == 2 and conf.retrieve == 5
    changed = 0
    for q in (45, 99, 150, 200):
        rgb, k = decode_image(icl.image(q)), Intrinsics(**icl.K)
        both = prepare(rgb, k, rt.store, api.icl_scene, rt.models, conf)
        co = [f for f, _ in prepare(rgb, k, rt.store, api.icl_scene, rt.models, replace(conf, covisible_keep=0)).retrieved]
        look = [f for f, _ in prepare(rgb, k, rt.store, api.icl_scene, rt.models, replace(conf, covisible=False)).retrieved]
        ids = [f for f, _ in both.retrieved]
        assert both.extra["retrieval"] == "covisible"
        assert ids[:3] == co[:3] and ids[3:] == [f for f in look if f not in co[:3]][:2], (q, ids, co, look)
        assert [v.frame_id for v in both.views] == ids
        changed += ids != co
    assert changed, "appearance retrieval added no frame the co-visible ranking lacked on any query"
