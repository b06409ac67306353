"""Property-based requests generated from our own OpenAPI schema, against a real server: no 5xx, no hang."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_openapi_fuzzing_finds_no_server_error(tmp_path, server_factory):
    here = f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"   # the venv's bin, even if not on PATH
    exe = shutil.which("schemathesis", path=here)
    if exe is None:
        pytest.skip("schemathesis not installed (test extra)")
    server = server_factory(tmp_path / "data")
    out = subprocess.run([exe, "run", f"{server.url}/openapi.json", "--max-examples", "25", "--checks",
                          "not_a_server_error", "--generation-deterministic", "--request-timeout", "60",
                          "--workers", "1"], capture_output=True, text=True, timeout=900,
                         cwd=tmp_path)   # its example cache goes there, not into the working tree
    assert out.returncode == 0, out.stdout[-4000:]
    assert " 500 " not in server.log.read_text()
