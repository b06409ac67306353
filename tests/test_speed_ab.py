"""evaluation.speed_ab: the baseline revision's dense stage loads beside this tree's, and the table."""
import numpy as np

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


def test_the_baseline_arm_can_take_the_disc_matching_and_the_store_connections_too(tmp_path):
    """``--baseline-sparse`` / ``--baseline-store`` / ``--baseline-pose``: that revision's functions, working
    on this tree's objects (HEAD here, so the same matches and the same rows); the baseline's pose steps
    reach this tree's modules (``from . import``) and the baseline's dense stage."""
    from evaluation.speed_ab import baseline_swaps
    from pipeline import localize, sparse
    from scene_store.embedded import SqliteMetadata

    swaps = baseline_swaps("HEAD", sparse=True, store=True, pose_steps=True)
    assert [(owner, attr) for owner, attr, _ in swaps] == [
        (localize, "regress"), (sparse, "disc_matches"), (sparse, "pairs_within"), (sparse, "ProjectionMatcher"),
        (SqliteMetadata, "_db"), (localize, "_dense_pose")]
    assert all(value is not getattr(owner, attr) and value.__module__.startswith("baseline_")
               for owner, attr, value in swaps)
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
