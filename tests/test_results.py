"""Saved runs (``dsmloc bench --json``) are read where they are kept: ``x.json``, or an older run's
``x.json.gz`` under the same name (evaluation/results.py)."""
import gzip
import json

import pytest

from evaluation import paired
from evaluation.results import read_result


def test_a_run_is_read_from_its_gzip_under_its_own_name(tmp_path):
    run = {"config": {"methods": ["dsm"]}, "queries": []}
    with gzip.open(tmp_path / "run.json.gz", "wt", encoding="utf-8") as f:
        json.dump(run, f)
    assert read_result(tmp_path / "run.json") == run
    assert read_result(tmp_path / "run.json.gz") == run
    (tmp_path / "run.json").write_text(json.dumps({"plain": True}))     # where both are, the plain one
    assert read_result(tmp_path / "run.json") == {"plain": True}
    with pytest.raises(FileNotFoundError):
        read_result(tmp_path / "absent.json")


def test_the_tools_read_a_gzipped_run_of_the_docs(capsys):
    """An older kitchen run kept gzipped in docs/results, named as the docs name it."""
    assert paired.main(["docs/results/kitchen-heatmap-pruned.json", "dsm", "sparse"]) == 0
    out = capsys.readouterr().out
    assert "within 1 cm, 1°: only dsm 12, only sparse 7" in out
