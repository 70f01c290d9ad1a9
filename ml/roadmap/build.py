"""One area's map build, as one pipeline step (DESIGN.md convention 2; issue 6, issue 14).

drives' GPS tracks (+ their GPS-only labels) + the area's nodes + its frame -> under out_dir:
the map document, its centreline GeoJSON and PNG, each drive's estimated slow GPS error
(corrections.npz), each drive's labels refined by the map (refined/<drive>.npz), the state the
next build updates this one from (state/, ml.roadmap.update), and result.json (stats, node
proposals, which labels each refined file came from). Written to a temp name and renamed; a
rerun for the same inputs and config returns at once. Given an earlier build of the area
(`previous`) that saw a subset of the drives, the build updates it instead of starting over.

Node ids: proposals near a node the area already knows keep its id; the others are named
`n<k>` from `AreaNodes.next_node_number` up, so the caller's counter of ids handed out moves
to `AreaMapResult.next_node_number` (an id is never reused for another place). The map
also holds the build's waypoints (`w<k>`, AreaMapConfig.waypoint_split_m): degree-2 nodes
along long roads, which are not the area's nodes and are not proposed.
"""

from __future__ import annotations

import hashlib
import io
import itertools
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
from ml.roadmap.align import build_map_fit, join_stats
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
    skeleton_config,
    waypoints,
)
from ml.roadmap.refine import (
    DriveCorrection,
    clip_passes,
    corrections_npz,
    drive_corrections,
    load_corrections,
    refine_labels,
    sampled_passes,
)
from ml.roadmap.skeleton import add_density, density_lines_m, trace_density
from ml.roadmap.update import (
    STATE_DIR,
    STATE_NAMES,
    BuildState,
    Density,
    UpdateStats,
    is_build_node,
    is_waypoint,
    load_state,
    save_state,
    update_fits,
)
from ml.track import Track, write_track_csv

MAP_JSON: Final = "map.json"
MAP_GEOJSON: Final = "map.geojson"
MAP_PNG: Final = "map.png"
CORRECTIONS: Final = "corrections.npz"
REFINED_DIR: Final = "refined"
RESULT: Final = "result.json"  # written last: a folder with it is complete
# What the next build updates this one from (ml.roadmap.update), paths under out_dir.
STATE_FILES: Final = tuple(f"{STATE_DIR}/{name}" for name in STATE_NAMES)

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
    conf: AreaMapConfig,
    drives: Sequence[AreaDrive],
    nodes: AreaNodes,
    area: AreaFrame,
    track_sha: dict[str, str],
) -> str:
    digest = hashlib.sha256()
    digest.update(repr((conf, nodes, area.area_id, area.box_m, area.frame.to_dict())).encode())
    for drive in drives:
        digest.update(f"{drive.drive_id}:".encode())
        digest.update(bytes.fromhex(track_sha[drive.drive_id]))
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
        say(0.4 * i / max(len(drives), 1), f"smoothing drive {i + 1} of {len(drives)}")
        passes = sampled_passes(
            drive.track, area.frame, conf.sample_dt_s, _trace_config(conf, drive.track)
        )
        for t, xy in clip_passes(passes, area.box_m):
            out.owners.append(drive.drive_id)
            out.times_s.append(t)
            out.xy_m.append(xy)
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
    conf: AreaMapConfig,
    nodes: AreaNodes,
    tracks: list[np.ndarray],
    lines: list[np.ndarray],
    previous: Sequence[Intersection] = (),
    first_number: int = 1,
) -> tuple[list[Intersection], int]:
    """Proposals with the ids of the known nodes near them (and of the previous build's
    nodes, which its fits name), the rest named n<k> afresh; and the next free number."""
    known = [*nodes.known, *previous]
    proposed = match_node_ids(known, propose_nodes(tracks, conf.proposal, lines=lines))
    known_ids = {n.node_id for n in known}
    number = max(nodes.next_node_number, first_number)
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
    previous: _Previous | None = None,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Each drive's labels with its slow GPS error (as the map build estimated it) taken off,
    written as refined/<drive>.npz; the files' entries and counts for the stats. A drive the
    previous build refined keeps its file when no labels are given or they are the same
    (an incremental build leaves old drives' corrections as they were)."""
    entries: dict[str, dict[str, Any]] = {}
    n_drives, frames, refined, shift_m2, kept = 0, 0, 0, 0.0, 0
    before = previous.result.refined if previous else {}
    for drive in drives:
        old = before.get(drive.drive_id)
        if old is not None and (
            drive.labels_path is None or _sha256_file(drive.labels_path) == old.source_sha256
        ):
            name = f"{REFINED_DIR}/{drive.drive_id}.npz"
            shutil.copyfile(old.path, tmp / name)
            entries[drive.drive_id] = {
                "file": name,
                "source_sha256": old.source_sha256,
                "frames_refined": old.frames_refined,
            }
            kept += 1
            continue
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
    if previous is not None:
        counts["kept_from_previous"] = kept  # files copied: the counts above are the others
    return entries, counts


def _track_km(tracks: list[np.ndarray]) -> float:
    metres = sum(float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1))) for t in tracks)
    return round(metres / 1000.0, 3)


