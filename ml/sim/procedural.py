"""Procedural fallback town: a jittered street grid with irregular blocks, built by netconvert.

Used when no OSM-derived net is wanted (or to test on a town nobody has seen). Streets are
plain-XML nodes and edges turned into a real SUMO net (lanes, junction geometry, traffic
lights), so the same traffic, rendering and routing code runs on it as on Helsinki.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ml.sim.sumo import run_sumo_tool
from ml.sim.town import Building, Town, load_town

FloatArray = npt.NDArray[np.float64]
# Road half width + sidewalk + front garden: where the facades start, from the street axis.
_SETBACK_M = 11.0


@dataclass(frozen=True)
class GridConfig:
    blocks_x: int = 4
    blocks_y: int = 3
    block_m: float = 130.0
    jitter_m: float = 18.0
    missing_street_share: float = 0.12  # irregular blocks: some grid streets are not built
    one_way_share: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.blocks_x < 1 or self.blocks_y < 1 or self.block_m < 4 * _SETBACK_M:
            raise ValueError(f"invalid GridConfig {self}")


def _grid_nodes(config: GridConfig, rng: np.random.Generator) -> FloatArray:
    gx, gy = np.meshgrid(
        np.arange(config.blocks_x + 1), np.arange(config.blocks_y + 1), indexing="ij"
    )
    xy = np.stack([gx, gy], axis=-1).astype(np.float64) * config.block_m
    return xy + rng.uniform(-config.jitter_m, config.jitter_m, size=xy.shape)


def _streets(
    config: GridConfig, rng: np.random.Generator
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    streets = []
    for i in range(config.blocks_x + 1):
        for j in range(config.blocks_y + 1):
            for di, dj in ((1, 0), (0, 1)):
                a, b = (i, j), (i + di, j + dj)
                if b[0] > config.blocks_x or b[1] > config.blocks_y:
                    continue
                border = (di == 1 and j in (0, config.blocks_y)) or (
                    dj == 1 and i in (0, config.blocks_x)
                )
                # Border streets always exist, so the town stays one connected piece.
                if not border and rng.random() < config.missing_street_share:
                    continue
                streets.append((a, b))
    return streets


def _net_xml(config: GridConfig, nodes: FloatArray, rng: np.random.Generator) -> tuple[str, str]:
    def nid(ij: tuple[int, int]) -> str:
        return f"n{ij[0]}_{ij[1]}"

    node_lines = ["<nodes>"]
    for i in range(nodes.shape[0]):
        for j in range(nodes.shape[1]):
            inner = 0 < i < config.blocks_x and 0 < j < config.blocks_y
            kind = "traffic_light" if inner and rng.random() < 0.5 else "priority"
            x, y = nodes[i, j]
            node_lines.append(f'<node id="{nid((i, j))}" x="{x:.2f}" y="{y:.2f}" type="{kind}"/>')
    node_lines.append("</nodes>")
    edge_lines = ["<edges>"]
    for a, b in _streets(config, rng):
        lanes = 2 if rng.random() < 0.3 else 1
        speed = 11.11 if lanes == 2 else 8.33
        attrs = f'numLanes="{lanes}" speed="{speed}" priority="{lanes}"'
        edge_lines.append(f'<edge id="{nid(a)}-{nid(b)}" from="{nid(a)}" to="{nid(b)}" {attrs}/>')
        if rng.random() >= config.one_way_share:
            edge_lines.append(
                f'<edge id="{nid(b)}-{nid(a)}" from="{nid(b)}" to="{nid(a)}" {attrs}/>'
            )
    edge_lines.append("</edges>")
    return "\n".join(node_lines), "\n".join(edge_lines)


def _block_buildings(
    config: GridConfig, nodes: FloatArray, rng: np.random.Generator
) -> list[Building]:
    """Each block: its corners pulled in by the setback, cut into 2-3 x 2-3 buildings."""
    out: list[Building] = []
    for i in range(config.blocks_x):
        for j in range(config.blocks_y):
            quad = np.array([nodes[i, j], nodes[i + 1, j], nodes[i + 1, j + 1], nodes[i, j + 1]])
            centre = quad.mean(axis=0)
            inset = np.array(
                [c + (centre - c) / np.linalg.norm(centre - c) * _SETBACK_M * 1.41 for c in quad]
            )
            nu, nv = int(rng.integers(2, 4)), int(rng.integers(2, 4))
            for u in range(nu):
                for v in range(nv):
                    if nu > 2 and nv > 2 and u == 1 and v == 1:
                        continue  # courtyard
                    out.append(
                        Building(
                            _sub_quad(inset, u, v, nu, nv),
                            float(rng.integers(3, 9)) * 3.0 + 1.0,
                            "sampled",
                        )
                    )
    return out


def _sub_quad(q: FloatArray, u: int, v: int, nu: int, nv: int) -> FloatArray:
    def at(s: float, t: float) -> FloatArray:
        bottom: FloatArray = q[0] + (q[1] - q[0]) * s
        top: FloatArray = q[3] + (q[2] - q[3]) * s
        return bottom + (top - bottom) * t

    gap = 0.04  # narrow alleys between buildings
    s0, s1 = u / nu + gap / 2, (u + 1) / nu - gap / 2
    t0, t1 = v / nv + gap / 2, (v + 1) / nv - gap / 2
    return np.array([at(s0, t0), at(s1, t0), at(s1, t1), at(s0, t1)])


def procedural_town(config: GridConfig, cache_dir: Path) -> Town:
    """Build (or reuse from cache_dir) the SUMO net of a grid town and load it."""
    rng = np.random.default_rng(config.seed)
    nodes = _grid_nodes(config, rng)
    nod, edg = _net_xml(config, nodes, rng)
    buildings = _block_buildings(config, nodes, rng)
    key = hashlib.sha256(repr(sorted(asdict(config).items())).encode()).hexdigest()[:12]
    net = cache_dir / f"grid-{key}.net.xml"
    if not net.exists():
        cache_dir.mkdir(parents=True, exist_ok=True)
        (cache_dir / f"grid-{key}.nod.xml").write_text(nod)
        (cache_dir / f"grid-{key}.edg.xml").write_text(edg)
        tmp = net.with_suffix(".part.xml")
        run_sumo_tool(
            "netconvert",
            [
                "--node-files",
                f"grid-{key}.nod.xml",
                "--edge-files",
                f"grid-{key}.edg.xml",
                "--no-turnarounds.except-deadend",
                "--junctions.limit-turn-speed",
                "3.0",
                "--sidewalks.guess",
                "false",
                "-o",
                tmp.name,
            ],
            cwd=cache_dir,
        )
        tmp.replace(net)  # atomic: a crash never leaves half a net behind
    return load_town(net, None, buildings=buildings)
