"""Session smoothing's cost per frame (issue 17): Ours4 (the road-graph particle filter, its
particles serialised into the session every frame) against Ours3 and no session, through
app.runtime.service.localize, the code /v1/localize and /v1/stream run.

    python bench/smoothing.py --world-dir DIR [--frames 120] [--out bench/results/smoothing.json]

DIR is a built served world (the layout tests/app/serving_world.py builds and
NAVLOC_TEST_SERVED_DIR keeps: prepared/map.json, prepared/manifest.json, localizer/ with
checkpoint.pt, config.json, serving.json). The runtime is the real one (MapCache, ModelCache on
local blobs, in-process sessions), the rows transient ORM objects (no database: the figures
are the smoothing's, not a query's). Frames are a training drive's, 5 per second, one session
per mode, timed one after the other in interleaved blocks so each mode sees the same machine
load. Figures: p50 / p90 ms per frame per mode, the ratios ours4 / ours3 and ours4 / none,
the share of frames localized and their median distance from the drive's labelled position
(the map-refined GPS labels the net trained on; the served net is a few dozen steps old, so
this says what each mode answers, not the method's accuracy: that is bench/localize.py), and
the session state's JSON size after the run (what Redis stores per session).
"""

import argparse
import json
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from app.models import Area, MapVersion, ModelVersion
from app.runtime.maps import MAP_DOCUMENT, MapCache
from app.runtime.models import RUN_FILES, ModelCache
from app.runtime.service import Runtime, Serving, localize
from app.runtime.sessions import MemorySessions
from app.storage import LocalStorage
from ml.data.frames import FrameStore
from ml.data.record import read_manifest

MODES = ("none", "ours3", "ours4")
BLOCK = 10  # frames per mode per block


def _serving(world: Path, store_root: Path) -> tuple[Runtime, Serving]:
    storage = LocalStorage(store_root / "blobs")
    storage.put_file("map.json", world / "prepared" / "map.json")
    files = {}
    for name in RUN_FILES:
        storage.put_file(f"localizer/{name}", world / "localizer" / name)
        files[name] = {"storage_key": f"localizer/{name}"}
    area = Area(id="bench-area", fleet_id="bench", name="town")
    active = MapVersion(id="bench-map", area_id=area.id, version=1)
    active.files = {MAP_DOCUMENT: {"storage_key": "map.json"}}
    model = ModelVersion(
        id="bench-localizer",
        kind="localizer",
        config_name="seg",
        version=1,
        map_version=1,
        files=files,
    )
    runtime = Runtime(
        MapCache(storage), ModelCache(storage, store_root / "models"), MemorySessions()
    )
    loaded = runtime.maps.get(active.id, "map.json")
    return runtime, Serving(area, active, loaded, model, loaded)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world-dir", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--out", type=Path, default=Path("bench/results/smoothing.json"))
    args = parser.parse_args()
    records = read_manifest(args.world_dir / "prepared" / "manifest.json")
    record = next(r for r in records if r.split == "train")
    store = FrameStore(record.frames_dir)
    labels = np.load(args.world_dir / "prepared" / "labels" / f"{record.drive_id}.npz")
    n = min(args.frames, len(store))
    frames = [(np.ascontiguousarray(np.asarray(store[i][0])), float(store[i][2])) for i in range(n)]
    # Each frame's labelled position: the label nearest in time.
    label_t = np.asarray(labels["t_s"], np.float64)
    near = [int(np.argmin(np.abs(label_t - t))) for _, t in frames]
    # None where the label has no pose (state_valid false: before the annotation's first fix).
    truth = [
        (float(labels["x_m"][j]), float(labels["y_m"][j])) if labels["state_valid"][j] else None
        for j in near
    ]
    with tempfile.TemporaryDirectory() as tmp:
        runtime, serving = _serving(args.world_dir, Path(tmp))
        sessions = {m: f"bench:{m}:{uuid.uuid4().hex}" for m in MODES}
        # Warm-up: the model and the filter's map table load once per process.
        localize(serving, runtime, frames[0][0], None, None, 0.0)
        localize(serving, runtime, frames[0][0], "warm", "warm", 0.0, "ours4")
        ms: dict[str, list[float]] = {m: [] for m in MODES}
        localized = {m: 0 for m in MODES}
        err_m: dict[str, list[float]] = {m: [] for m in MODES}
        for start in range(0, n, BLOCK):
            for mode in MODES:
                key = None if mode == "none" else sessions[mode]
                smoothing = None if mode == "none" else mode
                for k, (image, t_s) in enumerate(frames[start : start + BLOCK], start):
                    t0 = time.perf_counter()
                    got = localize(serving, runtime, image, key, key, t_s, smoothing)
                    ms[mode].append((time.perf_counter() - t0) * 1e3)
                    pos = got.read.position
                    if pos is None:
                        continue
                    localized[mode] += 1
                    label = truth[k]
                    if label is not None:
                        err_m[mode].append(float(np.hypot(pos.x_m - label[0], pos.y_m - label[1])))
        states = {m: runtime.sessions.get(sessions[m]) or {} for m in ("ours3", "ours4")}
        state_bytes = {m: len(json.dumps(s)) for m, s in states.items()}
        # Of which the particles (the rest: the recent answers and the navigator's gray frames).
        state_bytes["ours4_particles"] = len(json.dumps(states["ours4"].get("ours4")))

    def pct(values: list[float], q: float) -> float:
        return round(float(np.percentile(values, q)), 3)

    result: dict[str, Any] = {
        "frames": n,
        "per_frame_ms": {m: {"p50": pct(ms[m], 50), "p90": pct(ms[m], 90)} for m in MODES},
        "ratio_p50": {
            "ours4_over_ours3": round(
                statistics.median(ms["ours4"]) / statistics.median(ms["ours3"]), 3
            ),
            "ours4_over_none": round(
                statistics.median(ms["ours4"]) / statistics.median(ms["none"]), 3
            ),
        },
        "localized_share": {m: round(localized[m] / n, 3) for m in MODES},
        "median_m_from_label": {
            m: round(statistics.median(err_m[m]), 2) if err_m[m] else None for m in MODES
        },
        "session_state_bytes": state_bytes,
        "command": f"python bench/smoothing.py --world-dir {args.world_dir} --frames {args.frames}",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