def _compat_key(conf: AreaMapConfig, nodes: AreaNodes, area: AreaFrame) -> str:
    """What a build's state must share with the next build for that one to update it."""
    accepted = sorted(nodes.accepted, key=lambda n: n.node_id)
    key = repr((conf, accepted, area.area_id, area.box_m, area.frame.to_dict()))
    return hashlib.sha256(key.encode()).hexdigest()


def _track_shas(drives: Sequence[AreaDrive]) -> dict[str, str]:
    """sha256 of each drive's normalized track: the input key's and the state's identity."""
    return {d.drive_id: hashlib.sha256(write_track_csv(d.track)).hexdigest() for d in drives}


@dataclass(frozen=True, eq=False)
class _Previous:
    """The build an incremental one starts from: its folder, state and result."""

    out_dir: Path
    state: BuildState
    result: AreaMapResult


def can_update(
    previous: Path,
    conf: AreaMapConfig,
    drives: Sequence[AreaDrive],
    nodes: AreaNodes,
    area: AreaFrame,
) -> bool:
    """Whether build_area_map would update the build in `previous` rather than start from
    scratch (the drives' tracks are what it compares; their labels are not read)."""
    return _usable_previous(previous, conf, _track_shas(drives), nodes, area) is not None


def _usable_previous(
    previous: Path | None,
    conf: AreaMapConfig,
    track_sha: dict[str, str],
    nodes: AreaNodes,
    area: AreaFrame,
) -> _Previous | None:
    """The previous build when this one can update it: same config, frame and admin nodes,
    and every drive it saw still here with the same track. Otherwise None (from scratch:
    a drive deleted or re-uploaded must leave the map, which only a full build does)."""
    if previous is None or not (Path(previous) / RESULT).is_file():
        return None
    if conf.proposal.source == "events" and not nodes.accepted:
        return None  # the branch-and-merge proposer reads every pass: no update of its own
    state = load_state(previous)
    if state is None or state.compat_key != _compat_key(conf, nodes, area):
        return None
    if any(track_sha.get(i) != sha for i, sha in state.drives.items()):
        return None
    return _Previous(Path(previous), state, AreaMapResult.load(previous))


def _stable_waypoints(
    fresh: list[Intersection], previous: NodeIndex | None, taken: set[str]
) -> list[Intersection]:
    """Waypoints with the ids of the previous build's waypoints at their places (the fits it
    kept name them), the others numbered past every id in use."""
    before = [n for n in previous.nodes if is_waypoint(n.node_id)] if previous else []
    if not before:
        return fresh
    matched = match_node_ids(before, fresh, max_dist_m=1.0)
    used = taken | {n.node_id for n in before}
    ids = (f"w{k}" for k in itertools.count() if f"w{k}" not in used)
    named = {n.node_id for n in before}
    return [
        n if n.node_id in named else Intersection(next(ids), n.x_m, n.y_m, n.radius_m)
        for n in matched
    ]


def _skeleton(
    conf: AreaMapConfig, tracks: list[np.ndarray], previous: _Previous | None
) -> tuple[list[np.ndarray], Density | None]:
    """The skeleton lines of every pass (the previous build's density plus the new passes')
    and that density; none when neither the proposals nor the waypoints read it."""
    if conf.proposal.source == "events" and conf.waypoint_split_m <= 0:
        return [], None
    sk = skeleton_config(conf.proposal)
    density = previous.state.density if previous else None
    if any(len(t) >= 2 for t in tracks):
        own = trace_density(tracks, sk)
        density = own if density is None else add_density(density, own)
    return ([] if density is None else density_lines_m(*density, sk)), density


