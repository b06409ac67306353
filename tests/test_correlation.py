"""The numpy correlation / top-K stage on constructed cases with known answers, and on real frames."""
import numpy as np

from pipeline.camera import invert_pose
from pipeline.correlation import coarse_volume, fine_volume, select_top_k, upsample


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
