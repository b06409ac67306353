"""evaluation.plots: both figures from a tiny fabricated benchmark result (no models, no data)."""
import json
import math
import sys

import numpy as np
import pytest

from evaluation.bench import json_ready
from evaluation.metrics import coordinate_accuracy, share_within
from evaluation.plots import PlotsUnavailable, choose_query, coordinate_cdf, make_plots, require_matplotlib

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _fabricated_result() -> dict:
    """3 queries x 2 dense methods + 1 sparse (no map) + 1 skipped, 6x8 maps."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:6, 0:8]
    truth = np.stack([xx * 0.1, yy * 0.1, np.full(xx.shape, 2.0)], axis=-1).astype(np.float32)
    truth[0, 0] = np.nan  # unknown depth: not scored
    names = ["frame-000010", "frame-000011", "frame-000012"]
    noise = {"top1": [0.01, 0.04, 0.20], "top1+retrieve=1": [0.02, 0.08, 0.30]}
    maps, errors, queries = {m: {} for m in noise}, {m: [] for m in noise}, []
    errors["sparse"] = []
    for qi, name in enumerate(names):
        row = {"name": name, "methods": {}}
        for m, scales in noise.items():
            pred = truth + rng.normal(0, scales[qi], truth.shape).astype(np.float32)
            pred[5, 7] = np.nan  # a cell the method left unknown: a miss
            maps[m][name] = pred
            errors[m].append(coordinate_accuracy(pred, truth))
            row["methods"][m] = {"localized": qi < 2, "t_m": 0.01 * (qi + 1) if qi < 2 else math.inf,
                                 "r_deg": 0.5 if qi < 2 else math.inf}
        errors["sparse"].append(np.full(47, math.inf))
        row["methods"]["sparse"] = {"localized": True, "t_m": 0.01, "r_deg": 0.1}
        queries.append(row)
    return {"config": {"data_dir": "/nonexistent/fabricated", "n_queries": 3, "every": 1},
            "summary": {"top1": {}, "top1+retrieve=1": {}, "sparse": {}, "dsm": {"skipped": "no heads"}},
            "queries": queries,
            "_arrays": {"coord_errors": errors, "coord_maps": maps,
                        "true_coords": {n: truth for n in names},
                        "images": {n: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for n in names[:1]}}}


def test_cdf_counts_like_share_within():
    e = np.array([0.01, 0.03, 0.05, math.inf])
    np.testing.assert_allclose(coordinate_cdf(e, [0.0, 3.0, 5.0, 5.01, 30.0]), [0, 0.25, 0.5, 0.75, 0.75])
    assert 100 * coordinate_cdf(e, [5.0])[0] == pytest.approx(share_within(e, 0.05))


def test_choose_query_is_the_median_of_the_first_dense_method():
    assert choose_query(_fabricated_result()) == ("frame-000011", "top1")


def test_both_plots_are_valid_pngs(tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib.image

    result = _fabricated_result()
    written = make_plots(result, tmp_path / "plots")
    assert [p.name for p in written] == ["coordinate_cdf.png", "coordinate_map.png"]
    # a chosen query, and one whose image cannot be found (the data folder does not exist): still drawn
    written += make_plots(result, tmp_path / "chosen", query="frame-000010")
    written += make_plots(result, tmp_path / "noimage", query="frame-000012")
    for p in written:
        assert p.is_file() and p.read_bytes()[:8] == PNG_SIGNATURE
        img = matplotlib.image.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    with pytest.raises(ValueError):
        make_plots(result, tmp_path / "bad", query="frame-999999")


def test_json_leaves_the_arrays_out():
    text = json.dumps(json_ready(_fabricated_result()), allow_nan=False)
    assert "_arrays" not in text and "coord_maps" not in text


def test_missing_matplotlib_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(PlotsUnavailable, match=r"pip install .dsmloc\[plots\]."):
        require_matplotlib()


def test_trajectories_of_chosen_methods_from_a_saved_result(tmp_path):
    pytest.importorskip("matplotlib")
    from evaluation.plots import main

    result = json_ready(_fabricated_result())
    for q in result["queries"]:
        for m, rec in q["methods"].items():
            rec["true_position"] = [0.1 * int(q["name"][-2:]), 0.0, 1.0]
            rec["position"] = [rec["true_position"][0] + 0.01, 0.01, 1.0] if rec["localized"] else None
    path = tmp_path / "r.json"
    path.write_text(json.dumps(result))
    assert main([str(path), "--methods", "top1,sparse", "--out", str(tmp_path / "t.png")]) == 0
    assert (tmp_path / "t.png").read_bytes()[:8] == PNG_SIGNATURE
    assert main([str(path), "--methods", "dsm@video", "--out", str(tmp_path / "u.png")]) == 2  # not in the run
    assert not (tmp_path / "u.png").exists()
