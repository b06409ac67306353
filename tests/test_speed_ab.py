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
