"""The tuning protocol's command: which scenes it runs, that it never runs the evaluation scene, and a
real run on a small generated room compared with itself and with a worse copy."""
import copy
import json
import os
import subprocess
import sys

import pytest

from evaluation import tuning
from tests.conftest import REPO, SHARED_DATA, need_shared


def test_the_sets_are_the_trainable_scenes_and_never_the_kitchen():
    assert [s.name for s in tuning.select(None)] == [s.name for s in tuning.SETS]
    assert [s.name for s in tuning.select("tum, icl-far")] == ["icl-far", "tum"]     # the protocol's order
    with pytest.raises(ValueError, match="unknown tuning set.*foo.*choose from icl-far"):
        tuning.select("tum,foo")
    assert {s.scene for s in tuning.SETS if s.scene} == {"icl_livingroom1", "tum_fr3_cabinet"}
    assert all(s.room["seed"] >= 200000 for s in tuning.SETS if s.room)             # never a training room
    for s in tuning.SETS:
        if s.split:
            assert (tuning.SPLITS / s.split).is_file(), s
    with pytest.raises(ValueError, match="7scenes_redkitchen is not a trainable scene"):
        tuning.prepare(tuning.TuningSet("k", "7scenes_redkitchen", "x.json"), REPO)


def test_the_shared_data_folder_is_the_variables_unless_it_is_empty(tmp_path):
    """The one definition (``model_export.datasets``), which the tuning protocol, training and the tests
    read: ``DSMLOC_SHARED_DATA`` where set, ``../shared/data`` beside the clone where unset or empty."""
    def folder(value: str | None) -> str:
        env = {k: v for k, v in os.environ.items() if k != "DSMLOC_SHARED_DATA"}
        if value is not None:
            env["DSMLOC_SHARED_DATA"] = value
        code = ("from evaluation import tuning; from model_export import datasets; "
                "assert tuning.SHARED_DATA is datasets.SHARED_DATA; print(datasets.SHARED_DATA)")
        out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    beside = str(REPO.resolve().parent / "shared" / "data")
    assert folder(str(tmp_path)) == str(tmp_path)
    assert folder("") == folder(None) == beside


def test_a_missing_shared_scene_is_named_before_any_set_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(tuning, "SHARED_DATA", tmp_path / "nowhere")
    with pytest.raises(ValueError, match=r"tuning set tum needs .*nowhere/tum_fr3_cabinet"):
        tuning.run(["sparse"], [tuning.BY_NAME["room-kinect"], tuning.BY_NAME["tum"]], tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.json")) and not (tmp_path / "out" / "rooms").exists()
    with pytest.raises(ValueError, match="unknown method.*dms"):        # the methods too, before any work
        tuning.run(["dms"], [tuning.BY_NAME["room-kinect"]], tmp_path / "out2")
    assert not (tmp_path / "out2").exists()


def test_the_shared_sets_are_where_the_protocol_says():
    for s in tuning.SETS:
        if s.scene:
            need_shared(SHARED_DATA / s.scene)
            assert tuning.prepare(s, REPO) == SHARED_DATA / s.scene


def test_a_run_with_another_keypoint_layer_says_so(tmp_path):
    """``--keypoints``: every set's scene is registered with that layer, which each set's JSON and the
    summary's first line record."""
    small = tuning.TuningSet("room-tiny", room={"seed": 200003, "frames": 24})
    results = tuning.run(["sparse"], [small], tmp_path / "out", limit_queries=2, keypoints="aliked")
    assert results["room-tiny"]["config"]["keypoints"] == "aliked"
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert summary.startswith("Keypoints: aliked\n\n| set |") and "| room-tiny | sparse | 2 |" in summary


@pytest.mark.slow
def test_a_run_writes_each_set_and_compares_query_by_query(tmp_path):
    """A small generated room as the one set: the run's JSON and summary, then ``--compare`` against
    itself (no query differs) and against a copy in which one query's pose was 1 m off."""
    small = tuning.TuningSet("room-small", room={"seed": 200003, "frames": 60})
    results = tuning.run(["sparse", "top1"], [small], tmp_path / "a", limit_queries=4)
    result = json.loads((tmp_path / "a" / "room-small.json").read_text())
    assert result == results["room-small"] and len(result["queries"]) == 4
    assert (tmp_path / "a" / "rooms" / "room-200003" / "split.json").is_file()
    summary = (tmp_path / "a" / "summary.md").read_text()
    assert "| room-small | sparse | 4 |" in summary and "| room-small | top1 | 4 |" in summary
    assert result["summary"]["top1"]["pct_5cm_5deg"] == 100.0          # an easy room
    same = tuning.compare(results, tuning.load_run(tmp_path / "a"))
    rows = [line.split(" | ")[2:] for line in same.splitlines() if line.startswith("| room-small |")]
    assert len(rows) == 2
    for row in rows:            # each share the same, no query apart, no pose moved
        *shares, moved = (c.strip(" |") for c in row)
        assert moved == "0 / 0, 0.000 mm", row
        for cell in shares:
            old, _, rest = cell.partition(" → ")
            assert rest.startswith(old + ", 0 / 0 (1.00)"), cell

    worse = copy.deepcopy(result)
    worse["queries"][0]["methods"]["top1"]["t_m"] = 1.0
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "room-small.json").write_text(json.dumps(worse))
    cli = subprocess.run([sys.executable, "-m", "evaluation.tuning", "--compare", str(tmp_path / "a"),
                          str(tmp_path / "b")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    row = next(line for line in cli.stdout.splitlines() if line.startswith("| room-small | top1 |"))
    assert "100.0 → 75.0, 1 / 0 (1.00) | 0 / 1, " in row, row              # (5 cm, 5°): the one query lost
    empty = subprocess.run([sys.executable, "-m", "evaluation.tuning", "--compare", str(tmp_path),
                            str(tmp_path / "b")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert empty.returncode == 2 and "no tuning results" in empty.stderr
