"""The numpy correlation / top-K stage on constructed cases with known answers, and on real frames."""
import numpy as np
import pytest

from pipeline import correlation
from pipeline.camera import invert_pose
from pipeline.correlation import coarse_volume, fine_volume, select_top_k, upsample
from pipeline.features import as_float32


def test_top_k_sorts_and_drops_duplicates():
    corr = np.array([[0.1, 0.9, 0.5, 0.8, -np.inf, 0.7]], np.float32)
    keys = np.array([10, 20, 30, 20, 40, 50])          # candidate 3 is the same 3D pixel as candidate 1
    idx, valid = select_top_k(corr, keys, k=5)
    assert idx[0, :4].tolist() == [1, 5, 2, 0]          # 0.9, 0.7, 0.5, 0.1; 0.8 dropped as duplicate
    assert valid[0].tolist() == [True, True, True, True, False]


def test_top_k_unsorted_ablation_keeps_the_same_set_in_storage_order():
    corr = np.array([[0.1, 0.9, -np.inf, 0.8, 0.5]], np.float32)
    idx, valid = select_top_k(corr, np.arange(5), k=3, sort=False)
    assert idx[0].tolist() == [1, 3, 4] and valid[0].all()


def test_top_k_pads_tiny_scenes():
    idx, valid = select_top_k(np.array([[0.3, 0.2]], np.float32), np.arange(2), k=4)
    assert valid[0].tolist() == [True, True, False, False]


def test_query_equal_to_a_scene_frame_matches_itself(icl_views):
    """A query that *is* the first retrieved frame must find its own cells first (cosine 1)."""
    _, views = icl_views
    v = views[0]
    query = [np.asarray(f, np.float32) for f in v.feats]
    w2r = invert_pose(v.pose)
    vol = coarse_volume(query[0], views, w2r)
    own = np.isfinite(v.xyz[0][..., 0])
    assert np.allclose(vol.corr[own][:, 0], 1.0, atol=2e-3)
    est = (vol.norm.mean + vol.norm.scale * vol.coords[..., 0, :]).astype(np.float32)
    truth0 = (v.xyz[0] @ w2r[:3, :3].T + w2r[:3, 3])
    assert np.median(np.linalg.norm(est[own] - truth0[own], axis=-1)) < 1e-3
    est = np.where(own[..., None], est, truth0).astype(np.float32)
    est = np.nan_to_num(est)
    fine = fine_volume(query[1], views, w2r, 1, est)
    own1 = np.isfinite(v.xyz[1][..., 0]) & np.repeat(np.repeat(own, 2, 0), 2, 1)
    est1 = upsample(est) + fine.norm.rel_scale * fine.coords[..., 0, :]
    truth1 = v.xyz[1] @ w2r[:3, :3].T + w2r[:3, 3]
    assert np.median(np.linalg.norm(est1[own1] - truth1[own1], axis=-1)) < 1e-3
    assert fine.valid[..., 0][own1].mean() > 0.95


# --------------------------------------------------------------------------------------------------
# The vectorised stage against a straightforward reference, one query cell at a time, on random data
# --------------------------------------------------------------------------------------------------
from pipeline.camera import Intrinsics, project_elementwise, transform, transform_elementwise  # noqa: E402
from pipeline.correlation import (_PRESELECT, SceneView, _pixel_keys, level_intrinsics,  # noqa: E402
                                  normaliser)
from pipeline.features import STRIDES  # noqa: E402


