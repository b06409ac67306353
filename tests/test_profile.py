"""The speed profile table, on a synthetic benchmark result with known percentiles (no timing asserts)."""
import json

import numpy as np
import pytest

from evaluation.profile import format_profile, main, peak_rss_mb, profile


def _result():
    queries = []
    for i in range(10):
        sparse = {"latency_ms": 100.0 + 10 * i, "timings_ms": {"backbone": 20.0 + i, "matching": 60.0, "pnp": 5.0,
                                                               "total": 99.0}}
        dsm = {"latency_ms": 50.0 + 5 * i,
               "timings_ms": {"backbone": 20.0 + i, "retrieval": 1.0, "correlation": 10.0 + 2 * i, "heads": 7.0,
                              "pnp": 3.0, "total": 49.0}}
        if i < 4:   # a stage only some queries report
            dsm["timings_ms"]["refine"] = 4.0 * (i + 1)
        dsm["cpu_ms"] = 1.5 * dsm["latency_ms"] + (10.0 if i == 9 else 0.0)   # (sparse: an older result, no CPU)
        dsm["thread_cpu_ms"] = 0.8 * dsm["latency_ms"]
        queries.append({"name": f"q{i}", "methods": {"sparse": sparse, "dsm": dsm}})
    return {"config": {"methods": ["sparse", "dsm", "top1"]},
            "summary": {"sparse": {}, "dsm": {}, "top1": {"skipped": "no heads"}},
            "queries": queries, "registration": {"frames_per_s": 12.5}, "peak_rss_mb": 812.0}


def test_profile_percentiles_ratios_and_rows():
    prof = profile(_result())
    assert list(prof["methods"]) == ["sparse", "dsm"]          # the skipped method has no row
    dsm = prof["methods"]["dsm"]
    assert list(dsm) == ["backbone", "retrieval", "correlation", "heads", "pnp", "refine", "query", "query CPU",
                         "query CPU, calling thread"]
    assert dsm["query CPU, calling thread"]["p90"] == pytest.approx(0.8 * np.percentile(50 + 5 * np.arange(10), 90))
    assert dsm["query CPU"]["p50"] == pytest.approx(1.5 * 72.5) and "query CPU" not in prof["methods"]["sparse"]
    assert prof["cores_busy"]["dsm"] == pytest.approx(1.5) and prof["cores_busy"]["sparse"] is None
    assert dsm["correlation"]["p50"] == pytest.approx(np.percentile(10 + 2 * np.arange(10), 50))
    assert dsm["correlation"]["p90"] == pytest.approx(np.percentile(10 + 2 * np.arange(10), 90))
    assert dsm["refine"]["n"] == 4 and dsm["refine"]["p50"] == pytest.approx(10.0)
    assert "total" not in dsm
    assert prof["ratio_to_sparse"]["dsm"]["p50"] == pytest.approx(72.5 / 145.0)
    assert prof["ratio_to_sparse"]["sparse"]["p90"] == pytest.approx(1.0)
    assert prof["registration_frames_per_s"] == 12.5 and prof["peak_rss_mb"] == 812.0


def test_profile_table_lists_every_stage_of_every_method_once(tmp_path, capsys):
    text = format_profile(_result())
    lines = text.splitlines()
    assert lines[0].split("|")[1:-1][1:] == [" sparse p50 ", " sparse p90 ", " dsm p50 ", " dsm p90 "]
    stages = [ln.split("|")[1].strip() for ln in lines[2:] if ln.startswith("|")]
    assert stages == ["backbone", "retrieval", "correlation", "heads", "pnp", "refine", "matching", "query",
                      "query CPU", "query CPU, calling thread", "query / sparse", "cores busy (CPU / query)"]
    row = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in lines[2:] if ln.startswith("|")}
    assert row["matching"] == ["60.0", "60.0", "-", "-"]       # a stage the method lacks prints '-'
    assert row["query / sparse"][2] == "0.50"
    assert row["cores busy (CPU / query)"] == ["-", "-", "1.50", "-"]
    assert "registration: 12.50 frames/s; peak RSS: 812 MiB" in text
    path = tmp_path / "run.json"
    path.write_text(json.dumps(_result()))
    assert main([str(path)]) == 0 and "query / sparse" in capsys.readouterr().out


def test_profile_without_sparse_or_rss_and_a_real_rss():
    res = _result()
    res["config"]["methods"] = ["dsm"]
    del res["peak_rss_mb"]
    prof = profile(res)
    assert prof["ratio_to_sparse"] == {} and "peak RSS: -" in format_profile(res)
    assert peak_rss_mb() > 10          # this interpreter alone holds more than 10 MiB
