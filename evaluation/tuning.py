"""The tuning protocol: every scene a method's settings may be chosen on, run in one command.

The kitchen is the evaluation scene and is never tuned on (``../shared/data/README.md``); settings are
chosen here instead, on scenes that each hold one of the kitchen's difficulties:

* ``icl-far``, ``icl-far-sparse``: ICL living room 1, queries 0.8-1.05 m to the side of the nearest
  map frame and turned 22-33° from it (a map of every 2nd frame of 0-98, or every 6th of 0-96): first
  estimates far off, beyond the revisit rule's 0.5 m / 30°.
* ``icl-revisit``: ICL, the frames after a map of every 2nd of 0-104 within the revisit rule;
  ``icl-sparse``: a map of every 10th frame, the frames halfway between: sub-centimetre precision on
  exact data.
* ``tum``: TUM fr3 cabinet, alternate keyframes: a real Kinect, motion-capture truth, few keypoints.
* ``icl-revisit-blur``, ``tum-blur``: the same queries blurred as by a camera in motion
  (:mod:`evaluation.degrade`), the map left sharp: the kitchen's blurriest queries hold most of its
  misses within (1 cm, 1°).
* ``room-changed``: a generated room (seed 200009) whose second pass finds 4 objects moved, as the
  kitchen's changed table.
* ``room-kinect``: a generated room (seed 200008) whose depth was recorded 2.5 cm to the side and
  stored as the RGB camera's, as the kitchen's unregistered depth.

Usage::

    python -m evaluation.tuning --methods sparse,top1,dsm --out DIR           # every set
    python -m evaluation.tuning --methods dsm,dsm+covisible_keep=0 --sets tum,icl-far --out DIR
    python -m evaluation.tuning --methods sparse,dsm --keypoints aliked --out DIR2   # the scenes' keypoint layer
    python -m evaluation.tuning --compare OLD_DIR NEW_DIR                     # two runs, set by set

Each set's full result is ``DIR/<set>.json`` (``dsmloc bench --json``'s format) and the summary
table ``DIR/summary.md``. The generated rooms are written once into ``--rooms`` (default
``DIR/rooms``) and reused; they are deterministic in their seed. ``--compare`` pairs two runs query by
query: per set and method, the shares of each, how many queries only one of them gets within each
threshold (``evaluation.paired``'s counts, across runs instead of across methods), and how many came
closer or went further.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from model_export.datasets import SHARED_DATA, TRAINABLE
from pipeline.errors import DsmlocError
from pipeline.sparse import DEFAULT_KEYPOINTS, KEYPOINT_KINDS

from .bench import check_methods, json_ready, run_benchmark
from .metrics import POSE_THRESHOLDS, pose_key
from .paired import changes_table, run_changes

SPLITS = Path(__file__).resolve().parent / "splits"


@dataclass(frozen=True)
class TuningSet:
    """One scene of the protocol: a shared folder with a split of ours, or a generated room."""

    name: str
    scene: str | None = None          # folder under ../shared/data
    split: str | None = None          # file under evaluation/splits
    room: dict | None = None          # evaluation.synthetic.write_room's arguments
    query_blur: float = 0.0           # the queries blurred along a line this many pixels long (evaluation.degrade)

    def data_dir(self, rooms: Path) -> Path:
        return SHARED_DATA / self.scene if self.scene else rooms / f"room-{self.room['seed']}"


QUERY_BLUR_PX = 5.0
"""The blurred sets' motion blur, in pixels: ICL's Laplacian variance falls 4.5x with it on frame 10
(281 -> 62), and the kitchen's blurriest 5 % of queries stand 3.3x below its median (42 against 139;
docs/results/blur-studies.txt): at least as strong as the kitchen's worst."""

SETS = (
    TuningSet("icl-far", "icl_livingroom1", "icl_livingroom1_far.json"),
    TuningSet("icl-far-sparse", "icl_livingroom1", "icl_livingroom1_far_sparse_map.json"),
    TuningSet("icl-revisit", "icl_livingroom1", "icl_livingroom1_revisit.json"),
    TuningSet("icl-sparse", "icl_livingroom1", "icl_livingroom1_sparse_map.json"),
    TuningSet("tum", "tum_fr3_cabinet", "tum_fr3_cabinet_alternate.json"),
    TuningSet("icl-revisit-blur", "icl_livingroom1", "icl_livingroom1_revisit.json", query_blur=QUERY_BLUR_PX),
    TuningSet("tum-blur", "tum_fr3_cabinet", "tum_fr3_cabinet_alternate.json", query_blur=QUERY_BLUR_PX),
    TuningSet("room-changed", room={"seed": 200009, "frames": 240, "changes": 4}),
    TuningSet("room-kinect", room={"seed": 200008, "frames": 240, "depth_baseline": 0.025}),
)
BY_NAME = {s.name: s for s in SETS}


def select(names: str | None) -> list[TuningSet]:
    """The sets named (comma-separated), in the protocol's order; all of them for None."""
    if not names:
        return list(SETS)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in wanted if n not in BY_NAME]
    if unknown:
        raise ValueError(f"unknown tuning set(s) {', '.join(unknown)}; choose from {', '.join(BY_NAME)}")
    return [s for s in SETS if s.name in wanted]