def _random_scene(rng, n_views=3, levels=2):
    """Views of a bumpy surface about 2 m ahead, from nearby poses (the last one a near repeat of the
    first, so that candidates share reference pixels); random unit features (float16, as stored), some
    cells without depth; a query pyramid of random unit features."""
    k = Intrinsics(520.0, 520.0, 319.5, 239.5)
    views = []
    for i in range(n_views):
        a = rng.normal(0, 0.05 if i < n_views - 1 else 0.0, 3)
        rot = np.array([[1, -a[2], a[1]], [a[2], 1, -a[0]], [-a[1], a[0], 1]])
        u_, _, vt = np.linalg.svd(rot)
        pose = np.eye(4)
        pose[:3, :3] = u_ @ vt
        # the last frame nearly repeats the first: its points fall on the same reference pixels
        pose[:3, 3] = rng.normal(0, 0.1, 3) if i < n_views - 1 else views[0].pose[:3, 3] + 0.002
        feats, xyz = [], []
        for lv in range(levels):
            s = STRIDES[lv]
            h, w = 480 // s, 640 // s
            kl = level_intrinsics(k, lv)
            uu, vv = np.meshgrid(np.arange(w), np.arange(h))
            z = 2.0 + 0.3 * np.sin(uu / 3.0) + rng.normal(0, 0.01, (h, w))
            cam = np.stack([(uu - kl.cx) / kl.fx * z, (vv - kl.cy) / kl.fy * z, z], -1)
            pts = transform(cam, pose)
            pts[rng.random((h, w)) < 0.1] = np.nan
            f = rng.normal(size=(h, w, 64))
            feats.append((f / np.linalg.norm(f, axis=-1, keepdims=True)).astype(np.float16))
            xyz.append(pts.astype(np.float32))
        views.append(SceneView(feats, xyz, pose, k, i))
    query = []
    for lv in range(levels):
        s = STRIDES[lv]
        f = rng.normal(size=(480 // s, 640 // s, 64))
        query.append((f / np.linalg.norm(f, axis=-1, keepdims=True)).astype(np.float32))
    return query, views


DROPPED = []      # how many finite candidates the reference dropped as duplicates (the case must have some)


def _reference_pick(corr, keys, k):
    """The definition: the _PRESELECT*k best (ties: lowest column), best first, each key's first only."""
    t = min(len(corr), _PRESELECT * k)
    order = sorted(range(len(corr)), key=lambda j: (-corr[j], j))[:t]
    out, seen = [], set()
    for j in order:
        if np.isfinite(corr[j]) and keys[j] not in seen:
            out.append(j)
        elif np.isfinite(corr[j]) and len(out) < k:
            DROPPED.append(j)
        seen.add(keys[j])
    return out[:k]


def _reference_volume(query, views, w2r, level, prev_ref, window, k):
    """(corr, coords, valid) per query cell, by loops: level 0 against every scene cell with depth,
    finer levels against the window around the projection of the parent's estimate in each frame."""
    h, w, c = query.shape
    ksc = level_intrinsics(views[0].intrinsics, level)
    norm = normaliser(views, level, w2r)
    corr_out = np.zeros((h, w, k), np.float32)
    coords_out = np.zeros((h, w, k, 3), np.float32)
    valid_out = np.zeros((h, w, k), bool)
    feats = [np.asarray(v.feats[level], np.float32) for v in views]
    r = window // 2
    for y in range(h):
        for x in range(w):
            cand_f, cand_x = [], []
            if level == 0:
                for n, v in enumerate(views):
                    ok = np.isfinite(v.xyz[0][..., 0]).reshape(-1)
                    cand_f.append(feats[n].reshape(-1, c)[ok])
                    cand_x.append(v.xyz[0].reshape(-1, 3)[ok])
                cand_f, cand_x = np.concatenate(cand_f), np.concatenate(cand_x)
                corr = cand_f @ query[y, x]
            else:
                prev = prev_ref[y // 2, x // 2]
                pw = np.stack(transform_elementwise(prev[None], invert_pose(w2r)), -1)
                corr, xs = [], []
                for n, v in enumerate(views):
                    hs, ws = v.xyz[level].shape[:2]
                    u, vv, front = project_elementwise(pw, invert_pose(v.pose), level_intrinsics(v.intrinsics, level))
                    cu, cv = int(np.rint(u[0])), int(np.rint(vv[0]))
                    for dy in range(-r, r + 1):
                        for dx in range(-r, r + 1):
                            iy, ix = cv + dy, cu + dx
                            if front[0] and 0 <= iy < hs and 0 <= ix < ws and np.isfinite(v.xyz[level][iy, ix, 0]):
                                corr.append(float(feats[n][iy, ix] @ query[y, x]))
                                xs.append(v.xyz[level][iy, ix])
                            else:
                                corr.append(-np.inf)
                                xs.append(np.full(3, np.nan, np.float32))
                corr, cand_x = np.array(corr, np.float32), np.array(xs, np.float32)
            keys = _pixel_keys(cand_x, w2r, ksc)
            keys = [int(kk) if np.isfinite(cc) else -1 - j for j, (kk, cc) in enumerate(zip(keys, corr))]
            pick = _reference_pick(corr, keys, k)
            ref = transform(cand_x[pick], w2r)
            rel = (ref - norm.mean) / norm.scale if level == 0 else (ref - prev_ref[y // 2, x // 2]) / norm.rel_scale
            corr_out[y, x, :len(pick)] = corr[pick]
            coords_out[y, x, :len(pick)] = rel
            valid_out[y, x, :len(pick)] = True
    return corr_out, coords_out, valid_out


@pytest.mark.parametrize("window", [7, 5])
def test_volumes_match_a_reference_one_cell_at_a_time(window, monkeypatch):
    rng = np.random.default_rng(13)
    query, views = _random_scene(rng)
    w2r = invert_pose(views[0].pose)
    a = coarse_volume(query[0], views, w2r)
    corr, coords, valid = _reference_volume(query[0], views, w2r, 0, None, window, 16)
    assert np.array_equal(a.valid, valid) and valid.all()
    assert np.allclose(a.corr, corr, atol=1e-6)
    assert np.allclose(a.coords, coords, atol=1e-5)
    est = (a.norm.mean + a.norm.scale * a.coords[..., 0, :]).astype(np.float32)
    DROPPED.clear()
    corr, coords, valid = _reference_volume(query[1], views, w2r, 1, est, window, 16)
    first = None
    # the windows gathered a chunk of coarse cells at a time: one cell, chunks that end mid-block, one chunk
    for threads, chunk in [(1, correlation.GATHER_CHUNK), (2, correlation.GATHER_CHUNK), (1, 1), (2, 7), (1, 10 ** 6)]:
        monkeypatch.setattr(correlation, "GATHER_CHUNK", chunk)
        b = fine_volume(query[1], views, w2r, 1, est, window=window, threads=threads)
        assert np.array_equal(b.valid, valid)
        assert np.allclose(b.corr, corr, atol=1e-6)
        assert np.allclose(b.coords[valid], coords[valid], atol=1e-5)
        assert not b.coords[~valid].any() and not b.corr[~valid].any()
        first = b if first is None else first
        assert np.array_equal(b.corr, first.corr) and np.array_equal(b.coords, first.coords)   # to the bit
    assert len(DROPPED) > 100               # the de-duplication was exercised


def test_top_k_ties_go_to_the_lowest_column_and_dedup_keeps_the_best():
    corr = np.array([[0.5, 0.9, 0.5, 0.5, 0.9, -np.inf, 0.1]], np.float32)
    keys = np.array([1, 2, 3, 4, 2, 5, 6])
    sel, valid = select_top_k(corr, keys, k=2)          # t = 6: one of the three 0.5s is left out
    assert sel[0].tolist() == [1, 0] and valid[0].all()
    sel, valid = select_top_k(corr, keys, k=3)          # candidate 4 (0.9) repeats key 2: dropped
    assert sel[0, :3].tolist() == [1, 0, 2] and valid[0].all()
    rng = np.random.default_rng(0)
    for _ in range(20):                                 # random rows with ties and duplicate keys
        c = rng.integers(0, 6, (5, 40)).astype(np.float32) / 5
        c[rng.random(c.shape) < 0.2] = -np.inf
        kk = rng.integers(0, 12, (5, 40))
        sel, valid = select_top_k(c, kk, k=4)
        for row in range(5):
            ref = _reference_pick(c[row], list(kk[row]), 4)
            assert sel[row, :len(ref)].tolist() == ref and valid[row].sum() == len(ref)


@pytest.mark.parametrize("shape", [(1024, 64), (16, 64, 64), (65536,), (4, 16, 1024)])
def test_stored_features_convert_to_float32_to_the_bit(shape):
    every = np.arange(65536, dtype=np.uint16).view(np.float16).reshape(shape)   # every float16 value
    out = as_float32(every)
    assert out.dtype == np.float32 and out.shape == shape
    ref = every.astype(np.float32)
    value = ~np.isnan(ref)                  # -0, subnormals and infinities included
    assert np.array_equal(out.view(np.uint32)[value], ref.view(np.uint32)[value])
    assert np.isnan(out[~value]).all()      # a NaN stays one (a signalling NaN comes back quiet)
    same = np.ones((3, 64), np.float32)
    assert as_float32(same) is same
    assert as_float32(np.zeros((0, 64), np.float16)).dtype == np.float32
