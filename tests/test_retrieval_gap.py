"""The retrieval diagnosis: distances to the retrieved frames against the nearest registered one."""
import subprocess
import sys

import numpy as np

from evaluation.retrieval_gap import gaps
from tests.conftest import REPO
from tests.test_retrieval import look_at


def test_gaps_measure_from_the_query_and_only_count_frames_that_look_the_same_way():
    query = look_at(np.array([0.0, -2.0, 0.0]))
    behind = look_at(np.array([0.0, -3.0, 0.0]))            # 1 m behind, same view
    beside = look_at(np.array([0.3, -2.0, 0.0]), target=(0.3, 0.0, 0.0))
    away = look_at(np.array([0.0, -2.05, 0.0]), target=(0.0, -5.0, 0.0))   # 5 cm off but looking away
    d, nearest = gaps(query, np.stack([behind, beside, away]), [0, 1])
    assert np.allclose(d, [1.0, 0.3]) and np.isclose(nearest, 0.3)


def test_the_kitchen_run_shows_the_stretch_retrieval_still_misses(shared_data):
    kitchen = shared_data / "7scenes_redkitchen"
    r = subprocess.run([sys.executable, "-m", "evaluation.retrieval_gap", "docs/results/kitchen-revisit-sfm.json", "dsm",
                        "--data", str(kitchen), "--poses", str(kitchen / "sfm_poses")],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "frame-000438: 23.7 cm" in r.stdout
    assert "5 queries beyond 2 cm" in r.stdout and "207 queries within 2 cm" in r.stdout


def test_an_unknown_method_is_an_error_not_a_traceback(shared_data):
    kitchen = shared_data / "7scenes_redkitchen"
    r = subprocess.run([sys.executable, "-m", "evaluation.retrieval_gap", "docs/results/kitchen-revisit-sfm.json",
                        "dsmx", "--data", str(kitchen), "--poses", str(kitchen / "sfm_poses")],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "method 'dsmx' is not in this run" in r.stderr