def prepare(ts: TuningSet, rooms: Path) -> Path:
    """The set's data folder: the shared scene (a ``ValueError`` naming it where the clone has none),
    or the generated room, written on first use."""
    data = ts.data_dir(rooms)
    if ts.scene and ts.scene not in TRAINABLE:   # a guard for whoever edits SETS: the kitchen is evaluation only
        raise ValueError(f"{ts.scene} is not a trainable scene (shared/data/README.md): never a tuning set")
    if ts.scene:
        if not data.is_dir():
            raise ValueError(f"tuning set {ts.name} needs {data} (the shared data; DSMLOC_SHARED_DATA "
                             "points elsewhere)")
        return data
    if not (data / "split.json").is_file():
        from .synthetic import write_room

        write_room(out=data, **ts.room)
    return data


def run(methods: list[str], sets: list[TuningSet], out: Path, rooms: Path | None = None,
        limit_queries: int | None = None, log=None, keypoints: str = DEFAULT_KEYPOINTS) -> dict[str, dict]:
    """Benchmark ``methods`` on every set; each result written to ``out/<set>.json`` as it finishes,
    the summary to ``out/summary.md``. Returns ``{set: result}``. ``limit_queries``: the first N of
    each set's queries, a smoke run (a setting is chosen on all of them). ``keypoints``: every set's
    scene's keypoint layer (``run_benchmark``'s)."""
    from pipeline.models import load_models

    say = log or (lambda _m: None)
    rooms = rooms or out / "rooms"
    check_methods(methods)
    out.mkdir(parents=True, exist_ok=True)
    # the shared folders checked first, so that a missing one fails before a room is generated or a set run
    data = {ts.name: prepare(ts, rooms) for ts in sets if ts.scene}
    data.update({ts.name: prepare(ts, rooms) for ts in sets if not ts.scene})
    models = load_models()
    results = {}
    for ts in sets:
        say(f"{ts.name}: {data[ts.name]}")
        split = SPLITS / ts.split if ts.split else None
        result = json_ready(run_benchmark(data[ts.name], methods, split=split, limit_queries=limit_queries,
                                          models=models, keypoints=keypoints, query_blur=ts.query_blur))
        (out / f"{ts.name}.json").write_text(json.dumps(result, indent=1, allow_nan=False))
        results[ts.name] = result
    (out / "summary.md").write_text(summary_table(results) + "\n")
    return results


def _pct(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def summary_table(results: dict[str, dict]) -> str:
    """One row per set and method: median error, the shares within the first three thresholds, p50;
    above it, the keypoint layer the sets' scenes were registered with."""
    head = (["set", "method", "queries", "median cm / °"]
            + [f"({100 * t:g} cm, {r:g}°)" for t, r in POSE_THRESHOLDS[:3]] + ["p50 ms"])
    rows = [head, ["---"] * len(head)]
    for name, result in results.items():
        for m, s in result["summary"].items():
            if "skipped" in s:
                rows.append([name, m, "-", f"skipped: {s['skipped']}"] + [""] * 4)
                continue
            med = "-" if s["median_t_cm"] is None else f"{s['median_t_cm']:.2f} / {s['median_r_deg']:.2f}"
            rows.append([name, m, str(s["n_queries"]), med]
                        + [_pct(s[pose_key(t, r)]) for t, r in POSE_THRESHOLDS[:3]]
                        + ["-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.0f}"])
    kinds = sorted({r["config"].get("keypoints", DEFAULT_KEYPOINTS) for r in results.values()})
    return "\n".join([f"Keypoints: {', '.join(kinds)}", ""] + ["| " + " | ".join(r) + " |" for r in rows])


def load_run(folder: Path) -> dict[str, dict]:
    """A run's results by set name, as :func:`run` wrote them, in the protocol's order."""
    order = {s.name: i for i, s in enumerate(SETS)}
    paths = sorted(folder.glob("*.json"), key=lambda f: (order.get(f.stem, len(SETS)), f.stem))
    found = {f.stem: json.loads(f.read_text()) for f in paths}
    if not found:
        raise ValueError(f"{folder}: no tuning results (<set>.json) there")
    return found


def compare(old: dict[str, dict], new: dict[str, dict]) -> str:
    """Set by set, :func:`evaluation.paired.run_changes` of the two runs as one table."""
    return changes_table(["set", "method"], [([name, c["method"]], c) for name in new if name in old
                                             for c in run_changes(old[name], new[name])])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Sets: " + ", ".join(BY_NAME))
    ap.add_argument("--methods", default="sparse,top1,dsm", help="comma-separated (default: %(default)s)")
    ap.add_argument("--sets", help="comma-separated tuning sets (default: all)")
    ap.add_argument("--out", type=Path, help="folder for each set's JSON and summary.md")
    ap.add_argument("--rooms", type=Path, help="where the generated rooms are kept (default: OUT/rooms)")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"), help="pair two runs' folders")
    ap.add_argument("--limit-queries", type=int, metavar="N",
                    help="the first N queries of each set: a smoke run (settings are chosen on all of them)")
    ap.add_argument("--keypoints", choices=tuple(KEYPOINT_KINDS), default=DEFAULT_KEYPOINTS,
                    help="every set's scene's keypoint layer (default: %(default)s)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    args = ap.parse_args(argv)
    try:
        if args.compare:
            print(compare(*(load_run(f) for f in args.compare)))
            return 0
        if args.out is None:
            ap.error("--out DIR is needed (or --compare OLD NEW)")
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        results = run(methods, select(args.sets), args.out, args.rooms, args.limit_queries,
                      None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True)), args.keypoints)
    except (ValueError, OSError, DsmlocError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary_table(results))
    print(f"wrote {args.out}/summary.md and one <set>.json per set")
    return 0


if __name__ == "__main__":
    sys.exit(main())
