"""Shared test helpers: the real RGB-D data lives outside the repository (never copy it in)."""
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``/work/shared/data`` (7scenes_redkitchen, tum_fr3_cabinet, icl_livingroom1); skips if absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA
