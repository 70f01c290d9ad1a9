"""One area's map build, as one pipeline step (DESIGN.md convention 2; issue 6, issue 14).

drives' GPS tracks (+ their GPS-only labels) + the area's nodes + its frame -> under out_dir:
the map document, its centreline GeoJSON and PNG, each drive's estimated slow GPS error
(corrections.npz), each drive's labels refined by the map (refined/<drive>.npz), and
result.json (stats, node proposals, which labels each refined file came from). Written to a
temp name and renamed; a rerun for the same inputs and config returns at once.

Node ids: proposals near a node the area already knows keep its id; the others are named
`n<k>` from `AreaNodes.next_node_number` up, so the caller's counter of ids handed out moves
to `AreaMapResult.next_node_number` (an id is never reused for another place). The map
also holds the build's waypoints (`w<k>`, AreaMapConfig.waypoint_split_m): degree-2 nodes
along long roads, which are not the area's nodes and are not proposed.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import shutil
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from ml.annotate import AnnotateConfig
from ml.geo import LocalFrame
from ml.roadmap.align import build_map_aligned, join_stats
from ml.roadmap.evidence import BranchConfig
from ml.roadmap.export import centreline_geojson
from ml.roadmap.fit import MapBuildConfig
from ml.roadmap.graph import Intersection, NodeIndex
from ml.roadmap.mapjson import map_json_bytes, road_map_to_json
from ml.roadmap.plots import map_over_traces_png
from ml.roadmap.proposals import (
    ProposalConfig,
    match_node_ids,
    propose_nodes,
    track_skeleton,
    waypoints,
)
from ml.roadmap.refine import (
    DriveCorrection,
    clip_passes,
    corrections_npz,
    drive_corrections,
    refine_labels,
    sampled_passes,
)
from ml.track import Track, write_track_csv

MAP_JSON: Final = "map.json"
MAP_GEOJSON: Final = "map.geojson"
MAP_PNG: Final = "map.png"
CORRECTIONS: Final = "corrections.npz"
REFINED_DIR: Final = "refined"
RESULT: Final = "result.json"  # written last: a folder with it is complete

MAP_SAMPLE_DT_S: Final = 0.1  # smoothed tracks sampled densely: ~1 m apart at town speeds

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class AreaMapConfig:
    build: MapBuildConfig = field(default_factory=MapBuildConfig)
    proposal: ProposalConfig = field(default_factory=ProposalConfig)
    sample_dt_s: float = MAP_SAMPLE_DT_S
    # A trace's gap (never bridged) is a fix interval longer than this many times its own
    # median interval, and at least the annotation's 5 s (CleanConfig.max_gap_s), at most
    # max_gap_s: a logger writing a fix every 10-30 s has no gap at every fix, and the
    # smoother then draws the car's path between fixes instead of no road at all.
    gap_factor: float = 2.5
    max_gap_s: float = 60.0
    # Degree-2 nodes every this much along the roads the tracks' skeleton draws, between the
    # map's nodes (proposed or accepted; ml.roadmap.proposals.waypoints); 0: none. Simulated
    # trips of ~0.8 km (bench/map_real.py), GEO / TOPO F1 at 0 / 100 / 150 / 200 m: Helsinki
    # 1 Hz 0.58 / 0.47, 0.92 / 0.82, 0.93 / 0.87, 0.93 / 0.89; grid 0.95 / 0.91, 0.98 / 0.96,
    # -, 0.97 / 0.96 (with the 2-trace skeleton of the time). 150 m chosen there, Berlin
    # and Chicago then measured once.
    waypoint_split_m: float = 150.0
    # On proposed nodes (no admin list), nodes are also added where a road driven once or
    # twice leaves a confirmed one (ml.roadmap.evidence.branch_points), unless build.branch
    # says otherwise: Chicago, rare roads judged, GEO / TOPO F1 0.589 / 0.540 -> 0.620 / 0.563.
    # An admin's list is the admin's word: no node is added to it.
    branch_proposed: BranchConfig | None = field(default_factory=BranchConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_dt_s) and 0 < self.sample_dt_s <= 1.0):
            raise ValueError(f"sample_dt_s must be in (0, 1] s, got {self.sample_dt_s}")
        if not (self.gap_factor > 0 and math.isfinite(self.max_gap_s) and self.max_gap_s > 0):
            raise ValueError("gap_factor and max_gap_s must be > 0")
        if not (math.isfinite(self.waypoint_split_m) and self.waypoint_split_m >= 0):
            raise ValueError(f"waypoint_split_m must be >= 0, got {self.waypoint_split_m}")


@dataclass(frozen=True)
class AreaFrame:
    """The area: its id (named in the map document), local frame and box in that frame."""

    area_id: str
    frame: LocalFrame
    box_m: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = self.box_m
        if not self.area_id:
            raise ValueError("area_id must not be empty")
        if not (all(math.isfinite(v) for v in self.box_m) and x0 < x1 and y0 < y1):
            raise ValueError(
                f"box_m must be finite with x_min < x_max, y_min < y_max: {self.box_m}"
            )


@dataclass(frozen=True)
class AreaNodes:
    accepted: tuple[Intersection, ...]  # the admin's word: the build uses these when given
    known: tuple[Intersection, ...]  # every node the area has a place for (accepted, proposed)
    next_node_number: int  # the first `n<k>` id not yet handed out in this area

    def __post_init__(self) -> None:
        if self.next_node_number < 1:
            raise ValueError(f"next_node_number must be >= 1, got {self.next_node_number}")
        object.__setattr__(self, "accepted", tuple(self.accepted))
        object.__setattr__(self, "known", tuple(self.known))


@dataclass(frozen=True)
class AreaDrive:
    """One drive of the area: its normalized track and, when annotated, its GPS-only labels
    (labels.npz) and the report naming their local frame (ml.drive_annotation)."""

    drive_id: str
    track: Track
    labels_path: Path | None = None
    report_path: Path | None = None

    def __post_init__(self) -> None:
        if not self.drive_id:
            raise ValueError("drive_id must not be empty")
        if (self.labels_path is None) != (self.report_path is None):
            raise ValueError(f"drive {self.drive_id}: give both labels_path and report_path")


@dataclass(frozen=True)
class RefinedFile:
    path: Path  # refined/<drive>.npz under out_dir
    source_sha256: str  # sha256 of the GPS-only labels file it refined
    frames_refined: int


@dataclass(frozen=True)
class AreaMapResult:
    """result.json of a finished build, paths under its out_dir."""

    input_key: str
    node_source: str  # "accepted" | "proposed": which nodes the map was fitted between
    stats: dict[str, Any]
    proposed: list[Intersection]  # with their final ids
    next_node_number: int
    refined: dict[str, RefinedFile]  # drive id -> its refined labels

    @classmethod
    def load(cls, out_dir: Path) -> AreaMapResult:
        data = json.loads((Path(out_dir) / RESULT).read_text())
        return cls(
            input_key=str(data["input_key"]),
            node_source=str(data["node_source"]),
            stats=data["stats"],
            proposed=[Intersection(**n) for n in data["proposed"]],
            next_node_number=int(data["next_node_number"]),
            refined={
                drive_id: RefinedFile(
                    Path(out_dir) / r["file"], str(r["source_sha256"]), int(r["frames_refined"])
                )
                for drive_id, r in data["refined"].items()
            },
        )


class AreaMapError(ValueError):
    """The drives do not make a map. `proposed` holds the nodes found before it gave up (the
    caller still shows them to the admin), or None when it gave up before proposing."""

    def __init__(
        self,
        message: str,
        proposed: Sequence[Intersection] | None = None,
        next_node_number: int | None = None,
    ) -> None:
        super().__init__(message)
        self.proposed = None if proposed is None else list(proposed)
        self.next_node_number = next_node_number


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _input_key(
    conf: AreaMapConfig, drives: Sequence[AreaDrive], nodes: AreaNodes, area: AreaFrame
) -> str:
    digest = hashlib.sha256()
    digest.update(repr((conf, nodes, area.area_id, area.box_m, area.frame.to_dict())).encode())
    for drive in drives:
        digest.update(f"{drive.drive_id}:".encode())
        digest.update(hashlib.sha256(write_track_csv(drive.track)).digest())
        if drive.labels_path is not None and drive.report_path is not None:
            digest.update(f"{_sha256_file(drive.labels_path)}:".encode())
            digest.update(_sha256_file(drive.report_path).encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class _Pieces:
    """The drives' smoothed passes inside the area, one piece per run inside its box."""

    owners: list[str]  # drive id of each piece
    times_s: list[np.ndarray]  # GPS-clock times (K,)
    xy_m: list[np.ndarray]  # area frame (K, 2)


def _pieces(
    conf: AreaMapConfig, drives: Sequence[AreaDrive], area: AreaFrame, say: Progress
) -> _Pieces:
    out = _Pieces([], [], [])
    for i, drive in enumerate(drives):
        passes = sampled_passes(
            drive.track, area.frame, conf.sample_dt_s, _trace_config(conf, drive.track)
        )
        for t, xy in clip_passes(passes, area.box_m):
            out.owners.append(drive.drive_id)
            out.times_s.append(t)
            out.xy_m.append(xy)
        say(0.4 * (i + 1) / len(drives), f"smoothed drive {i + 1}")
    return out


def _trace_config(conf: AreaMapConfig, track: Track) -> AnnotateConfig:
    """The annotation's cleaning with the gap scaled to the trace's rate (AreaMapConfig)."""
    base = AnnotateConfig()
    dt = np.diff(track.t_s)
    dt = dt[dt > 0]
    if dt.size == 0:
        return base
    gap_s = min(max(base.clean.max_gap_s, conf.gap_factor * float(np.median(dt))), conf.max_gap_s)
    return replace(base, clean=replace(base.clean, max_gap_s=gap_s))


def node_id(number: int) -> str:
    """The id of an area's number-th node, as the API names an admin's new node
    (app.areas.take_node_id); numbers are never reused within an area."""
    return f"n{number}"


