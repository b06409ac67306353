"""Video sequences: the previous well-localized frame of each live ``sequence_id``, bounded in count
and time, so a stream of frames can use DSM's temporal fusion.

Memory per live sequence: the previous frame's feature pyramid in float16 (15x20 + 30x40 + 60x80 cells
x 64 channels x 2 bytes = 0.8 MB) plus its pose; with the defaults (64 sequences per scene) a scene's
sequences hold at most ~52 MB. A sequence is forgotten after ``idle_s`` without a frame, when its
frame fails to localize, after a gap of more than ``max_gap_s`` between timestamps, and (least
recently used first) when a scene has more than ``max_per_scene`` live sequences.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics
from .correlation import Temporal
from .errors import InputError

ALPHA_OFFSET = 0.4


@dataclass
class SequenceState:
    scene_id: str
    feats: list[np.ndarray]       # float16
    pose: np.ndarray              # estimated camera-to-world of the previous frame
    intrinsics: Intrinsics
    mean_confidence: float
    inlier_ratio: float
    timestamp: float | None       # the client's, seconds
    seen: float                   # time.monotonic() of the last frame

    def temporal(self) -> Temporal:
        alpha = min(self.mean_confidence + ALPHA_OFFSET, 1.0)
        return Temporal([np.asarray(f, np.float32) for f in self.feats], self.pose, self.intrinsics, alpha)


class Sequences:
    def __init__(self, max_per_scene: int = 64, idle_s: float = 60.0, max_gap_s: float = 2.0,
                 min_inlier_ratio: float = 0.01):
        self.max_per_scene = max_per_scene
        self.idle_s = idle_s
        self.max_gap_s = max_gap_s
        self.min_inlier_ratio = min_inlier_ratio
        self._live: OrderedDict[str, SequenceState] = OrderedDict()
        self._owner: OrderedDict[str, tuple[str, float]] = OrderedDict()  # id -> (scene, last seen); survives resets
        self._lock = threading.Lock()

    def previous(self, sequence_id: str, scene_id: str, timestamp: float | None) -> SequenceState | None:
        """The state to fuse with, or None when the sequence is new, idle, broken by a gap."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            owner = self._owner.get(sequence_id)
            if owner is not None and owner[0] != scene_id:
                raise InputError("sequence_id", f"sequence {sequence_id!r} belongs to scene {owner[0]!r}; "
                                                f"use a new sequence_id for scene {scene_id!r}")
            self._owner[sequence_id] = (scene_id, now)
            self._owner.move_to_end(sequence_id)
            while len(self._owner) > 100 * self.max_per_scene:   # bounded even under id churn: LRU first
                self._owner.popitem(last=False)
            state = self._live.get(sequence_id)
            if state is None:
                return None
            if timestamp is not None and state.timestamp is not None and not (
                    0 <= timestamp - state.timestamp <= self.max_gap_s):
                del self._live[sequence_id]
                return None
            return state

    def update(self, sequence_id: str, state: SequenceState | None) -> None:
        """Record the frame just localized (or, with None, reset the sequence after a failure)."""
        with self._lock:
            if state is None or state.inlier_ratio < self.min_inlier_ratio:
                self._live.pop(sequence_id, None)
                return
            self._live[sequence_id] = state
            self._live.move_to_end(sequence_id)
            same = [k for k, s in self._live.items() if s.scene_id == state.scene_id]
            for k in same[:max(0, len(same) - self.max_per_scene)]:
                del self._live[k]

    def forget_scene(self, scene_id: str) -> None:
        with self._lock:
            for k in [k for k, s in self._live.items() if s.scene_id == scene_id]:
                del self._live[k]
            for k in [k for k, (sid, _) in self._owner.items() if sid == scene_id]:
                del self._owner[k]

    def __len__(self) -> int:
        return len(self._live)

    def _expire(self, now: float) -> None:
        for k in [k for k, s in self._live.items() if now - s.seen > self.idle_s]:
            del self._live[k]
        for k in [k for k, (_, seen) in self._owner.items() if now - seen > self.idle_s]:
            del self._owner[k]
