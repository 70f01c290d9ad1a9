"""A whole simulated collection: plan routes on the town, then simulate each drive.

Layout under `out`:

    uploads/drive_000/{video.mp4, gps.*, metadata.json}   what phones upload
    truth/drive_000/{poses.csv, gps_truth.csv, truth.json} never sent to the server
    truth/town/{centreline.geojson, nodes.geojson, roads.json}
    split.json                                             train / test drive names
    world.json                                             config, town stats, plan stats
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ml.roadmap.planning import PlanConfig, plan_routes, split_plan
from ml.sim.drive import DriveConfig, DriveResult, simulate_drive
from ml.sim.phone_gps import GPS_FORMATS
from ml.sim.procedural import GridConfig, procedural_town
from ml.sim.render import CameraConfig
from ml.sim.town import DATA_DIR, Town, centreline_roads, load_town, town_stats
from ml.sim.traffic import TrafficConfig

# Mean ego speed in the town (30-40 km/h limits, lights, traffic) for route budgets, padded so a
# drive never runs out of route before its minutes are up.
_ROUTE_BUDGET_MPS = 12.0


TOWNS = ("helsinki", "helsinki_large", "grid")


def make_town(name: str, seed: int, cache_dir: Path) -> Town:
    """helsinki: the default 5 km town; helsinki_large: the extract's whole 20 km grid."""
    if name == "grid":
        return procedural_town(GridConfig(seed=seed), cache_dir)
    if name == "helsinki_large":
        return load_town(
            DATA_DIR / "helsinki_large.net.xml.gz", DATA_DIR / "helsinki_large_buildings.json.gz"
        )
    return load_town()


@dataclass(frozen=True)
class WorldConfig:
    drives: int = 12
    minutes: float = 10.0
    seed: int = 0
    width_px: int = 320
    height_px: int = 180
    plan_simulations: int = 1000
    test_share: float = 0.25  # last drives, at other hours and traffic, are the test split
    town: str = "helsinki"  # one of TOWNS

    def __post_init__(self) -> None:
        if self.drives < 1 or self.minutes <= 0 or not 0 <= self.test_share < 1:
            raise ValueError(f"invalid WorldConfig {self}")
        if self.town not in TOWNS:
            raise ValueError(f"town must be one of {TOWNS}, got {self.town!r}")


BENCHMARK = WorldConfig(drives=20, minutes=10.0, seed=2026, test_share=0.2)


def drive_configs(config: WorldConfig) -> tuple[list[DriveConfig], list[bool]]:
    """Per-drive light, traffic and GPS format; test drives at other hours and densities.

    Training drives are daytime (08-17 h) in moderate traffic; test drives are at dawn, dusk
    or night and in light or heavy traffic, like the paper's test sequences recorded apart.
    """
    rng = np.random.default_rng([config.seed, 1])
    n_test = round(config.drives * config.test_share)
    configs: list[DriveConfig] = []
    is_test: list[bool] = []
    for i in range(config.drives):
        test = i >= config.drives - n_test
        if test:
            hour = float(rng.choice([6.0, 20.5, 22.5])) + float(rng.uniform(-0.4, 0.4))
            density = float(rng.choice([1.5, 8.0]))
        else:
            hour = float(rng.uniform(8.0, 17.0))
            density = float(rng.uniform(3.0, 6.0))
        seed = int(rng.integers(2**31))
        configs.append(
            DriveConfig(
                index=i,
                seed=seed,
                duration_s=config.minutes * 60.0,
                hour=hour,
                overcast=float(rng.uniform(0.0, 1.0)),
                fog_density_per_m=float(rng.choice([0.0005, 0.002, 0.006])),
                traffic=TrafficConfig(
                    density_veh_per_km=density,
                    ego_speed_factor=float(rng.uniform(0.9, 1.02)),
                    trucks_ahead=int(rng.integers(0, 3)),
                    seed=seed,
                ),
                camera=CameraConfig(width_px=config.width_px, height_px=config.height_px),
                gps_format=GPS_FORMATS[i % len(GPS_FORMATS)],
                day=f"2026-06-{1 + i % 28:02d}",
                device_id=f"sim-phone-{i % 4:02d}",
            )
        )
        is_test.append(test)
    return configs, is_test


