"""A small grid town and a flawed map of it, for the map scorer's tests (issue 18).

Truth: 4 x 4 junctions 200 m apart (UTM 16N metres near the Chicago benchmark), 24 blocks, each
a polyline with a vertex every 20 m. The flawed map has one of each failure the diagnosis
counts: a road missed, a road drawn twice (a parallel line 7 m off), a road stopping short of
its junction, a spurious road, and the rest drawn with a few metres of smooth error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

ORIGIN_M = (446000.0, 4634000.0)
BLOCK_M = 200.0
N = 4  # junctions per side
CRS = "EPSG:32616"


def junction(i: int, j: int) -> FloatArray:
    return np.array([ORIGIN_M[0] + i * BLOCK_M, ORIGIN_M[1] + j * BLOCK_M])


def _line(a: FloatArray, b: FloatArray, step_m: float = 20.0) -> FloatArray:
    n = round(float(np.hypot(*(b - a))) / step_m)
    f = np.linspace(0.0, 1.0, n + 1)[:, None]
    line: FloatArray = a + f * (b - a)
    return line


def blocks() -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(junction, junction) of every block, rows then columns."""
    rows = [((i, j), (i + 1, j)) for j in range(N) for i in range(N - 1)]
    cols = [((i, j), (i, j + 1)) for i in range(N) for j in range(N - 1)]
    return rows + cols


def truth_lines() -> list[FloatArray]:
    return [_line(junction(*a), junction(*b)) for a, b in blocks()]


def flawed_map_lines(seed: int = 0) -> list[FloatArray]:
    """The truth with the failures of the module docstring, deterministic for a seed."""
    rng = np.random.default_rng(seed)
    moved = {(i, j): junction(i, j) + rng.normal(0.0, 2.0, 2) for i in range(N) for j in range(N)}
    lines = []
    for k, (a, b) in enumerate(blocks()):
        if k == 4:  # missed
            continue
        line = _line(moved[a], moved[b])
        along = (line[-1] - line[0]) / np.hypot(*(line[-1] - line[0]))
        normal = np.array([-along[1], along[0]])
        t = np.linspace(0.0, np.pi, len(line))
        line = line + (3.0 * np.sin(t) + rng.normal(0.0, 0.5, len(line)))[:, None] * normal
        line[0], line[-1] = moved[a], moved[b]  # still joined at the junctions
        if k == 9:  # stops 25 m short of its second junction
            line = line[:-2] if len(line) > 3 else line
            line[-1] = moved[b] - 25.0 * along
        lines.append(line)
        if k == 14:  # drawn twice: a second line 7 m off, joined to nothing
            lines.append(line[1:-1] + 7.0 * normal)
    far = junction(N - 1, N - 1) + np.array([150.0, 150.0])
    lines.append(_line(far, far + np.array([0.0, 300.0])))  # spurious
    return lines


def traces(seed: int = 0) -> list[FloatArray]:
    """Trips (x y t rows) along rows 0 and 2 and column 1, fixes every ~15 m, 3 m noise."""
    rng = np.random.default_rng(seed)
    paths = [
        [junction(0, 0), junction(N - 1, 0)],
        [junction(N - 1, 2), junction(0, 2)],
        [junction(1, 0), junction(1, N - 1)],
    ]
    out = []
    for a, b in paths:
        xy = _line(a, b, 15.0) + rng.normal(
            0.0, 3.0, (round(float(np.hypot(*(b - a))) / 15) + 1, 2)
        )
        t = 1.0e9 + 1.5 * np.arange(len(xy))
        out.append(np.column_stack((xy, t)))
    return out


def write_csv(lines: list[FloatArray], vertices: Path, edges: Path) -> None:
    """mapconstruction files: every polyline's vertices, consecutive ones joined."""
    vid = 0
    with vertices.open("w") as fv, edges.open("w") as fe:
        for line in lines:
            for k, (x, y) in enumerate(line):
                vid += 1
                fv.write(f"{vid},{x:.3f},{y:.3f}\n")
                if k:
                    fe.write(f"{vid - 1},{vid - 1},{vid}\n")


def write_traces(trips: list[FloatArray], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, trip in enumerate(trips):
        rows = "".join(f"{x:.3f} {y:.3f} {t:.1f}\n" for x, y, t in trip)
        (folder / f"trip_{k}.txt").write_text(rows)
    return folder
