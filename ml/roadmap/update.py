"""Incremental map builds (issue 18 item 5): the next map version from the previous build's
state plus the new drives' passes, in time that grows with the new data.

A from-scratch build smooths every drive, aligns every pass against every other and buckets
and fits every segment (ml.roadmap.align.build_map_fit). The update keeps what the new data
cannot change and redoes what it can:

- the old drives' smoothed, aligned passes are read back, never smoothed or aligned again;
- the passes' density (the skeleton's input) adds up cell by cell (skeleton.add_density);
- the new passes are aligned against the previous fits (align.align_to_map), which the many
  old passes pinned, instead of in one problem with all of them;
- only the segments the new passes drive, and those at nodes that moved, appeared or went,
  are bucketed and fitted again, from all their passes old and new; every other segment keeps
  its fit. Old passes are bucketed again only where they drive such a segment or come near
  such a node;
- the steps after the fits (drop rules, the paper's refit, pinned joins) run on all segments,
  which costs what the map's size does, not its data's.

The state an update needs is written with each build (`state/` in its folder, save_state)
and read with load_state. What differs from a from-scratch build of the same drives: the old
passes keep the alignment of the build that first saw them, and a new pass is aligned alone.
bench/map_incremental.py measures how far apart the two maps are (GEO F1 between them).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame
from ml.roadmap.align import MapFit, align_to_map, finish_map, with_branch_nodes
from ml.roadmap.evidence import branch_points
from ml.roadmap.fit import Buckets, MapBuildConfig, bucket_tracks, fit_initial, variant_seeds
from ml.roadmap.graph import Intersection, NodeIndex, RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap, Segment
from ml.roadmap.mapjson import map_json_bytes, road_map_from_json, road_map_to_json
from ml.roadmap.skeleton import Raster

FloatArray = npt.NDArray[np.float64]
Density = tuple[npt.NDArray[np.int32], Raster]

STATE_DIR: Final = "state"
_META: Final = "state.json"
_FITS: Final = "fits.json"
_ARRAYS: Final = "state.npz"
STATE_NAMES: Final = (_META, _FITS, _ARRAYS)


@dataclass(frozen=True, eq=False)
class BuildState:
    """What the next incremental build starts from (the module comment)."""

    compat_key: str  # the config, frame and admin nodes it was built with
    drives: dict[str, str]  # drive id -> sha256 of its normalized track
    owners: list[str]  # drive id of each piece
    aligned_xy_m: list[FloatArray]  # each piece with its estimated slow GPS error taken off
    sequences: list[list[SegmentId]]  # each piece's segments, in driving order
    fits: dict[SegmentId, Segment]  # step 2's fit of every driven segment
    nodes: NodeIndex  # the fits' nodes: the map's, waypoints and branch nodes included
    density: Density | None  # the raw passes' density (None when nothing used a skeleton)


def save_state(state: BuildState, frame: LocalFrame, out_dir: Path) -> None:
    """state/ under out_dir: the fits as a map document, the rest as JSON and one .npz."""
    folder = Path(out_dir) / STATE_DIR
    folder.mkdir()
    fits_map = RoadMap(state.nodes, state.fits)
    (folder / _FITS).write_bytes(map_json_bytes(road_map_to_json(fits_map, frame)))
    names = sorted({s for seq in state.sequences for s in seq}, key=str)
    index = {s: k for k, s in enumerate(names)}
    meta = {
        "compat_key": state.compat_key,
        "drives": state.drives,
        "owners": state.owners,
        "segments": [_seg_doc(s) for s in names],
        "sequences": [[index[s] for s in seq] for seq in state.sequences],
        "density_raster": None
        if state.density is None
        else {
            "origin_m": list(state.density[1].origin_m),
            "cell_m": state.density[1].cell_m,
            "shape": list(state.density[1].shape),
        },
    }
    (folder / _META).write_text(json.dumps(meta, sort_keys=True))
    lengths = np.array([len(p) for p in state.aligned_xy_m], dtype=np.int64)
    arrays: dict[str, Any] = {
        "piece_len": lengths,
        # float32 of metres in a town's frame: ~0.5 mm at 5 km, far below the GPS error.
        "piece_xy_m": np.concatenate(state.aligned_xy_m).astype(np.float32)
        if state.aligned_xy_m
        else np.zeros((0, 2), np.float32),
    }
    if state.density is not None:
        arrays["density"] = state.density[0]
    np.savez_compressed(folder / _ARRAYS, **arrays)


def load_state(build_dir: Path) -> BuildState | None:
    """The state a build wrote, or None when it has none (an older build's folder)."""
    folder = Path(build_dir) / STATE_DIR
    if not (folder / _META).is_file():
        return None
    meta = json.loads((folder / _META).read_text())
    fits_map, _ = road_map_from_json(json.loads((folder / _FITS).read_text()))
    names = [_seg_from_doc(d) for d in meta["segments"]]
    with np.load(folder / _ARRAYS) as npz:
        xy = npz["piece_xy_m"].astype(np.float64)
        cuts = np.cumsum(npz["piece_len"])[:-1]
        density = npz["density"] if "density" in npz.files else None
    raster = meta["density_raster"]
    return BuildState(
        compat_key=str(meta["compat_key"]),
        drives={str(k): str(v) for k, v in meta["drives"].items()},
        owners=[str(o) for o in meta["owners"]],
        aligned_xy_m=list(np.split(xy, cuts)) if len(meta["owners"]) else [],
        sequences=[[names[k] for k in seq] for seq in meta["sequences"]],
        fits=fits_map.segments,
        nodes=fits_map.nodes,
        density=None
        if density is None or raster is None
        else (
            density.astype(np.int32),
            Raster(
                (float(raster["origin_m"][0]), float(raster["origin_m"][1])),
                float(raster["cell_m"]),
                (int(raster["shape"][0]), int(raster["shape"][1])),
            ),
        ),
    )


_WAYPOINT: Final = re.compile(r"w\d+")
_BRANCH: Final = re.compile(r"branch\d+")


def is_waypoint(node_id: str) -> bool:
    """A node the build placed along a road (ml.roadmap.proposals.waypoints)."""
    return _WAYPOINT.fullmatch(node_id) is not None


def is_build_node(node_id: str) -> bool:
    """A waypoint or a branch node (ml.roadmap.align.with_branch_nodes): the build's own,
    not among the area's nodes."""
    return is_waypoint(node_id) or _BRANCH.fullmatch(node_id) is not None


def _seg_doc(seg_id: SegmentId) -> list[Any]:
    roads = [seg_id.in_road, seg_id.out_road] if isinstance(seg_id, TurnId) else [seg_id]
    return [[r.from_node, r.to_node, r.variant] for r in roads]


def _seg_from_doc(doc: list[Any]) -> SegmentId:
    roads = [RoadId(str(a), str(b), int(v)) for a, b, v in doc]
    return TurnId(roads[0], roads[1]) if len(roads) == 2 else roads[0]


# --------------------------------------------------------------------------- the update


@dataclass(frozen=True)
class UpdateStats:
    pieces_rebucketed: int  # old passes bucketed again
    segments_refitted: int  # of the segments fitted, those fitted again
    nodes_changed: int  # nodes that appeared, moved or went


def _ends(seg_id: SegmentId) -> tuple[str, ...]:
    if isinstance(seg_id, TurnId):
        return (seg_id.in_road.from_node, seg_id.node, seg_id.out_road.to_node)
    return (seg_id.from_node, seg_id.to_node)


def _changed_nodes(before: NodeIndex, after: NodeIndex) -> tuple[set[str], list[Intersection]]:
    """Ids of the nodes that appeared, moved, grew or went, and their discs (old and new)."""
    old = {n.node_id: n for n in before.nodes}
    new = {n.node_id: n for n in after.nodes}
    ids = {i for i in old.keys() | new.keys() if old.get(i) != new.get(i)}
    discs = [d[i] for i in sorted(ids) for d in (old, new) if i in d]
    return ids, discs


def _near(pieces: list[FloatArray], discs: list[Intersection], margin_m: float) -> set[int]:
    """Pieces whose box comes within margin_m of a disc: a superset of those it touches."""
    if not discs or not pieces:
        return set()
    centres = np.array([[d.x_m, d.y_m] for d in discs])
    reach = np.array([d.radius_m for d in discs]) + margin_m
    out = set()
    for i, xy in enumerate(pieces):
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        gap = np.maximum(np.maximum(lo - centres, centres - hi), 0.0)
        if np.any(np.hypot(gap[:, 0], gap[:, 1]) < reach):
            out.add(i)
    return out


def update_fits(
    state: BuildState,
    new_xy_m: list[FloatArray],
    nodes: NodeIndex,
    config: MapBuildConfig,
) -> tuple[MapFit, UpdateStats]:
    """The map of the state's passes plus the new ones (the module comment).

    nodes: the map's nodes now (the build's proposals or the admin's, and waypoints). As a
    build from scratch does (align.build_map_fit), the fits between those nodes alone say
    where rare roads leave confirmed ones (config.branch), and the passes are bucketed and
    fitted again with branch nodes there: the previous build's branch nodes count as nodes
    that went, and those found now as nodes that appeared. Returns the MapFit of every pass
    (its aligned: the new passes only) and what was done again.
    """
    fit, stats = _update_once(state, new_xy_m, nodes, config)
    if config.branch is not None:
        points = branch_points(
            fit.fits, nodes.centres_m, nodes.radii_m, config.evidence, config.branch
        )
        if points.shape[0]:
            nodes = with_branch_nodes(nodes, points, config.branch.radius_m)
            fit, stats = _update_once(state, new_xy_m, nodes, config)
    return replace(fit, road_map=finish_map(fit.fits, nodes, config)), stats


def _update_once(
    state: BuildState, new_xy_m: list[FloatArray], nodes: NodeIndex, config: MapBuildConfig
) -> tuple[MapFit, UpdateStats]:
    seeds = variant_seeds(state.fits)
    aligned, new_buckets = align_to_map(new_xy_m, nodes, state.fits, config, seeds)
    changed, discs = _changed_nodes(state.nodes, nodes)
    affected = set(new_buckets.by_segment) | {
        s for s in state.fits if changed.intersection(_ends(s))
    }
    touched = _near(state.aligned_xy_m, discs, config.graze_m + config.variant_sep_m)
    touched |= {i for i, seq in enumerate(state.sequences) if affected.intersection(seq)}
    old = sorted(touched)
    # Old and new passes bucketed together, so parallel roads are numbered as one build does.
    again = bucket_tracks([state.aligned_xy_m[i] for i in old] + aligned, nodes, config, seeds)
    affected |= {s for s in again.by_segment if changed.intersection(_ends(s))}
    fits = {s: g for s, g in state.fits.items() if s not in affected}
    refit = Buckets({s: again.by_segment[s] for s in affected if s in again.by_segment}, [])
    fits.update(fit_initial(refit, config))
    sequences = list(state.sequences)
    for k, i in enumerate(old):
        sequences[i] = again.sequences[k]
    sequences += again.sequences[len(old) :]
    stats = UpdateStats(len(old), len(refit.by_segment), len(changed))
    return MapFit(RoadMap(nodes, fits), aligned, fits, sequences), stats
