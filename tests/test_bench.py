"""The benchmark and ablation commands end to end on a generated room (never the evaluation scene)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from evaluation.ablations import describe, variants
from pipeline.camera import pose_errors, rotation_from_quaternion_wxyz
from tests.conftest import REPO


def test_ablation_variants_say_what_they_change():
    assert variants("dsm")[:4] == ["dsm", "dsm+sort=false", "dsm+covisible=false", "dsm+refine=false"]
    assert describe("dsm", "dsm").startswith("baseline: sorted top-16, 5 co-visible frames")
    assert "appearance retrieval only" in describe("dsm+covisible=false", "dsm")
    assert describe("dsm+retrieve=3", "dsm") == "3 retrieved frames"
    assert describe("dsm+refine=false", "dsm").startswith("PnP on the coordinate map only")
    assert "not matched again from the pose" in describe("dsm+pose_map=false", "dsm")
    assert "dsm+early_levels=0" in variants("dsm")
    assert describe("dsm+early_levels=0", "dsm").startswith("the pose always from the finest level")
    assert describe("dsm+retrieve=5", "dsm") == "same configuration as the baseline"
    assert "dsm+heads_from=0" in variants("dsm") and not any("heads_from" in v for v in variants("top1"))
    assert describe("dsm+heads_from=0", "dsm") == "Net_coords on every level (the paper)"


@pytest.mark.slow
def test_bench_scores_every_method_side_by_side(tmp_path):
    """Generate a small revisit room, run the bench CLI with single-frame and video methods, and check
    the numbers it writes: every method on every query, top1 and dsm localize this easy room."""
    room = tmp_path / "room"
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], cwd=REPO, capture_output=True, text=True,
                                    timeout=600)
    gen = run("evaluation.synthetic", "--seed", "200003", "--frames", "60", "--out", str(room))
    assert gen.returncode == 0, gen.stderr
    out = tmp_path / "r.json"
    r = run("evaluation.bench", str(room), "--methods", "top1,dsm,sparse,dsm@video", "--limit-queries", "4",
            "--json", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "| dsm@video" in r.stdout and "registration:" in r.stdout and "registration CPU:" in r.stdout
    result = json.loads(out.read_text())
    assert list(result["summary"]) == ["top1", "dsm", "sparse", "dsm@video"]
    assert len(result["queries"]) == 4
    assert 0 < result["registration"]["cpu_s"] <= (os.cpu_count() or 1) * result["registration"]["total_s"] * 1.05
    for m in ("top1", "dsm", "dsm@video"):
        s = result["summary"][m]
        assert s["n_queries"] == 4 and s["failures"] == 0, (m, s)
        assert s["median_t_cm"] < 5, (m, s)
    assert result["summary"]["sparse"].get("coord_pct_5cm") is None          # no dense map: no figure
    assert 0 < result["summary"]["dsm"]["coord_pct_5cm"] <= 100
    dsm = result["summary"]["dsm"]   # the map's ceiling and its confident part, beside the share within 10 cm
    assert dsm["coord_before_pose_pct_10cm"] <= dsm["coord_reachable_pct_10cm"] + 1e-9 <= 100 + 1e-9
    # ... and matched again from the pose (pipeline/posed_map.py), the map is at least as good
    assert dsm["coord_pct_10cm"] >= dsm["coord_before_pose_pct_10cm"]
    top1 = result["summary"]["top1"]   # top-1's map answers with held points: the ceiling binds it exactly
    assert top1["coord_before_pose_pct_10cm"] <= top1["coord_reachable_pct_10cm"] + 1e-9
    assert 0 < dsm["confident_cells_pct"] <= 100 and 0 < dsm["coord_confident_pct_10cm"] <= 100
    assert result["summary"]["sparse"].get("confident_cells_pct") is None
    recs = [q["methods"]["dsm"] for q in result["queries"]]
    assert all(rec["retrieval"] in ("covisible", "appearance") and len(rec["retrieved"]) == 5 for rec in recs)
    for rec in recs:    # the CPU to the pose: the calling thread's is part of every thread's, which no more
        assert 0 < rec["thread_cpu_ms"] <= rec["cpu_ms"] + 1.0          # than the cores can give in the time
        assert rec["cpu_ms"] <= (os.cpu_count() or 1) * rec["latency_ms"] * 1.05 + 5.0
    for q, rec in zip(result["queries"], recs):     # the record holds the estimate: it can be scored again
        est = np.eye(4)
        est[:3, :3], est[:3, 3] = rotation_from_quaternion_wxyz(rec["rotation_wxyz"]), rec["position"]
        truth = np.loadtxt(room / f"{q['name']}.pose.txt")
        assert pose_errors(est, truth) == pytest.approx((rec["t_m"], rec["r_deg"]), abs=1e-6)
    assert [q["methods"]["dsm@video"]["temporal"] for q in result["queries"]][0] == "none"
    bad = run("evaluation.bench", str(room), "--methods", "dsm", "--artifacts", str(tmp_path))
    assert bad.returncode == 2 and "no manifest.json" in bad.stderr
    # --poses replaces the map's poses and the queries' truth alike: the whole world moved by 1 m and
    # turned gives the same errors (truth alone replaced would be 1 m off)
    moved = tmp_path / "moved"
    moved.mkdir()
    c, s_ = np.cos(0.3), np.sin(0.3)
    world = np.array([[c, -s_, 0, 1.0], [s_, c, 0, 0.0], [0, 0, 1, 0.0], [0, 0, 0, 1]])
    for f in room.glob("*.pose.txt"):
        np.savetxt(moved / f.name, world @ np.loadtxt(f), fmt="%.12f")
    out2 = tmp_path / "moved.json"
    r = run("evaluation.bench", str(room), "--methods", "sparse", "--limit-queries", "4", "--poses", str(moved),
            "--json", str(out2), "--quiet")
    assert r.returncode == 0, r.stderr
    again = json.loads(out2.read_text())
    assert again["config"]["poses"] == str(moved)
    for q0, q1 in zip(result["queries"], again["queries"]):
        assert q1["methods"]["sparse"]["t_m"] == pytest.approx(q0["methods"]["sparse"]["t_m"], abs=2e-4)
        np.testing.assert_allclose(q1["methods"]["sparse"]["true_position"],
                                   (world @ np.loadtxt(room / f"{q0['name']}.pose.txt"))[:3, 3], atol=1e-9)


def test_bench_registers_and_queries_the_scene_with_the_keypoint_layer_asked_for(tmp_path):
    """``--keypoints aliked``: the benchmark's scene is an ALIKED one (its queries found by those keypoints
    alone), and the layer is in the JSON's config and the report's first line."""
    room = tmp_path / "room"
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], cwd=REPO, capture_output=True, text=True,
                                    timeout=600)
    assert run("evaluation.synthetic", "--seed", "200003", "--frames", "24", "--out", str(room)).returncode == 0
    out = tmp_path / "r.json"
    r = run("evaluation.bench", str(room), "--methods", "sparse", "--limit-queries", "2", "--keypoints", "aliked",
            "--json", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].endswith("12 map frames, 2 queries, aliked keypoints"), r.stdout
    result = json.loads(out.read_text())
    assert result["config"]["keypoints"] == "aliked" and result["summary"]["sparse"]["median_t_cm"] < 2
    bad = run("evaluation.bench", str(room), "--keypoints", "orb")
    assert bad.returncode == 2 and "invalid choice: 'orb'" in bad.stderr


def test_bench_poses_and_lens_options(tmp_path):
    """``--distortion`` belongs to the camera it follows, ``--poses`` replaces every frame's pose and
    names a missing file; both are refused with the option's name before any work."""
    from evaluation.bench import read_poses, parse_intrinsics
    from pipeline.errors import InputError

    k = parse_intrinsics("517.3,516.5,318.6,255.3", "--rgb-intrinsics", "0.2624,-0.9531,-0.0054,0.0026,1.1633")
    assert k.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    assert parse_intrinsics("525,525,320,240", "--rgb-intrinsics").distortion == ()
    for args, field in [((None, "--rgb-intrinsics", "0.1,0,0,0"), "--distortion"),
                        (("525,525,320,240", "--rgb-intrinsics", "0.1,0,0"), "--distortion"),
                        (("525,525,320,240", "--rgb-intrinsics", "a,b,c,d"), "--distortion")]:
        with pytest.raises(InputError) as e:
            parse_intrinsics(*args)
        assert e.value.field == field
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    np.savetxt(tmp_path / "frame-000000.pose.txt", pose)
    (tmp_path / "frame-000002.pose.txt").write_text("1 0 0\n0 1 0\n")
    np.testing.assert_array_equal(read_poses(tmp_path, ["frame-000000"])["frame-000000"], pose)
    with pytest.raises(ValueError, match="frame-000002.pose.txt is not a finite 4x4"):
        read_poses(tmp_path, ["frame-000000", "frame-000002"])
    with pytest.raises(ValueError, match="cannot read frame-000004.pose.txt"):
        read_poses(tmp_path, ["frame-000004"])
