"""evaluation.metrics: the scoring on hand-made cases whose answers are worked out by hand."""
import json
import math

import numpy as np
import pytest

from evaluation.metrics import coordinate_accuracy, format_table, share_within, summarize

INF = math.inf


def test_summarize_known_answer_with_failures_as_infinite():
    # (metres, degrees); two failures, one of them half-finite (still no usable pose)
    errors = [(0.01, 1.0), (0.03, 3.0), (0.04, 6.0), (0.08, 8.0), (INF, INF), (0.5, math.nan)]
    latencies = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    s = summarize(errors, latencies)
    assert s["n_queries"] == 6 and s["n_localized"] == 4 and s["failures"] == 2
    # sorted t (cm): 1, 3, 4, 8, inf, inf -> median (4 + 8) / 2; sorted r: 1, 3, 6, 8, inf, inf -> 7
    assert s["median_t_cm"] == pytest.approx(6.0)
    assert s["median_r_deg"] == pytest.approx(7.0)
    # means over the 4 localized queries only
    assert s["mean_t_cm"] == pytest.approx(4.0)
    assert s["mean_r_deg"] == pytest.approx(4.5)
    # shares over all 6: (5cm,5°) -> q0, q1; (2cm,2°) -> q0; (10cm,10°) -> q0..q3
    assert s["pct_5cm_5deg"] == pytest.approx(100 * 2 / 6)
    assert s["pct_2cm_2deg"] == pytest.approx(100 * 1 / 6)
    assert s["pct_10cm_10deg"] == pytest.approx(100 * 4 / 6)
    # numpy linear percentiles of 100..600 ms: p50 = 350, p90 = 550
    assert s["latency_p50_ms"] == pytest.approx(350.0)
    assert s["latency_p90_ms"] == pytest.approx(550.0)
    assert "coord_pct_5cm" not in s


def test_summarize_thresholds_are_strict_and_both_must_hold():
    s = summarize([(0.05, 1.0), (0.01, 5.0), (0.0499, 4.99)], [])
    assert s["pct_5cm_5deg"] == pytest.approx(100 / 3)
    assert s["latency_p50_ms"] is None


def test_summarize_mostly_failures_and_empty():
    s = summarize([(0.01, 1.0), (INF, INF), (INF, INF)], [1.0, 1.0, 1.0])
    assert s["median_t_cm"] == INF and s["median_r_deg"] == INF
    assert s["mean_t_cm"] == pytest.approx(1.0) and s["failures"] == 2
    none = summarize([(INF, INF)], [0.5])
    assert none["mean_t_cm"] is None and none["pct_10cm_10deg"] == 0.0
    empty = summarize([], [])
    assert empty["n_queries"] == 0 and empty["median_t_cm"] is None and empty["pct_5cm_5deg"] is None
    with pytest.raises(ValueError):
        summarize([(0.01, 1.0)], [0.1, 0.2])


def test_coordinate_accuracy_and_pooled_shares():
    true = np.full((2, 3, 3), np.nan, np.float32)
    true[0, 0] = [0, 0, 1]
    true[0, 1] = [1, 0, 0]
    true[1, 2] = [0, 2, 0]
    true[1, 1] = [0, np.nan, 0]   # partly unknown truth: not scored
    pred = np.zeros((2, 3, 3), np.float32)
    pred[0, 0] = [0.03, 0, 1]     # 3 cm
    pred[0, 1] = [1, 0.08, 0]     # 8 cm
    pred[1, 2] = np.nan           # no prediction where truth is known: a miss
    err = coordinate_accuracy(pred, true)
    np.testing.assert_allclose(err, [0.03, 0.08, INF], rtol=1e-5)
    assert share_within(err, 0.05) == pytest.approx(100 / 3)
    assert share_within(err, 0.10) == pytest.approx(200 / 3)
    # pooled over queries: cells, not queries, are the unit
    s = summarize([(0.01, 1.0), (0.01, 1.0)], [], coord_errors=[err, np.array([0.01])])
    assert s["n_coord_cells"] == 4
    assert s["coord_pct_5cm"] == pytest.approx(50.0) and s["coord_pct_10cm"] == pytest.approx(75.0)
    assert "coord_before_pose_pct_10cm" not in s
    # the map before it was matched again from the pose: its own share, beside the final one
    s = summarize([(0.01, 1.0), (0.01, 1.0)], [], coord_errors=[err, np.array([0.01])],
                  before_pose_errors=[np.array([0.2, 0.08, INF]), np.array([0.3])])
    assert s["coord_before_pose_pct_10cm"] == pytest.approx(25.0) and s["coord_pct_10cm"] == pytest.approx(75.0)
    with pytest.raises(ValueError):
        coordinate_accuracy(pred[:1], true)