def _named_proposals(
    conf: AreaMapConfig, nodes: AreaNodes, tracks: list[np.ndarray], lines: list[np.ndarray]
) -> tuple[list[Intersection], int]:
    """Proposals with the ids of the known nodes near them, the rest named n<k> afresh;
    and the next free number."""
    proposed = match_node_ids(nodes.known, propose_nodes(tracks, conf.proposal, lines=lines))
    known_ids = {n.node_id for n in nodes.known}
    number = nodes.next_node_number
    named = []
    for node in proposed:
        if node.node_id not in known_ids:
            node = Intersection(node_id(number), node.x_m, node.y_m, node.radius_m)
            number += 1
        named.append(node)
    return named, number


def _refine(
    drives: Sequence[AreaDrive],
    corrections: dict[str, DriveCorrection],
    area: AreaFrame,
    tmp: Path,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Each drive's labels with its slow GPS error (as the map build estimated it) taken off,
    written as refined/<drive>.npz; the files' entries and counts for the stats."""
    entries: dict[str, dict[str, Any]] = {}
    n_drives, frames, refined, shift_m2 = 0, 0, 0, 0.0
    for drive in drives:
        correction = corrections.get(drive.drive_id)
        if correction is None or drive.labels_path is None or drive.report_path is None:
            continue
        report = json.loads(drive.report_path.read_text())
        raw = drive.labels_path.read_bytes()
        with np.load(io.BytesIO(raw)) as npz:
            labels = {k: npz[k] for k in npz.files}
        label_frame = LocalFrame.from_dict(report["local_frame"])
        out = refine_labels(labels, label_frame, correction, area.frame)
        moved = out["map_refined"]
        shift_m2 += float(
            np.sum((out["x_m"][moved] - labels["x_m"][moved]) ** 2)
            + np.sum((out["y_m"][moved] - labels["y_m"][moved]) ** 2)
        )
        name = f"{REFINED_DIR}/{drive.drive_id}.npz"
        buf = io.BytesIO()
        arrays: dict[str, Any] = out
        np.savez_compressed(buf, **arrays)
        (tmp / name).write_bytes(buf.getvalue())
        entries[drive.drive_id] = {
            "file": name,
            # Which labels were refined: they stand for the drive's labels only while these
            # are still its labels (a re-annotation makes them stale, ml.data.labels).
            "source_sha256": hashlib.sha256(raw).hexdigest(),
            "frames_refined": int(moved.sum()),
        }
        n_drives += 1
        frames += int(labels["state_valid"].sum())
        refined += int(moved.sum())
    counts = {
        "drives": n_drives,
        "frames": frames,
        "frames_refined": refined,
        "shift_rms_m": round(math.sqrt(shift_m2 / refined), 3) if refined else 0.0,
    }
    return entries, counts


def _track_km(tracks: list[np.ndarray]) -> float:
    metres = sum(float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1))) for t in tracks)
    return round(metres / 1000.0, 3)


