"""build_area_map: the map build as one idempotent step, on the synthetic crossroads."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from ml.annotate import annotate_track
from ml.geo import LocalFrame
from ml.roadmap.build import (
    CORRECTIONS,
    MAP_GEOJSON,
    MAP_JSON,
    MAP_PNG,
    RESULT,
    AreaDrive,
    AreaFrame,
    AreaMapConfig,
    AreaMapError,
    AreaMapResult,
    AreaNodes,
    build_area_map,
)
from ml.roadmap.graph import Intersection
from ml.roadmap.mapjson import road_map_from_json
from ml.roadmap.proposals import ProposalConfig
from ml.track import Track
from tests.ml.roadmap.crossroads import ARM_M, drive, nodes

FRAME = LocalFrame(60.17, 24.94)
AREA = AreaFrame("area-1", FRAME, (-ARM_M - 50, -ARM_M - 50, ARM_M + 50, ARM_M + 50))
ROUTES = ["WCE", "WCN", "WCS", "ECW", "NCS", "SCW", "ECE"] * 2
LABELLED = (0, 3)  # drives with GPS-only labels: the build refines those


def _track(route: str, seed: int) -> Track:
    """1 Hz fixes (every 10 m) along the crossroads route, 1 m noise."""
    xy = drive(route, np.random.default_rng(seed), noise_m=1.0)[::20]
    lat, lon = FRAME.to_wgs84(xy[:, 0], xy[:, 1])
    nan = np.full(len(xy), np.nan)
    t_s = 1.7e9 + 1000.0 * seed + np.arange(len(xy), dtype=float)
    return Track(t_s, lat, lon, nan, nan, nan, nan, "csv")


def _drives(folder: Path) -> list[AreaDrive]:
    out = []
    for i, route in enumerate(ROUTES):
        track = _track(route, i)
        if i not in LABELLED:
            out.append(AreaDrive(f"d{i}", track))
            continue
        labels, report = annotate_track(track, np.arange(track.t_s[0], track.t_s[-1], 0.5))
        arrays: dict[str, np.ndarray] = labels
        np.savez_compressed(folder / f"d{i}-labels.npz", **arrays)
        (folder / f"d{i}-report.json").write_text(json.dumps(report))
        out.append(
            AreaDrive(f"d{i}", track, folder / f"d{i}-labels.npz", folder / f"d{i}-report.json")
        )
    return out


def _accepted() -> AreaNodes:
    return AreaNodes(accepted=tuple(nodes()), known=tuple(nodes()), next_node_number=1)


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> list[AreaDrive]:
    return _drives(tmp_path_factory.mktemp("inputs"))


def test_builds_the_map_and_refines_the_labelled_drives(
    drives: list[AreaDrive], tmp_path: Path
) -> None:
    out = build_area_map(AreaMapConfig(), drives, _accepted(), AREA, tmp_path / "map")
    result = AreaMapResult.load(out)
    assert result.node_source == "accepted"
    road_map, frame = road_map_from_json(json.loads((out / MAP_JSON).read_text()))
    assert frame.to_dict() == FRAME.to_dict()
    # The admin's nodes, and one waypoint halfway along each 200 m arm (the build's own).
    ids = {n.node_id for n in road_map.nodes.nodes}
    assert ids == {n.node_id for n in nodes()} | {f"w{i}" for i in range(4)}
    assert result.stats["waypoints"] == 4
    # Four arms in two parts each, both ways.
    assert len(road_map.roads()) == 16 and result.stats["roads"] == 16
    assert result.stats["drives"] == len(ROUTES)
    assert json.loads((out / MAP_GEOJSON).read_text())["type"] == "FeatureCollection"
    assert (out / MAP_PNG).read_bytes()[:4] == b"\x89PNG"
    with np.load(out / CORRECTIONS) as npz:
        assert {f"d{i}/err_m" for i in range(len(ROUTES))} <= set(npz.files)
    assert sorted(result.refined) == [f"d{i}" for i in LABELLED]
    for i in LABELLED:
        refined = result.refined[f"d{i}"]
        source = drives[i].labels_path
        assert source is not None
        assert refined.source_sha256 == hashlib.sha256(source.read_bytes()).hexdigest()
        with np.load(refined.path) as npz:
            assert int(npz["map_refined"].sum()) == refined.frames_refined > 0
    counts = result.stats["refined_labels"]
    assert counts["drives"] == len(LABELLED)
    assert counts["frames_refined"] == sum(r.frames_refined for r in result.refined.values())
    # Accepted nodes are used as given; the proposals beside them keep known ids (C).
    assert "C" in {n.node_id for n in result.proposed}


def test_rerun_with_the_same_inputs_is_skipped_and_a_changed_input_rebuilds(
    drives: list[AreaDrive], tmp_path: Path
) -> None:
    conf, out_dir = AreaMapConfig(), tmp_path / "map"
    build_area_map(conf, drives, _accepted(), AREA, out_dir)
    first = AreaMapResult.load(out_dir)
    stamp = (out_dir / RESULT).stat().st_mtime_ns, (out_dir / MAP_JSON).stat().st_ino
    calls: list[str] = []

    def progress(fraction: float, message: str) -> None:
        calls.append(message)

    build_area_map(conf, drives, _accepted(), AREA, out_dir, progress)
    assert calls == []  # no step ran
    assert ((out_dir / RESULT).stat().st_mtime_ns, (out_dir / MAP_JSON).stat().st_ino) == stamp

    fewer = drives[:-1]
    build_area_map(conf, fewer, _accepted(), AREA, out_dir, progress)
    second = AreaMapResult.load(out_dir)
    assert calls and calls[-1] == "done"
    assert second.input_key != first.input_key
    assert second.stats["drives"] == len(ROUTES) - 1
    # Renamed into place: no temp folder is left beside it.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]


def _named_from_the_counter(proposed: list[Intersection], next_number: int) -> None:
    ids = [n.node_id for n in proposed]
    centre = next(n for n in proposed if np.hypot(n.x_m, n.y_m) < 10.0)
    assert centre.node_id == "n7"
    fresh = [i for i in ids if i != "n7"]
    assert fresh == [f"n{k}" for k in range(9, 9 + len(fresh))]
    assert next_number == 9 + len(fresh)


def test_proposed_nodes_are_named_from_the_counter_and_build_the_arms(
    drives: list[AreaDrive], tmp_path: Path
) -> None:
    """No accepted nodes: the build fits between the proposals. The skeleton's nodes are the
    centre, the four arms' dead ends and nodes along the 200 m arms; every arm is drawn."""
    known = (Intersection("n7", 1.0, -1.0, 12.0),)  # the centre, from an earlier build
    area_nodes = AreaNodes(accepted=(), known=known, next_node_number=9)
    out_dir = build_area_map(AreaMapConfig(), drives, area_nodes, AREA, tmp_path / "map")
    result = AreaMapResult.load(out_dir)
    assert result.node_source == "proposed"
    _named_from_the_counter(list(result.proposed), result.next_node_number)
    ends = [n for n in nodes() if n.node_id != "C"]
    for end in ends:  # a node near each arm's end
        assert min(np.hypot(n.x_m - end.x_m, n.y_m - end.y_m) for n in result.proposed) < 15.0
    assert result.stats["road_km"] > 4 * ARM_M * 0.5 / 1000  # most of the arms, both ways


