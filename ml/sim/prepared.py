"""A simulated world made ready for training: what the product's jobs would make of it.

    prepare_world(world_dir, out_dir, config) -> out_dir / manifest.json

Each uploaded drive is annotated by the same step as the annotate.drive job (frames + GPS-only
labels), the area map is built from all drives' GPS on the world's true intersections (the
paper's admin-given centre-and-radius discs, § Analytical Map Representation), and each
drive's labels are refined against that map, as the map.build job does. The nets train on
these labels, never on the world's truth; the truth is kept apart, per frame, for scoring:

    out_dir/manifest.json          DriveRecords (ml.data.record): train and test drives
    out_dir/map.json               the map document (ml.roadmap.mapjson), area frame
    out_dir/map_build/             ml.roadmap.build_area_map's folder (as the map.build job)
    out_dir/drives/<drive>/        annotate_drive's output (frames/, labels.npz, report.json)
    out_dir/labels/<drive>.npz     labels refined against the map, area frame
    out_dir/truth/<drive>.npz      per frame: true_x_m, true_y_m, true_heading_rad, occluded

Idempotent: every step skips work already done for the same inputs (annotate_drive's input
key; the map and refined labels are rebuilt only when missing).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ml.data.record import DriveRecord, write_manifest
from ml.drive_annotation import LABELS, REPORT, DriveAnnotationConfig, annotate_drive
from ml.frames import FramesConfig
from ml.geo import LocalFrame
from ml.gps import parse_gps
from ml.roadmap.build import (
    MAP_JSON,
    AreaDrive,
    AreaFrame,
    AreaMapConfig,
    AreaMapResult,
    AreaNodes,
    build_area_map,
)
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection
from ml.track import Track

FloatArray = npt.NDArray[np.float64]
Progress = Callable[[str], None]

MANIFEST = "manifest.json"
MAP = "map.json"
BUILD = "map_build"  # ml.roadmap.build's folder (map, corrections, refined labels, result)
WHOLE_WORLD_M = (-1e7, -1e7, 1e7, 1e7)  # the world is one area
# A junction disc is the paved shape's extent plus the GPS error, clipped (bench/map_world.py).
GPS_MARGIN_M = 5.0
MIN_RADIUS_M = 10.0
MAX_RADIUS_M = 25.0
DEFAULT_RADIUS_M = 8.0


def training_frames() -> FramesConfig:
    """Frames sized for nets that train on 2 CPU cores: 5 frames/s, RGB 160x90, gray 96x54,
    three past frames over the last 2 s on the 5 fps grid (paper § Learning to Navigate)."""
    return FramesConfig(
        sample_fps=5.0,
        rgb_sizes_px=((160, 90),),
        gray_size_px=(96, 54),
        past_offsets_s=(0.6, 1.2, 2.0),
    )


@dataclass(frozen=True)
class PrepareConfig:
    annotation: DriveAnnotationConfig = field(
        default_factory=lambda: DriveAnnotationConfig(frames=training_frames())
    )
    map_build: MapBuildConfig = field(default_factory=MapBuildConfig)


@dataclass(frozen=True)
class _Drive:
    name: str
    video: Path
    track: Track
    start_s: float
    hfov_deg: float


def true_nodes(world_dir: Path) -> tuple[LocalFrame, list[Intersection]]:
    """The world's intersections as an admin would give them (centre and radius), and the
    area frame centred on them."""
    from ml.sim.world import make_town  # the town is loaded only to size the discs

    doc = json.loads((world_dir / "truth" / "town" / "nodes.geojson").read_text())
    lonlat = np.array([f["geometry"]["coordinates"] for f in doc["features"]], dtype=np.float64)
    frame = LocalFrame(float(lonlat[:, 1].mean()), float(lonlat[:, 0].mean()))
    x, y = frame.to_local(lonlat[:, 1], lonlat[:, 0])
    cfg = json.loads((world_dir / "world.json").read_text())["config"]
    town = make_town(cfg["town"], cfg["seed"], world_dir / "truth" / "town")
    nodes = []
    for f, nx, ny in zip(doc["features"], x, y, strict=True):
        node = f["properties"]["node"]
        shape = town.junction_shapes_m.get(node)
        centre = np.asarray(town.junctions_m[node]) if node in town.junctions_m else None
        radius = DEFAULT_RADIUS_M
        if shape is not None and len(shape) and centre is not None:
            extent = float(np.max(np.linalg.norm(np.asarray(shape) - centre, axis=1)))
            radius = float(np.clip(extent + GPS_MARGIN_M, MIN_RADIUS_M, MAX_RADIUS_M))
        nodes.append(Intersection(node, float(nx), float(ny), radius))
    return frame, nodes


def _drives(world_dir: Path, names: set[str] | None = None) -> list[_Drive]:
    """The world's uploaded drives (only `names` when given: a drive still being simulated
    has no metadata yet)."""
    out = []
    for folder in sorted((world_dir / "uploads").glob("drive_*")):
        if names is not None and folder.name not in names:
            continue
        meta = json.loads((folder / "metadata.json").read_text())
        out.append(
            _Drive(
                name=folder.name,
                video=folder / meta["video_file"],
                track=parse_gps((folder / meta["gps_file"]).read_bytes()),
                start_s=datetime.fromisoformat(meta["started_at"]).timestamp(),
                hfov_deg=float(meta["camera"]["hfov_deg"]),
            )
        )
    return out


def _columns(path: Path) -> dict[str, FloatArray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    keep = ("t_s", "lat_deg", "lon_deg", "heading_rad", "speed_mps", "truck_ahead")
    return {k: np.array([float(r[k]) for r in rows]) for k in keep}


def frame_truth(
    poses_csv: Path, video_t_s: FloatArray, frame: LocalFrame
) -> dict[str, FloatArray | npt.NDArray[np.bool_]]:
    """The world's truth at each sampled frame (video clock): pose in the area frame, and
    `occluded` where a large vehicle is right ahead (the paper's failure case)."""
    poses = _columns(poses_csv)
    tx, ty = frame.to_local(poses["lat_deg"], poses["lon_deg"])
    heading = np.interp(video_t_s, poses["t_s"], np.unwrap(poses["heading_rad"]))
    # Nearest rendered frame, not interpolation: the flag is a per-frame fact.
    nearest = np.clip(np.searchsorted(poses["t_s"], video_t_s), 0, poses["t_s"].size - 1)
    return {
        "t_video_s": video_t_s,
        "true_x_m": np.interp(video_t_s, poses["t_s"], tx),
        "true_y_m": np.interp(video_t_s, poses["t_s"], ty),
        "true_heading_rad": np.angle(np.exp(1j * heading)),
        "true_speed_mps": np.interp(video_t_s, poses["t_s"], poses["speed_mps"]),
        "occluded": poses["truck_ahead"][nearest] > 0.5,
    }


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, path)


