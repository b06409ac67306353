"""/work/shared/tools/api_client.py, a user's program, against a real uvicorn server: registers ICL
map frames over HTTP, localizes queries (single photos, then one video sequence), scores them."""
import json
import subprocess
import sys

import pytest

from conftest import REPO


def icl_folder(shared_data, dest):
    """The ICL frames of our sparse-map split in a folder of links, with the ``split.json`` the tool
    reads (the shared data is read-only and holds no split for ICL)."""
    split = json.loads((REPO / "evaluation/splits/icl_livingroom1_sparse_map.json").read_text())
    src = shared_data / "icl_livingroom1"
    dest.mkdir()
    (dest / "camera-intrinsics.txt").symlink_to(src / "camera-intrinsics.txt")
    for name in split["map"] + split["query"]:
        for suffix in (".color.jpg", ".depth.png", ".pose.txt"):
            (dest / (name + suffix)).symlink_to(src / (name + suffix))
    (dest / "split.json").write_text(json.dumps({"map": split["map"], "query": split["query"]}))
    return dest


@pytest.mark.slow
@pytest.mark.parametrize("mode", [[], ["--sequence"]], ids=["photos", "sequence"])
def test_outside_api_client_localizes_icl(server_factory, shared_data, shared_tools, tmp_path, mode):
    server = server_factory(tmp_path / "store")
    data = icl_folder(shared_data, tmp_path / "icl")
    p = subprocess.run([sys.executable, str(shared_tools / "api_client.py"), server.url, str(data),
                        "--method", "dsm", "--max-queries", "6", *mode],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr + server.log.read_text()[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["scene_frames"] == 22 and out["queries"] == 6 and out["failures"] == 0, out
    assert out["acc_2cm2deg"] == 100.0 and out["median_cm"] < 1.0, out