def test_proposals_are_kept_when_the_build_fails(drives: list[AreaDrive], tmp_path: Path) -> None:
    """The branch-and-merge proposer finds only the centre here (the arms' ends are dead
    ends) and, without waypoints, no road joins two nodes: the build fails, with the
    proposals named for the caller to store."""
    known = (Intersection("n7", 1.0, -1.0, 12.0),)
    area_nodes = AreaNodes(accepted=(), known=known, next_node_number=9)
    events = AreaMapConfig(proposal=ProposalConfig(source="events"), waypoint_split_m=0.0)
    with pytest.raises(AreaMapError, match="no road between two nodes") as caught:
        build_area_map(events, drives, area_nodes, AREA, tmp_path / "map")
    proposed = caught.value.proposed
    assert proposed is not None
    _named_from_the_counter(list(proposed), caught.value.next_node_number)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_inputs_are_checked(drives: list[AreaDrive], tmp_path: Path) -> None:
    with pytest.raises(AreaMapError, match="no drives"):
        build_area_map(AreaMapConfig(), [], _accepted(), AREA, tmp_path / "map")
    with pytest.raises(ValueError, match="box_m"):
        AreaFrame("a", FRAME, (10.0, 0.0, -10.0, 5.0))
    with pytest.raises(ValueError, match="next_node_number"):
        AreaNodes((), (), 0)
    with pytest.raises(ValueError, match="both"):
        AreaDrive("d", drives[0].track, labels_path=tmp_path / "labels.npz")
    with pytest.raises(ValueError, match="sample_dt_s"):
        AreaMapConfig(sample_dt_s=0.0)


def _sparse_track(route: str, seed: int, every_s: float) -> Track:
    """A logger's fixes every_s apart (10 m/s) along the route, 1 m noise."""
    xy = drive(route, np.random.default_rng(seed), noise_m=1.0)[:: int(20 * every_s)]
    lat, lon = FRAME.to_wgs84(xy[:, 0], xy[:, 1])
    nan = np.full(len(xy), np.nan)
    t_s = 1.7e9 + 1000.0 * seed + every_s * np.arange(len(xy), dtype=float)
    return Track(t_s, lat, lon, nan, nan, nan, nan, "csv")


def test_traces_with_fixes_10_s_apart_build_a_map(tmp_path: Path) -> None:
    # At the annotation's 5 s gap every fix interval would be a dropout and no pass would be
    # left; the gap scales with the trace's own interval instead.
    drives = [AreaDrive(f"s{i}", _sparse_track(r, i, 10.0)) for i, r in enumerate(ROUTES)]
    out = build_area_map(AreaMapConfig(), drives, _accepted(), AREA, tmp_path / "map")
    stats = AreaMapResult.load(out).stats
    assert stats["roads"] >= 8  # the four arms, both ways (in parts, between waypoints)
    assert stats["road_km"] > 4 * ARM_M * 0.5 / 1000
    strict = AreaMapConfig(max_gap_s=5.0)
    with pytest.raises(AreaMapError, match="no road"):
        build_area_map(strict, drives, _accepted(), AREA, tmp_path / "strict")


def test_gap_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="gap_factor"):
        AreaMapConfig(gap_factor=0.0)
    with pytest.raises(ValueError, match="waypoint_split_m"):
        AreaMapConfig(waypoint_split_m=-1.0)