def _build_map(
    drives: list[_Drive],
    frame: LocalFrame,
    nodes: list[Intersection],
    config: MapBuildConfig,
    out_dir: Path,
) -> AreaMapResult:
    """The area map from every drive's GPS and GPS-only labels, by the map.build job's own
    step (ml.roadmap.build) on the world's true nodes; the map document is copied to MAP."""
    annotated = [
        AreaDrive(
            d.name,
            d.track,
            out_dir / "drives" / d.name / LABELS,
            out_dir / "drives" / d.name / REPORT,
        )
        for d in drives
    ]
    area = AreaFrame("benchmark", frame, WHOLE_WORLD_M)
    known = AreaNodes(accepted=tuple(nodes), known=tuple(nodes), next_node_number=1)
    # The paper's map: segments between the given nodes only. The planned campaign drives
    # every road end to end, so the build's waypoints (for trips shorter than a road) are not
    # needed, and the benchmark tables stay measured on the map they were measured on.
    conf = AreaMapConfig(build=config, waypoint_split_m=0.0)
    build_dir = build_area_map(conf, annotated, known, area, out_dir / BUILD)
    shutil.copyfile(build_dir / MAP_JSON, out_dir / MAP)
    return AreaMapResult.load(build_dir)


def complete_drives(world_dir: Path) -> list[str]:
    """Drives the simulator has finished (its truth.json is written last)."""
    return sorted(p.parent.name for p in (Path(world_dir) / "truth").glob("drive_*/truth.json"))


