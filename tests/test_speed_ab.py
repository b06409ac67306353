"""evaluation.speed_ab: the baseline revision's dense stage loads beside this tree's, and the table."""
import numpy as np
import pytest

from evaluation.speed_ab import baseline_regress, format_ab
from pipeline.dense import DenseConfig, regress


def test_a_baseline_of_this_tree_computes_what_this_tree_does(icl_views):
    pyr, views = icl_views
    conf = DenseConfig(learned=False)
    old = baseline_regress("HEAD")(pyr, views, conf, None)
    new = regress(pyr, views, conf, None)
    assert old is not new and type(old).__module__ == "baseline_dense"
    assert np.allclose(old.coords_world, new.coords_world, equal_nan=True, atol=1e-5)


def test_ab_table_rows_and_ratios():
    med = {"before|sparse": {"backbone": 60.0, "matching": 200.0, "query": 300.0},
           "after|sparse": {"backbone": 30.0, "matching": 200.0, "query": 250.0},
           "before|dsm": {"backbone": 60.0, "correlation": 300.0, "query": 600.0},
           "after|dsm": {"backbone": 30.0, "correlation": 100.0, "query": 200.0}}
    text = format_ab(med, ["sparse", "dsm"])
    assert "| backbone | 60 | 30 | 2.00x | 60 | 30 | 2.00x |" in text
    assert "| correlation | - | - | - | 300 | 100 | 3.00x |" in text
    assert "before: dsm/sparse 2.00" in text and "after: dsm/sparse 0.80" in text
    med.update({"same|sparse": 1.0, "same|dsm": 0.5, "close|sparse": 1.0, "close|dsm": 1.0})
    text = format_ab(med, ["sparse", "dsm"])
    assert "same pose in both arms, to the bit: sparse 100 %, dsm 50 %" in text
    assert "within 1 nm: sparse 100 %, dsm 100 %" in text
    med.update({"paired|sparse": 0.25, "paired|dsm": -10.0})
    assert "the median of the paired differences: sparse +0.2 ms, dsm -10.0 ms" in format_ab(med, ["sparse", "dsm"])


def test_the_paired_difference_is_the_median_of_each_querys_two_arms():
    from evaluation.speed_ab import paired_difference

    before = [{"query": q} for q in (100.0, 200.0, 150.0)]      # the machine slowed down mid-run
    after = [{"query": q} for q in (95.0, 190.0, 149.0)]
    assert paired_difference(before, after) == -5.0


def test_poses_a_rounding_apart_count_as_close_not_the_same():
    from evaluation.speed_ab import CLOSE, _same

    a = np.eye(4)
    b = a.copy()
    b[0, 3] += 3e-15
    assert not _same(a, b) and _same(a, b, CLOSE) and _same(a, a) and _same(None, None)
    b[0, 3] += 1e-6
    assert not _same(a, b, CLOSE) and not _same(a, None, CLOSE)


def test_the_baseline_arm_can_take_the_disc_matching_and_the_store_connections_too(tmp_path):
    """``--baseline-sparse`` / ``--baseline-store`` / ``--baseline-pose`` / ``--baseline-refine``: that revision's functions, working
    on this tree's objects (HEAD here, so the same matches and the same rows); the baseline's pose steps
    reach this tree's modules (``from . import``) and the baseline's dense stage."""
    from evaluation.speed_ab import baseline_swaps
    from pipeline import localize, sparse
    from scene_store.embedded import SqliteMetadata

    swaps = baseline_swaps("HEAD", {"sparse", "store", "pose", "refine"})
    assert [(owner, attr) for owner, attr, _ in swaps] == [
        (localize, "regress"), (sparse, "disc_matches"), (sparse, "pairs_within"), (sparse, "ProjectionMatcher"),
        (SqliteMetadata, "_db"), (localize, "_dense_pose"), (localize, "refine"), (localize, "posed_map")]
    assert all(value is not getattr(owner, attr)
               and getattr(value, "__module__", getattr(value, "__name__", "")).startswith("baseline_")
               for owner, attr, value in swaps)
    # the baseline's refinement and rematch, where localize calls them, on the baseline's correlation helpers
    assert callable(swaps[6][2].correspondences) and callable(swaps[7][2].rematch)
    assert swaps[6][2].window_cells.__module__ == "baseline_correlation"
    rng = np.random.default_rng(3)
    q_xy, s_uv = rng.uniform(0, 100, (200, 2)), rng.uniform(0, 100, (300, 2))
    q_desc, s_desc = (rng.integers(0, 60, (n, 128)).astype(np.uint8) for n in (200, 300))
    disc = swaps[1][2]
    for a, b in zip(disc(q_xy, q_desc, s_uv, s_desc, 10.0, 0.9), sparse.disc_matches(q_xy, q_desc, s_uv, s_desc, 10.0, 0.9)):
        np.testing.assert_array_equal(a, b)
    meta = SqliteMetadata(tmp_path)
    meta.insert_scene("s1", "one", 1.0)
    with swaps[4][2](meta) as db:          # the baseline's connection, on this tree's metadata
        assert db.execute("SELECT name FROM scenes").fetchone()["name"] == "one"
    steps = swaps[5][2].__globals__
    assert steps["sparse"] is sparse and steps["regress"] is swaps[0][2]
    with pytest.raises(ValueError, match=r"unknown baseline parts \['sprase'\]"):
        baseline_swaps("HEAD", {"sprase"})


def test_a_baseline_from_before_the_projection_matcher_matches_afresh_through_its_own_function(monkeypatch):
    """``--baseline-sparse`` with a revision that has no ``ProjectionMatcher``: the baseline arm gets one
    whose every matching is that revision's ``matches_by_projection`` call, never a reuse."""
    from types import SimpleNamespace

    from evaluation import speed_ab
    from pipeline import sparse

    calls = []

    def old_matching(kp, views, pose, k, radius, ratio):
        calls.append(radius)
        return sparse.matches_by_projection(kp, views, pose, k, radius, ratio)

    old = SimpleNamespace(disc_matches=sparse.disc_matches, pairs_within=sparse.pairs_within,
                          matches_by_projection=old_matching)
    monkeypatch.setattr(speed_ab, "baseline_module", lambda rev, path: old)
    monkeypatch.setattr(speed_ab, "baseline_regress", lambda rev: None)
    matcher_class = dict(((owner, attr), value) for owner, attr, value in
                         speed_ab.baseline_swaps("any", {"sparse"}))[(sparse, "ProjectionMatcher")]
    rng = np.random.default_rng(5)
    xyz = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-0.8, 0.8, 300), rng.uniform(1.5, 3.0, 300)])
    desc = rng.integers(0, 40, (300, 128)).astype(np.uint8)
    views = [SimpleNamespace(kp_xyz=xyz, kp_desc=desc)]
    k = sparse.Intrinsics(525.0, 525.0, 320.0, 240.0)
    u, v, _ = sparse.project_elementwise(xyz, np.eye(4), k)
    kp = sparse.Keypoints(np.column_stack([u, v]).astype(np.float32), desc)
    afresh = matcher_class(kp, views, k)
    for radius in (12.0, 4.0):               # the second could reuse the first's candidates; it must not
        fresh = sparse.ProjectionMatcher(kp, views, k).match(np.eye(4), radius)
        for a, b in zip(afresh.match(np.eye(4), radius), fresh):
            np.testing.assert_array_equal(a, b)
    assert calls == [12.0, 4.0] and matcher_class.__module__ == old_matching.__module__
