"""The split rules: kitchen-revisit for generated rooms, and a map's self-check."""
import json
import subprocess
import sys

import numpy as np
import pytest

from evaluation.protocols import near_some, revisit_split, self_check_split
from tests.conftest import REPO


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    p = np.eye(4)
    p[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    p[0, 3] = x
    return p


def test_near_some_needs_both_distance_and_angle():
    others = [_pose(0.0)]
    assert near_some(_pose(0.4), others)
    assert not near_some(_pose(0.6), others)                 # too far
    assert not near_some(_pose(0.1, yaw_deg=35), others)     # turned away
    assert near_some(_pose(0.1, yaw_deg=25), others)


def test_revisit_split_takes_later_frames_near_the_map():
    # A walk out to 3 m and back, map = its first 0.6 m: later frames within 0.5 m of that revisit it.
    xs = [0.15 * i for i in range(20)] + [3.0 - 0.15 * i for i in range(21)]
    split = revisit_split([_pose(x) for x in xs], n_map=5)
    assert split["map"] == [f"frame-{i:06d}" for i in range(5)]
    near = [i for i in range(5, 41) if xs[i] < 1.1]           # no frame lies near the 0.6 + 0.5 m border
    assert len(near) == 3 + 8 and split["query"] == [f"frame-{i:06d}" for i in near]


def test_self_check_registers_the_later_half_and_queries_an_earlier_pass():
    # Two passes over the same 1 m: the first half of the map is re-seen by the second.
    xs = [0.05 * i for i in range(20)] + [0.05 * i for i in range(20)]
    names = [f"f{i:02d}" for i in range(40)]
    poses = {n: _pose(x) for n, x in zip(names, xs)}
    poses["f03"] = _pose(5.0)                                # somewhere the second pass never went
    split = self_check_split(names, poses, gap=4)
    assert split["map"] == names[20:]
    assert split["query"] == [n for n in names[:16] if n != "f03"]
    assert not set(split["query"]) & set(split["map"])


@pytest.mark.parametrize("scene, committed, counts", [
    ("7scenes_redkitchen", "7scenes_redkitchen_map_self_check.json",
     "100 registered frames, 63 queries\nqueries: a median 0.37 m from the nearest registered frame"),
    ("icl_livingroom1", "icl_livingroom1_self_check.json",                       # no split.json: every frame
     "106 registered frames, 45 queries\nqueries: a median 0.40 m from the nearest registered frame"),
])
def test_the_committed_self_check_splits_are_what_the_command_makes(shared_data, tmp_path, scene, committed, counts):
    out = tmp_path / "split.json"
    r = subprocess.run([sys.executable, "-m", "evaluation.protocols", "self-check", str(shared_data / scene),
                        "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert counts in r.stdout
    committed = REPO / "evaluation/splits" / committed
    assert json.loads(out.read_text()) == json.loads(committed.read_text())


def test_self_check_of_a_folder_that_is_no_scene_says_so(tmp_path):
    r = subprocess.run([sys.executable, "-m", "evaluation.protocols", "self-check", str(tmp_path),
                        "--out", str(tmp_path / "split.json")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "error: archive: neither 7-Scenes layout" in r.stderr
    assert not (tmp_path / "split.json").exists()


def test_the_committed_revisit_split_is_what_the_command_makes(shared_data, tmp_path):
    out = tmp_path / "split.json"
    r = subprocess.run([sys.executable, "-m", "evaluation.protocols", "revisit", str(shared_data / "icl_livingroom1"),
                        "--map-every", "2", "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "53 map frames, 25 queries" in r.stdout
    committed = REPO / "evaluation/splits/icl_livingroom1_revisit.json"
    assert json.loads(out.read_text()) == json.loads(committed.read_text())


def test_revisit_needs_frames_named_in_walk_order(shared_data, tmp_path):
    """TUM names frames by timestamp: the rule's frame-XXXXXX names would not be the folder's."""
    r = subprocess.run([sys.executable, "-m", "evaluation.protocols", "revisit", str(shared_data / "tum_fr3_cabinet"),
                        "--out", str(tmp_path / "split.json")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "frames are not named frame-000000" in r.stderr
    assert not (tmp_path / "split.json").exists()


@pytest.mark.parametrize("option", [["--map-frames", "0"], ["--map-frames", "211"], ["--map-every", "0"]])
def test_revisit_refuses_a_first_part_that_is_not_one(shared_data, tmp_path, option):
    r = subprocess.run([sys.executable, "-m", "evaluation.protocols", "revisit", str(shared_data / "icl_livingroom1"),
                        *option, "--out", str(tmp_path / "split.json")], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "--map-frames must be 1 to 210 (the walk has 211 frames)" in r.stderr
    assert not (tmp_path / "split.json").exists()
