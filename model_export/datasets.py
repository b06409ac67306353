"""Which data training may see. The evaluation scene (7-Scenes redkitchen) is never listed here."""
from __future__ import annotations

import os
from pathlib import Path

SHARED_DATA = Path(os.environ.get("DSMLOC_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
"""``../shared/data`` beside the clone; ``DSMLOC_SHARED_DATA`` (when set and not empty) points elsewhere, e.g.
an empty folder, to see what a clone without the data runs. The one definition: training, the tuning
protocol and the tests read it from here."""
TRAINABLE = ("tum_fr3_cabinet", "icl_livingroom1")   # shared/data/README.md: train / tune = yes
EVALUATION_ONLY = ("7scenes_redkitchen",)


def trainable_image_paths() -> list[Path]:
    out = []
    for name in TRAINABLE:
        folder = SHARED_DATA / name
        out += sorted(folder.glob("frame-*.color.*")) + sorted((folder / "rgb").glob("*.jpg"))
    return out


def load_real_frames(name: str, step: int = 1):
    """(rgb, depth metres, pose, Intrinsics) of a trainable real scene, through the serving validation."""
    from pipeline.frames import make_frame
    from scene_store.layouts import read_layout

    if name not in TRAINABLE:
        raise ValueError(f"{name} is not a trainable scene (trainable: {', '.join(TRAINABLE)})")
    layout = read_layout(SHARED_DATA / name)
    for i in range(0, len(layout.frames), step):
        f = layout.frames[i]
        fr = make_frame(f.image, f.depth, f.pose, layout.intrinsics, depth_scale=layout.depth_scale or 1000.0,
                        name=f.name)
        yield fr.rgb, fr.depth_m, fr.pose, fr.intrinsics


def synthetic_frames(seed: int, n_frames: int, kinect_noise: bool = True, photos: bool = False):
    from pipeline.camera import Intrinsics
    from scenegen import generate_scene

    scene = generate_scene(seed, n_frames=n_frames, kinect_noise=kinect_noise, photos=photos)
    k = Intrinsics(*scene.intrinsics)
    for f in scene.frames:
        yield f.rgb, f.depth_m, f.pose, k