def write_town_truth(town: Town, out_dir: Path) -> None:
    """Centreline map (one line per physical road), nodes and directed roads as files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    assert town.graph is not None
    lines = []
    for line in centreline_roads(town):
        lon, lat = town.to_lonlat(line[:, 0], line[:, 1])
        coords = [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lon, lat, strict=True)]
        lines.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {},
            }
        )
    (out_dir / "centreline.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "features": lines})
    )
    nodes = []
    for node in town.graph.nodes:
        x, y = town.junctions_m[node]
        lon, lat = town.to_lonlat(np.array([x]), np.array([y]))
        nodes.append(
            {
                "type": "Feature",
                "geometry": {
                    "type": "Point",
                    "coordinates": [round(float(lon[0]), 7), round(float(lat[0]), 7)],
                },
                "properties": {"node": node, "x_m": x, "y_m": y, "degree": town.graph.degree(node)},
            }
        )
    (out_dir / "nodes.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "features": nodes})
    )
    roads = [
        {
            "road_id": r.road_id,
            "from_node": r.from_node,
            "to_node": r.to_node,
            "length_m": round(r.length_m, 2),
            "sumo_edges": list(r.edge_ids),
            "shape_m": np.round(r.shape_m, 2).tolist(),
        }
        for r in town.roads
    ]
    doc = {
        "frame": "SUMO net frame, metres, x east, y north",
        "roads": roads,
        "turns": sorted(town.graph.turns),
    }
    (out_dir / "roads.json").write_text(json.dumps(doc))


def simulate_world(
    config: WorldConfig,
    out: Path,
    town: Town | None = None,
    on_progress: Callable[[int, int, int], None] | None = None,
) -> list[DriveResult]:
    """Plan, then simulate every drive; on_progress(drive, frames_done, frames_total)."""
    town = town if town is not None else make_town(config.town, config.seed, out / "truth" / "town")
    assert town.graph is not None
    configs, is_test = drive_configs(config)
    budget_m = config.drives * config.minutes * 60.0 * _ROUTE_BUDGET_MPS
    plan = plan_routes(
        town.graph,
        PlanConfig(budget_m=budget_m, simulations=config.plan_simulations, seed=config.seed),
    )
    routes = split_plan(town.graph, plan, config.drives)
    write_town_truth(town, out / "truth" / "town")
    results = []
    for drive, roads in zip(configs, routes, strict=True):
        name = f"drive_{drive.index:03d}"

        def progress(done: int, total: int, index: int = drive.index) -> None:
            if on_progress is not None:
                on_progress(index, done, total)

        results.append(
            simulate_drive(
                town, roads, drive, out / "uploads" / name, out / "truth" / name, progress
            )
        )
    names = [f"drive_{c.index:03d}" for c in configs]
    split = {
        "train": [n for n, t in zip(names, is_test, strict=True) if not t],
        "test": [n for n, t in zip(names, is_test, strict=True) if t],
        "rule": "test drives are at other hours (dawn, dusk, night) and traffic densities",
    }
    (out / "split.json").write_text(json.dumps(split, indent=2) + "\n")
    world = {
        "config": asdict(config),
        "town": town_stats(town),
        "plan": {
            "length_m": round(plan.length_m, 1),
            "undercovered_turns": plan.undercovered_turns,
            "best_simulation": plan.simulation_index,
        },
        "drives": [
            {"name": n, "frames": r.frame_count, "frames_md5": r.frames_md5}
            for n, r in zip(names, results, strict=True)
        ],
    }
    (out / "world.json").write_text(json.dumps(world, indent=2) + "\n")
    return results