def _build_into(
    conf: AreaMapConfig,
    drives: Sequence[AreaDrive],
    nodes: AreaNodes,
    area: AreaFrame,
    tmp: Path,
    say: Progress,
) -> dict[str, Any]:
    """The map's files under tmp; returns result.json's content (without the input key)."""
    pieces = _pieces(conf, drives, area, say)
    tracks = pieces.xy_m
    say(0.4, "proposing nodes")
    # The skeleton serves the skeleton proposals and the waypoints; neither may want it.
    needs_lines = conf.proposal.source != "events" or conf.waypoint_split_m > 0
    lines = track_skeleton(tracks, conf.proposal) if needs_lines else []
    proposed, next_number = _named_proposals(conf, nodes, tracks, lines)
    use, node_source = (
        (list(nodes.accepted), "accepted") if nodes.accepted else (proposed, "proposed")
    )
    if not use:
        raise AreaMapError(
            f"area {area.area_id}: no nodes given and none found in the tracks",
            proposed,
            next_number,
        )
    # The build's own: in the map, not among the area's nodes or proposals.
    split, proposal = conf.waypoint_split_m, conf.proposal
    between = waypoints(lines, use, split, proposal.skeleton_radius_m, proposal.skeleton_join_m)
    say(0.5, f"fitting segments between {len(use)} nodes and {len(between)} waypoints")
    use = use + between
    build = conf.build
    if node_source == "proposed" and build.branch is None:
        build = replace(build, branch=conf.branch_proposed)
    road_map, aligned = build_map_aligned(tracks, NodeIndex.build(use), build)
    if not road_map.segments:
        raise AreaMapError(
            f"area {area.area_id}: no road between two nodes was driven", proposed, next_number
        )
    joins = join_stats(road_map.segments)
    stats: dict[str, Any] = {
        "drives": len(drives),
        "track_km": _track_km(tracks),
        "nodes": len(road_map.nodes.nodes),
        "proposed_nodes": len(proposed),
        "waypoints": len(between),
        "roads": len(road_map.roads()),
        "turns": len(road_map.turns()),
        "road_km": round(sum(road_map.segments[r].length_m for r in road_map.roads()) / 1000, 3),
        "join_max_gap_m": joins.max_gap_m,
        "join_max_kink_deg": joins.max_kink_deg,
    }
    say(0.8, "writing the map documents")
    # The document's stats are the map's own: refined_labels is added after, for the version.
    doc = road_map_to_json(road_map, area.frame, {"area_id": area.area_id, "stats": stats})
    (tmp / MAP_JSON).write_bytes(map_json_bytes(doc))
    geojson = centreline_geojson(road_map, area.frame, use)
    (tmp / MAP_GEOJSON).write_bytes(json.dumps(geojson, sort_keys=True).encode())
    (tmp / MAP_PNG).write_bytes(map_over_traces_png(road_map, tracks))
    say(0.9, "refining the drives' labels against the map")
    corrections = drive_corrections(pieces.owners, pieces.times_s, tracks, aligned)
    (tmp / CORRECTIONS).write_bytes(corrections_npz(corrections, area.frame))
    (tmp / REFINED_DIR).mkdir()
    refined, counts = _refine(drives, corrections, area, tmp)
    stats["refined_labels"] = counts
    return {
        "node_source": node_source,
        "stats": stats,
        "proposed": [
            {"node_id": n.node_id, "x_m": n.x_m, "y_m": n.y_m, "radius_m": n.radius_m}
            for n in proposed
        ],
        "next_node_number": next_number,
        "refined": refined,
    }


def build_area_map(
    conf: AreaMapConfig,
    tracks: Sequence[AreaDrive],
    nodes: AreaNodes,
    frame: AreaFrame,
    out_dir: Path,
    progress: Progress | None = None,
) -> Path:
    """Build the area's map from its drives into out_dir; returns out_dir (read it with
    AreaMapResult.load). Skips the work when out_dir holds the result of the same inputs
    and config. Raises AreaMapError when the drives make no map."""
    out_dir = Path(out_dir)
    if not tracks:
        raise AreaMapError(f"area {frame.area_id}: no drives to build a map from")
    key = _input_key(conf, tracks, nodes, frame)
    result_path = out_dir / RESULT
    if result_path.is_file() and json.loads(result_path.read_text()).get("input_key") == key:
        return out_dir
    say = progress or (lambda fraction, message: None)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        result = {"input_key": key, **_build_into(conf, tracks, nodes, frame, tmp, say)}
        (tmp / RESULT).write_text(json.dumps(result, indent=1, sort_keys=True))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(1.0, "done")
    return out_dir