def test_format_table_rows_and_skipped():
    s = summarize([(0.01, 1.0), (INF, INF), (INF, INF)], [0.1, 0.2, 0.3], coord_errors=np.array([0.01]))
    text = format_table({"top1": s, "dsm": {"skipped": "no heads"}})
    lines = text.splitlines()
    assert lines[0].startswith("| method") and "% (5cm,5°)" in lines[0] and "coords <10cm %" in lines[0]
    assert lines[2].startswith("| top1") and "inf" in lines[2] and "33.3" in lines[2]
    assert lines[-1] == "skipped dsm: no heads"
    assert len({len(line) for line in lines[:3]}) == 1  # aligned columns


def test_consensus_counts_queries_where_methods_agree_against_the_truth():
    from evaluation.consensus import consensus

    def q(name, truth, **pos):
        return {"name": name, "methods": {m: {"position": p, "true_position": truth} for m, p in pos.items()}}

    result = {"queries": [
        q("agree-right", [0, 0, 0], a=[0.01, 0, 0], b=[0, 0.01, 0]),
        q("agree-wrong", [0, 0, 0], a=[0.10, 0, 0], b=[0.11, 0, 0]),     # both 10 cm off, 1 cm apart
        q("disagree", [0, 0, 0], a=[0.10, 0, 0], b=[0.0, 0, 0]),
        q("failed", [0, 0, 0], a=None, b=[0.2, 0, 0]),
    ]}
    c = consensus(result, ["a", "b"])
    assert c["agreeing"] == 2 and c["disputed"] == ["agree-wrong"] and c["ceiling_pct"] == 75.0
    assert c["any_within_pct"] == 50.0          # agree-right, and b of disagree
    assert c["best_median_cm"] == pytest.approx(5.5)   # best per query: 1, 10, 0, 20 cm
    with pytest.raises(ValueError, match="'c'"):
        consensus(result, ["a", "c"])


def test_paired_comparison_counts_discordant_queries_and_tests_them():
    from evaluation.paired import paired, sign_test

    assert sign_test(0, 0) == 1.0
    assert sign_test(0, 6) == pytest.approx(2 / 64)            # 6 of 6 one way: p = 2 * 0.5^6
    assert sign_test(3, 6) == 1.0 and sign_test(5, 6) == sign_test(1, 6) == pytest.approx(14 / 64)

    def rec(t_m, r_deg=1.0, localized=True):
        return {"localized": localized, "t_m": t_m, "r_deg": r_deg}

    result = {"queries": [
        {"name": "both", "methods": {"a": rec(0.01), "b": rec(0.03)}},
        {"name": "a-only", "methods": {"a": rec(0.04), "b": rec(0.06)}},
        {"name": "a-only-rot", "methods": {"a": rec(0.04), "b": rec(0.04, r_deg=6.0)}},
        {"name": "b-only", "methods": {"a": rec(None, None, localized=False), "b": rec(0.01)}},
    ]}
    one, two, five, ten = paired(result, "a", "b")
    assert (one["only_a"], one["only_b"]) == (0, 0)             # 1 cm is not strictly within 1 cm
    assert (five["only_a"], five["only_b"]) == (2, 1) and five["p"] == 1.0
    assert (two["only_a"], two["only_b"]) == (1, 1)             # within 2 cm: "both" (a) and "b-only" (b)
    assert (ten["only_a"], ten["only_b"]) == (0, 1)             # 6 cm and 6° are within 10 cm, 10°
    with pytest.raises(ValueError, match="'c'"):
        paired(result, "a", "c")


def test_paired_times_are_the_median_of_each_querys_difference():
    from evaluation.paired import paired_times

    def rec(latency, cpu):
        return {"localized": True, "t_m": 0.01, "r_deg": 0.1, "latency_ms": latency, "cpu_ms": cpu}

    result = {"queries": [   # the machine slowed down mid-run: the medians of each method would say less
        {"name": "q1", "methods": {"a": rec(90.0, 180.0), "b": rec(100.0, 200.0)}},
        {"name": "q2", "methods": {"a": rec(190.0, 380.0), "b": rec(200.0, 400.0)}},
        {"name": "q3", "methods": {"a": rec(149.0, 300.0), "b": rec(150.0, 300.0)}},
        {"name": "untimed", "methods": {"a": rec(None, None), "b": rec(1.0, 1.0)}},
    ]}
    assert paired_times(result, "a", "b") == {"latency_ms": -10.0, "cpu_ms": -20.0, "latency_ratio": 0.95}