def _build_into(
    conf: AreaMapConfig,
    drives: Sequence[AreaDrive],
    nodes: AreaNodes,
    area: AreaFrame,
    tmp: Path,
    say: Progress,
    track_sha: dict[str, str],
    previous: _Previous | None = None,
) -> dict[str, Any]:
    """The map's files under tmp; returns result.json's content (without the input key).
    With previous, only the drives it did not see are smoothed and fitted (ml.roadmap.update)."""
    seen = previous.state.drives if previous else {}
    new_drives = [d for d in drives if d.drive_id not in seen]
    pieces = _pieces(conf, new_drives, area, say)
    tracks = pieces.xy_m
    say(0.4, "proposing nodes")
    lines, density = _skeleton(conf, tracks, previous)
    before, first_number = [], nodes.next_node_number
    if previous is not None:
        before = [n for n in previous.state.nodes.nodes if not is_build_node(n.node_id)]
        first_number = max(first_number, previous.result.next_node_number)
    proposed, next_number = _named_proposals(conf, nodes, tracks, lines, before, first_number)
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
    between = _stable_waypoints(
        between, previous.state.nodes if previous else None, {n.node_id for n in use}
    )
    say(0.5, f"fitting segments between {len(use)} nodes and {len(between)} waypoints")
    use = use + between
    build = conf.build
    if node_source == "proposed" and build.branch is None:
        build = replace(build, branch=conf.branch_proposed)
    update: UpdateStats | None = None
    if previous is None:
        fit = build_map_fit(tracks, NodeIndex.build(use), build)
        owners, all_aligned = pieces.owners, fit.aligned
    else:
        fit, update = update_fits(previous.state, tracks, NodeIndex.build(use), build)
        owners = previous.state.owners + pieces.owners
        all_aligned = previous.state.aligned_xy_m + fit.aligned
    road_map, aligned = fit.road_map, fit.aligned
    # The passes the map is drawn over: the old drives' as the state keeps them (aligned).
    drawn = tracks if previous is None else previous.state.aligned_xy_m + tracks
    if not road_map.segments:
        raise AreaMapError(
            f"area {area.area_id}: no road between two nodes was driven", proposed, next_number
        )
    joins = join_stats(road_map.segments)
    stats: dict[str, Any] = {
        "drives": len(drives),
        "track_km": _track_km(drawn),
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
    (tmp / MAP_PNG).write_bytes(map_over_traces_png(road_map, drawn))
    if previous is not None and update is not None:
        stats["incremental"] = {
            "from_input_key": previous.result.input_key,
            "new_drives": len(new_drives),
            "pieces_rebucketed": update.pieces_rebucketed,
            "pieces_kept": len(previous.state.owners) - update.pieces_rebucketed,
            "segments_refitted": update.segments_refitted,
            "nodes_changed": update.nodes_changed,
        }
    say(0.9, "refining the drives' labels against the map")
    corrections = drive_corrections(pieces.owners, pieces.times_s, tracks, aligned)
    if previous is not None:
        old, _ = load_corrections((previous.out_dir / CORRECTIONS).read_bytes())
        corrections = {**old, **corrections}
    (tmp / CORRECTIONS).write_bytes(corrections_npz(corrections, area.frame))
    (tmp / REFINED_DIR).mkdir()
    refined, counts = _refine(drives, corrections, area, tmp, previous)
    stats["refined_labels"] = counts
    state = BuildState(
        compat_key=_compat_key(conf, nodes, area),
        drives={**seen, **{d.drive_id: track_sha[d.drive_id] for d in new_drives}},
        owners=owners,
        aligned_xy_m=all_aligned,
        sequences=fit.sequences,
        fits=fit.fits,
        nodes=road_map.nodes,
        density=density,
    )
    save_state(state, area.frame, tmp)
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
    previous: Path | None = None,
) -> Path:
    """Build the area's map from its drives into out_dir; returns out_dir (read it with
    AreaMapResult.load). Skips the work when out_dir holds the result of the same inputs
    and config. Raises AreaMapError when the drives make no map.

    previous: an earlier build's folder of this area. When it saw a subset of these drives
    with the same config and admin nodes, the build updates it with the others
    (ml.roadmap.update; stats["incremental"] says what was done again); otherwise it builds
    from scratch."""
    out_dir = Path(out_dir)
    if not tracks:
        raise AreaMapError(f"area {frame.area_id}: no drives to build a map from")
    track_sha = _track_shas(tracks)
    key = _input_key(conf, tracks, nodes, frame, track_sha)
    result_path = out_dir / RESULT
    if result_path.is_file() and json.loads(result_path.read_text()).get("input_key") == key:
        return out_dir
    say = progress or (lambda fraction, message: None)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        base = _usable_previous(previous, conf, track_sha, nodes, frame)
        built = _build_into(conf, tracks, nodes, frame, tmp, say, track_sha, base)
        result = {"input_key": key, **built}
        (tmp / RESULT).write_text(json.dumps(result, indent=1, sort_keys=True))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(1.0, "done")
    return out_dir