def annotate_world_drives(
    drives: list[_Drive] | Path, out_dir: Path, config: PrepareConfig, say: Progress = print
) -> None:
    """Annotate drives (or every complete drive of a world folder) into out_dir/drives; a
    drive already annotated with the same inputs is skipped (annotate_drive's key)."""
    if isinstance(drives, Path):
        drives = _drives(drives, set(complete_drives(drives)))
    for i, drive in enumerate(drives):
        say(f"annotating {drive.name} ({i + 1}/{len(drives)})")
        annotation = config.annotation.with_camera(drive.hfov_deg)
        target = Path(out_dir) / "drives" / drive.name
        annotate_drive(annotation, drive.video, drive.track, drive.start_s, target)


def prepare_world(
    world_dir: Path, out_dir: Path, config: PrepareConfig | None = None, say: Progress = print
) -> Path:
    """Annotate, map and refine a simulated world (module docstring); returns the manifest."""
    config = config or PrepareConfig()
    world_dir, out_dir = Path(world_dir), Path(out_dir)
    for sub in ("drives", "labels", "truth"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    split = json.loads((world_dir / "split.json").read_text())
    test_names = set(split["test"])
    frame, nodes = true_nodes(world_dir)
    drives = _drives(world_dir)
    annotate_world_drives(drives, out_dir, config, say)
    built = None
    if not (out_dir / MAP).is_file() or any(
        not (out_dir / "labels" / f"{d.name}.npz").is_file() for d in drives
    ):
        say(f"building the map on {len(nodes)} true nodes")
        built = _build_map(drives, frame, nodes, config.map_build, out_dir)
    records = []
    for drive in drives:
        annotated = out_dir / "drives" / drive.name
        report = json.loads((annotated / REPORT).read_text())
        labels_path = out_dir / "labels" / f"{drive.name}.npz"
        if built is not None:
            # Refined where the map build could estimate the drive's error, else GPS-only.
            refined = built.refined.get(drive.name)
            source = refined.path if refined is not None else annotated / LABELS
            with np.load(source) as npz:
                labels = {k: npz[k] for k in npz.files}
            _save_npz(labels_path, _to_area_frame(labels, frame))
        truth_path = out_dir / "truth" / f"{drive.name}.npz"
        if not truth_path.is_file():
            from ml.data.frames import FrameStore

            video_t_s = FrameStore(annotated / "frames").t_s - drive.start_s
            poses = world_dir / "truth" / drive.name / "poses.csv"
            _save_npz(truth_path, dict(frame_truth(poses, video_t_s, frame)))
        records.append(
            DriveRecord(
                drive_id=drive.name,
                frames_dir=annotated / "frames",
                labels_path=labels_path,
                map_version=1,
                split="test" if drive.name in test_names else "train",
                annotation_version=str(report.get("input_key", "")),
            )
        )
    manifest = out_dir / MANIFEST
    write_manifest(records, manifest)
    return manifest


def _to_area_frame(labels: dict[str, np.ndarray], frame: LocalFrame) -> dict[str, np.ndarray]:
    """Labels with positions in the area frame, through WGS84: refined labels keep their
    drive's own frame (ml/roadmap/refine.py), the nets and the map share the area's."""
    out = {k: np.array(v, copy=True) for k, v in labels.items()}
    out["x_m"], out["y_m"] = frame.to_local(labels["lat_deg"], labels["lon_deg"])
    out.setdefault("map_refined", np.zeros(labels["t_s"].size, dtype=bool))
    return out
