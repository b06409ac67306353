"""Which data training may see. The evaluation scene (7-Scenes redkitchen) is never listed here."""
from __future__ import annotations

import os
from pathlib import Path

SHARED_DATA = Path(os.environ.get("DSMLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
TRAINABLE = ("tum_fr3_cabinet", "icl_livingroom1")   # shared/data/README.md: train / tune = yes
EVALUATION_ONLY = ("7scenes_redkitchen",)


def trainable_image_paths() -> list[Path]:
    out = []
    for name in TRAINABLE:
        folder = SHARED_DATA / name
        out += sorted(folder.glob("frame-*.color.*")) + sorted((folder / "rgb").glob("*.jpg"))
    return out