def test_two_runs_are_paired_query_by_query_by_name(tmp_path, capsys):
    """``evaluation.paired --runs``: the queries matched by name (whatever their order, one only in
    the new run left out), a query moved across a threshold counted on its side, a pose lost named."""
    import json

    from evaluation.paired import main, run_changes

    def rec(t_m, localized=True):
        return {"localized": localized, "t_m": t_m, "r_deg": 0.1}

    def run(queries):
        return {"summary": {"dsm": {}, "sparse": {}},
                "queries": [{"name": n, "methods": {"dsm": rec(t), "sparse": rec(0.005)}} for n, t in queries]}

    old = run([("q1", 0.005), ("q2", 0.015), ("q3", 0.03)])
    new = run([("q3", 0.03), ("q2", 0.008), ("q1", 0.005), ("q9", 0.001)])
    new["queries"][0]["methods"]["sparse"] = rec(None, localized=False)         # q3's sparse pose lost
    dsm, sparse = run_changes(old, new)
    assert dsm["queries"] == 3 and (dsm["closer"], dsm["further"]) == (1, 0) and not dsm["lost_or_found"]
    one_cm = dsm["buckets"][0]
    assert (one_cm["only_old"], one_cm["only_new"]) == (0, 1) and one_cm["new_pct"] == pytest.approx(200 / 3)
    assert dsm["largest_mm"] == pytest.approx(7.0)
    assert sparse["lost_or_found"] and sparse["further"] == 1 and sparse["buckets"][2]["only_old"] == 1
    assert run_changes(old, old)[0]["largest_mm"] == 0.0
    for name, r in (("old.json", old), ("new.json", new)):
        (tmp_path / name).write_text(json.dumps(r))
    assert main(["--runs", str(tmp_path / "old.json"), str(tmp_path / "new.json"), "--methods", "dsm"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 3 and table[2].startswith("| dsm | 3 | 33.3 → 66.7, 0 / 1 (1.00) |")
    assert main(["--runs", str(tmp_path / "old.json"), str(tmp_path / "new.json"), "--methods", "top1"]) == 2
    with pytest.raises(SystemExit):
        main([str(tmp_path / "old.json"), "dsm"])              # two methods of one run, or --runs


def test_drift_finds_one_rigid_motion_between_the_worlds_and_nothing_where_there_is_none(tmp_path):
    from evaluation.drift import drift, fit_rigid

    rng = np.random.default_rng(0)
    a = np.radians(2.0)
    r0 = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t0 = np.array([0.01, -0.02, 0.005])
    est = rng.uniform(-1.5, 1.5, (200, 3))
    r, t = fit_rigid(est, est @ r0.T + t0)
    assert np.allclose(r, r0, atol=1e-12) and np.allclose(t, t0, atol=1e-12)

    def result(truths):
        qs = [{"name": f"q{i}", "methods": {"m": {"position": p.tolist(), "true_position": tr.tolist(),
                                                  "rotation_wxyz": [1.0, 0.0, 0.0, 0.0]}}}
              for i, (p, tr) in enumerate(zip(est, truths))]
        qs.append({"name": "lost", "methods": {"m": {"position": None, "true_position": [0, 0, 0]}}})
        return {"queries": qs}

    noise = rng.normal(0, 0.005, est.shape)
    drifted = drift(result(est @ r0.T + t0 + noise), "m")
    assert drifted["fitted_on"] == 200 and drifted["queries"] == 201
    assert drifted["rotation_deg"] == pytest.approx(2.0, abs=0.05)
    assert drifted["median_cm"][0] > 2.0 and drifted["median_cm"][1] < 1.0     # the 2° turn is gone
    assert drifted["within_pct"][1] == pytest.approx(100 * 200 / 201)          # "lost" stays a miss
    assert "orientations" not in drifted                                        # no true poses given
    # The centres moved, the cameras did not turn: the centres' 2° rotation would spoil the orientations.
    o = drift(result(est @ r0.T + t0 + noise), "m", true_poses={f"q{i}": np.eye(4) for i in range(200)})["orientations"]
    assert o["best_turn_deg"] < 1e-6 and o["median_deg"][:2] == pytest.approx([0, 0], abs=1e-6)
    assert o["median_deg"][2] == pytest.approx(2.0, abs=0.05)
    consistent = drift(result(est + noise), "m")
    # a result without a recorded scene folder is scored on its centres alone (not on the current folder)
    from evaluation.drift import main

    path = tmp_path / "r.json"
    path.write_text(json.dumps(result(est + noise)))
    assert main([str(path), "--methods", "m"]) == 0
    assert consistent["rotation_deg"] < 0.1
    assert consistent["median_cm"][1] == pytest.approx(consistent["median_cm"][0], rel=0.05)


def test_depth_scale_finds_depth_that_disagrees_with_the_poses():
    """A generated room whose depth maps read 3 % short: the map-only check finds the factor, and 1.0
    for the same frames with exact depth."""
    from dataclasses import replace

    import numpy as np

    from evaluation.depth_scale import estimate
    from pipeline.camera import Intrinsics
    from pipeline.frames import RGBDFrame
    from scenegen import generate_scene

    scene = generate_scene(200007, n_frames=12)
    k = Intrinsics(*scene.intrinsics)
    frames = [RGBDFrame(f.rgb, f.depth_m, f.pose, k, str(i)) for i, f in enumerate(scene.frames)]
    scales = np.round(np.arange(0.95, 1.0501, 0.005), 4)
    exact = estimate(frames, 2, scales)
    short = estimate([replace(f, depth_m=f.depth_m * np.float32(0.97)) for f in frames], 2, scales)
    assert exact["best_scale"] == 1.0 and exact["pairs"] >= 5
    assert abs(short["best_scale"] - 1 / 0.97) < 0.006
    assert short["median_px_at_1"] > short["best_median_px"]
