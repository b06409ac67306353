"""Replays the Dockerfile's install and start steps in a clean virtual environment (no Docker engine
runs here): the files its COPY lines name, its `pip install`, its ENV, its CMD — then checks that the
server it starts answers /healthz and localizes the demo scene with a photo it has never seen."""
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _dockerfile_steps():
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    build, runtime = text.split("\nFROM ")[1:3]
    copies = [line.split()[1:-1] for line in build.splitlines() if line.startswith("COPY ")]
    runs = [line[4:].strip() for line in build.splitlines() if line.startswith("RUN ")]
    env_block = re.search(r"^ENV (.*)$", runtime, re.M).group(1)
    env = dict(re.findall(r"(\w+)=(\S+)", env_block))
    cmd = json.loads(re.search(r"^CMD (\[.*\])", runtime, re.M).group(1))
    return copies, runs, env, cmd


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_dockerfile_steps_give_a_working_server(tmp_path):
    copies, runs, env, cmd = _dockerfile_steps()
    src = tmp_path / "src"
    src.mkdir()
    for names in copies:
        for name in names:
            p = ROOT / name
            if p.is_dir():
                shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy2(p, src / name)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    bin_ = venv / "bin"
    pip_steps = [r for r in runs if r.startswith("pip install")]
    assert len(pip_steps) == 1, runs             # one install of the project (with its cluster extra), as written
    subprocess.run([str(bin_ / "pip"), "install", "-q", *shlex.split(pip_steps[0])[2:]], cwd=src, check=True,
                   timeout=900)
    out = subprocess.run([str(bin_ / "python"), "-c", "import torch"], capture_output=True)
    assert out.returncode != 0, "the runtime environment must not contain PyTorch"

    port = _free_port()
    data = tmp_path / "data"
    run_env = {**os.environ, **env, "PATH": f"{bin_}:{os.environ['PATH']}", "DSMLOC_DATA_DIR": str(data),
               "DSMLOC_HOST": "127.0.0.1", "DSMLOC_PORT": str(port)}
    run_env.pop("PYTHONPATH", None)
    server = subprocess.Popen(cmd, env=run_env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.time() + 240
        while time.time() < deadline:
            try:
                if urllib.request.urlopen(base + "/healthz", timeout=2).status == 200:
                    break
            except OSError:
                assert server.poll() is None, server.stderr.read().decode()[-2000:]
                time.sleep(1)
        else:
            pytest.fail("server did not answer /healthz")
        scenes = json.load(urllib.request.urlopen(base + "/v1/scenes", timeout=10))
        assert [s["name"] for s in scenes] == ["demo"]
        photo = tmp_path / "q.png"
        info = json.loads(subprocess.run([str(bin_ / "dsmloc"), "demo-image", str(photo)], env=run_env,
                                         capture_output=True, text=True, check=True, timeout=120).stdout)
        boundary = uuid.uuid4().hex
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"intrinsics\"\r\n\r\n"
                f"{json.dumps(info['intrinsics'])}\r\n--{boundary}\r\nContent-Disposition: form-data; "
                f"name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n").encode()
        body += photo.read_bytes() + f"\r\n--{boundary}--\r\n".encode()
        req = urllib.request.Request(f"{base}/v1/scenes/{scenes[0]['id']}/localize", data=body, method="POST",
                                     headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
        answer = json.load(urllib.request.urlopen(req, timeout=60))
        assert answer["localized"], answer
        import numpy as np

        est = np.array(answer["pose"]["camera_to_world"])
        true = np.array(info["camera_to_world"])
        assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 0.05
        # the installed package serves the viewer (package data) and its client CLI talks to it
        assert "dsmloc viewer" in urllib.request.urlopen(base + "/viewer", timeout=10).read().decode()
        assert urllib.request.urlopen(base + "/viewer/static/viewer.js", timeout=10).status == 200
        listed = subprocess.run([str(bin_ / "dsmloc"), "scenes", "--url", base], env=run_env, capture_output=True,
                                text=True, timeout=60)
        assert listed.returncode == 0 and " demo" in listed.stdout, listed.stdout + listed.stderr
    finally:
        server.terminate()
        server.wait(timeout=30)
