"""Camera rendering with moderngl on a headless EGL context (Mesa llvmpipe works on CPUs).

The static town (ground, roads with lane markings, junctions, sidewalks, extruded buildings
with facade colours and windows, poles and trees) is one vertex buffer built once; traffic is
an instanced box per vehicle, updated every frame. Lighting is one sun plus ambient, with
exponential fog; `Light` varies both by time of day and weather between drives.

Vertex layout (13 floats): position xyz (net frame, metres, z up), normal xyz, colour rgb,
material params p0 p1 p2, kind. Kinds: 0 plain, 1 facade (p0 = metres along the wall,
p1 = metres above ground, p2 = building seed), 2 road (p0 = lanes from the left edge,
p1 = metres along the road, p2 = lane count; negative when the left edge is a centre line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from ml.sim.town import Town
from ml.sim.traffic import VEHICLE_KINDS, VehiclesNow

FloatArray = npt.NDArray[np.float64]
_FLOATS_PER_VERTEX = 13
SIDEWALK_WIDTH_M = 3.0
# Paving heights: carriageways over junction areas over sidewalks, so where OSM geometry makes
# them overlap (junctions, divided roads) the drivable surface wins.
_ROAD_Z_M = 0.05
_JUNCTION_Z_M = 0.04
_SIDEWALK_Z_M = 0.02
_TILE_M = 60.0
# Beyond this the fog (and the far plane) leave little; tiles further away are not drawn.
_DRAW_DISTANCE_M = 450.0


@dataclass(frozen=True)
class CameraConfig:
    width_px: int = 320
    height_px: int = 180
    hfov_deg: float = 65.0
    mount_height_m: float = 1.3
    forward_offset_m: float = 0.8  # windscreen ahead of the car's centre
    fps: float = 30.0

    def __post_init__(self) -> None:
        if self.width_px % 2 or self.height_px % 2 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("frame size must be positive and even (H.264 yuv420p)")
        if not 20.0 <= self.hfov_deg <= 120.0 or self.fps <= 0 or self.mount_height_m <= 0:
            raise ValueError(f"invalid CameraConfig {self}")

    def to_json(self) -> dict[str, float | int]:
        return {
            "fps": self.fps,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "hfov_deg": self.hfov_deg,
            "mount_height_m": self.mount_height_m,
        }


@dataclass(frozen=True)
class Light:
    sun_dir: tuple[float, float, float]  # unit vector towards the sun
    sun_rgb: tuple[float, float, float]
    ambient_rgb: tuple[float, float, float]
    sky_zenith_rgb: tuple[float, float, float]
    sky_horizon_rgb: tuple[float, float, float]
    fog_density_per_m: float
    window_lit_share: float  # share of windows lit (evenings, nights)
    headlight: float = 0.0  # 0 by day, 1 at night


def _mix(a: tuple[float, ...], b: tuple[float, ...], w: float) -> tuple[float, float, float]:
    return (a[0] * (1 - w) + b[0] * w, a[1] * (1 - w) + b[1] * w, a[2] * (1 - w) + b[2] * w)


def light_for(hour: float, overcast: float, fog_density_per_m: float) -> Light:
    """Plausible light for a local hour (0-24), cloud cover 0-1 and a fog density.

    The sun's elevation follows a simple day arc peaking at 13:00 (Helsinki summer time); low
    sun is warm, night is dark blue with lit windows. Overcast flattens the sun into ambient.
    """
    elev = math.radians(50.0) * math.sin(math.pi * (hour - 5.0) / 16.0)
    azim = math.radians(90.0 + (hour - 5.0) / 16.0 * 180.0)  # east at dawn, west at dusk
    day = float(np.clip(math.sin(elev) / math.sin(math.radians(25.0)), 0.0, 1.0))
    warm = 1.0 - float(np.clip(math.degrees(elev) / 20.0, 0.0, 1.0))
    sun_rgb = _mix((1.0, 0.97, 0.9), (1.0, 0.65, 0.4), warm)
    sun_strength = day * (1.0 - 0.8 * overcast)
    ambient = 0.12 + 0.45 * day
    zenith = _mix((0.03, 0.04, 0.10), _mix((0.30, 0.50, 0.85), (0.62, 0.64, 0.68), overcast), day)
    horizon = _mix((0.08, 0.08, 0.14), _mix((0.75, 0.82, 0.92), (0.78, 0.78, 0.80), overcast), day)
    horizon = _mix(horizon, (1.0, 0.7, 0.5), 0.35 * warm * day * (1 - overcast))
    se = max(elev, math.radians(3.0))
    sun_dir = (math.cos(se) * math.cos(azim), math.cos(se) * math.sin(azim), math.sin(se))
    return Light(
        sun_dir=sun_dir,
        sun_rgb=(sun_rgb[0] * sun_strength, sun_rgb[1] * sun_strength, sun_rgb[2] * sun_strength),
        ambient_rgb=_mix((ambient * 0.8, ambient * 0.85, ambient), (ambient,) * 3, day),
        sky_zenith_rgb=zenith,
        sky_horizon_rgb=horizon,
        fog_density_per_m=fog_density_per_m,
        window_lit_share=float(np.clip(1.0 - day * 1.5, 0.05, 0.6)),
        headlight=1.0 - day,
    )


_VERTEX_SHADER = """
#version 330
uniform mat4 u_mvp;
in vec3 in_pos; in vec3 in_normal; in vec3 in_color; in vec3 in_param; in float in_kind;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec3 v_param; flat out int v_kind;
void main() {
    v_pos = in_pos; v_normal = in_normal; v_color = in_color; v_param = in_param;
    v_kind = int(in_kind + 0.5);
    gl_Position = u_mvp * vec4(in_pos, 1.0);
}
"""

_VEHICLE_VERTEX_SHADER = """
#version 330
uniform mat4 u_mvp;
in vec3 in_pos; in vec3 in_normal;
in vec4 in_xyh;      // x, y, heading, glass (1 for cars and vans)
in vec3 in_size;     // length, width, height
in vec3 in_color;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec3 v_param; flat out int v_kind;
void main() {
    float c = cos(in_xyh.z), s = sin(in_xyh.z);
    vec3 local = in_pos * in_size;
    vec3 world = vec3(in_xyh.x + c * local.x - s * local.y, in_xyh.y + s * local.x + c * local.y,
                      local.z);
    v_pos = world;
    v_normal = vec3(c * in_normal.x - s * in_normal.y, s * in_normal.x + c * in_normal.y,
                    in_normal.z);
    v_color = in_color;
    v_param = vec3(in_pos.x, in_pos.z, in_xyh.w);
    v_kind = 3;
    gl_Position = u_mvp * vec4(world, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_eye; uniform vec3 u_sun_dir; uniform vec3 u_sun_rgb; uniform vec3 u_ambient;
uniform vec3 u_fog_rgb; uniform float u_fog_density; uniform float u_lit_share;
uniform vec3 u_fwd; uniform float u_headlight;
in vec3 v_pos; in vec3 v_normal; in vec3 v_color; in vec3 v_param; flat in int v_kind;
out vec4 f_color;
float hash(vec3 p) { return fract(sin(dot(p, vec3(12.9898, 78.233, 37.719))) * 43758.5453); }
void main() {
    vec3 albedo = v_color;
    vec3 emissive = vec3(0.0);
    vec3 n = normalize(v_normal);
    if (v_kind == 1) {
        // Facade: a grid of windows, one floor per 3.2 m; ground floor has shop windows.
        float col = floor(v_param.x / 2.7), floor_i = floor(v_param.y / 3.2);
        float fu = fract(v_param.x / 2.7), fv = fract(v_param.y / 3.2);
        bool win = fu > 0.22 && fu < 0.78 && fv > 0.30 && fv < 0.80 && v_param.y > 3.2;
        bool shop = v_param.y < 3.2 && v_param.y > 0.5 && fu > 0.08 && fu < 0.92;
        if (win || shop) {
            float h = hash(vec3(col, floor_i, v_param.z));
            albedo = vec3(0.16, 0.19, 0.23) + 0.08 * h;
            if (h < u_lit_share) emissive = vec3(0.95, 0.78, 0.45) * (0.6 + 0.4 * h);
        } else if (fv < 0.06 && v_param.y > 3.0) {
            albedo *= 0.82;  // cornice line between floors
        }
    } else if (v_kind == 2) {
        // Road: dashed lane separators, solid edge lines, centre line when two-way.
        float lanes = abs(v_param.z), x = v_param.x, s = v_param.y;
        float w = 0.12 / 3.2;
        float inner = abs(x - floor(x + 0.5));
        bool sep = x > 0.5 && x < lanes - 0.5 && inner < w && fract(s / 9.0) < 0.35;
        bool edge = x > lanes - 1.5 * w;
        bool centre = v_param.z < 0.0 && x < 1.5 * w;
        bool left_edge = v_param.z > 0.0 && x < 1.5 * w;
        if (sep || edge || left_edge) albedo = vec3(0.85);
        if (centre) albedo = vec3(0.85, 0.75, 0.25);
        albedo *= 0.93 + 0.14 * hash(floor(v_pos * 2.0));
    } else if (v_kind == 3) {
        // Vehicle: a dark glass band on cars and vans, lights at the back.
        if (v_param.z > 0.5 && v_param.y > 0.58 && v_param.y < 0.92 && abs(n.z) < 0.5)
            albedo = vec3(0.08, 0.10, 0.12);
        if (v_param.x < -0.49 && v_param.y > 0.35 && v_param.y < 0.5) {
            albedo = vec3(0.6, 0.05, 0.05); emissive = vec3(0.5, 0.02, 0.02) * u_lit_share;
        }
    } else if (v_kind == 4) {
        albedo *= 0.9 + 0.2 * hash(floor(v_pos * 0.5));
    }
    float diffuse = max(dot(n, u_sun_dir), 0.0);
    float dist = length(v_pos - u_eye);
    // The ego's low beams: a cone ahead, fading with distance (what lights the road at night).
    vec3 to_p = (v_pos - u_eye) / max(dist, 1e-3);
    float beam = pow(max(dot(to_p, u_fwd), 0.0), 12.0) / (1.0 + dist * dist / 400.0);
    vec3 rgb = albedo * (u_ambient + u_sun_rgb * diffuse + vec3(u_headlight * 1.6 * beam))
             + emissive;
    float fog = 1.0 - exp(-u_fog_density * dist);
    f_color = vec4(mix(rgb, u_fog_rgb, fog), 1.0);
}
"""

_SKY_VERTEX_SHADER = """
#version 330
in vec2 in_ndc; out float v_y;
// The scene is drawn upside down (see Renderer.__init__), so image up is clip-space -y.
void main() { v_y = -in_ndc.y; gl_Position = vec4(in_ndc, 0.999, 1.0); }
"""

_SKY_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_zenith; uniform vec3 u_horizon; uniform float u_tan_half_vfov;
in float v_y; out vec4 f_color;
void main() {
    float elev = atan(v_y * u_tan_half_vfov);
    float t = clamp(elev / 0.6, 0.0, 1.0);
    vec3 ground = u_horizon * 0.6;
    f_color = vec4(elev < 0.0 ? ground : mix(u_horizon, u_zenith, sqrt(t)), 1.0);
}
"""

# Facade palette: Helsinki centre's ochre, cream, pale yellow, grey, brick and pastel tones.
_FACADE_RGB = np.array(
    [
        [0.80, 0.65, 0.42],
        [0.88, 0.84, 0.72],
        [0.90, 0.82, 0.55],
        [0.62, 0.62, 0.62],
        [0.62, 0.35, 0.27],
        [0.70, 0.78, 0.70],
        [0.85, 0.70, 0.65],
        [0.75, 0.75, 0.80],
        [0.45, 0.40, 0.36],
    ]
)
_CAR_RGB = np.array(
    [
        [0.85, 0.85, 0.87],
        [0.10, 0.10, 0.11],
        [0.45, 0.47, 0.50],
        [0.55, 0.08, 0.08],
        [0.12, 0.20, 0.45],
        [0.75, 0.75, 0.72],
        [0.20, 0.30, 0.22],
    ]
)
_TRUCK_RGB = np.array(
    [[0.92, 0.92, 0.92], [0.80, 0.20, 0.15], [0.20, 0.35, 0.60], [0.9, 0.75, 0.2]]
)
_BUS_RGB = np.array([[0.15, 0.35, 0.75], [0.95, 0.95, 0.95]])


def _vertices(
    pos: FloatArray, normal: FloatArray, rgb: FloatArray, param: FloatArray, kind: int
) -> FloatArray:
    n = len(pos)
    out = np.empty((n, _FLOATS_PER_VERTEX))
    out[:, 0:3] = pos
    out[:, 3:6] = np.broadcast_to(normal, (n, 3))
    out[:, 6:9] = np.broadcast_to(rgb, (n, 3))
    out[:, 9:12] = np.broadcast_to(param, (n, 3))
    out[:, 12] = kind
    return out


def _quad_tris(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> FloatArray:
    """(M, 3) corners of quads a-b-c-d (M quads) -> (6M, 3) triangle vertices."""
    return np.stack([a, b, c, a, c, d], axis=1).reshape(-1, a.shape[-1])


def ear_clip(poly: FloatArray) -> list[tuple[int, int, int]]:
    """Triangulate a simple polygon (K, 2); robust enough for building and junction outlines."""
    pts = np.asarray(poly, dtype=np.float64)
    idx = list(range(len(pts)))
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if area < 0:
        idx.reverse()
    tris: list[tuple[int, int, int]] = []
    guard = 0
    while len(idx) > 3 and guard < 10 * len(pts):
        guard += 1
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = pts[i0], pts[i1], pts[i2]
            cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            if cross <= 1e-9:
                continue
            if any(_in_tri(pts[j], a, b, c) for j in idx if j not in (i0, i1, i2)):
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            break  # degenerate polygon: fan the rest
    for k in range(1, len(idx) - 1):
        tris.append((idx[0], idx[k], idx[k + 1]))
    return tris


def _in_tri(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> bool:
    d1 = (p[0] - b[0]) * (a[1] - b[1]) - (a[0] - b[0]) * (p[1] - b[1])
    d2 = (p[0] - c[0]) * (b[1] - c[1]) - (b[0] - c[0]) * (p[1] - c[1])
    d3 = (p[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (p[1] - a[1])
    return bool((d1 > 0 and d2 > 0 and d3 > 0) or (d1 < 0 and d2 < 0 and d3 < 0))


def _building_mesh(footprint: FloatArray, height_m: float, seed: int) -> FloatArray:
    pts = footprint
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if area < 0:
        pts = pts[::-1]
    rng = np.random.default_rng(seed)
    rgb = np.clip(_FACADE_RGB[seed % len(_FACADE_RGB)] + rng.normal(0, 0.03, 3), 0, 1)
    a, b = pts, np.roll(pts, -1, axis=0)
    seg = b - a
    length = np.hypot(seg[:, 0], seg[:, 1])
    keep = length > 0.05
    a, b, seg, length = a[keep], b[keep], seg[keep], length[keep]
    u0 = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    parts = []
    for i in range(len(a)):
        normal = np.array([seg[i, 1], -seg[i, 0], 0.0]) / length[i]
        corners = np.array(
            [
                [a[i, 0], a[i, 1], 0.0],
                [b[i, 0], b[i, 1], 0.0],
                [b[i, 0], b[i, 1], height_m],
                [a[i, 0], a[i, 1], height_m],
            ]
        )
        params = np.array(
            [
                [u0[i], 0.0, seed],
                [u0[i] + length[i], 0.0, seed],
                [u0[i] + length[i], height_m, seed],
                [u0[i], height_m, seed],
            ]
        )
        order = [0, 1, 2, 0, 2, 3]
        wall = _vertices(corners[order], normal, rgb, params[order], 1)
        parts.append(wall)
    roof_rgb = rgb * 0.55 + np.array([0.25, 0.2, 0.18]) * 0.45
    tris = ear_clip(pts)
    if tris:
        roof = np.array([[pts[i, 0], pts[i, 1], height_m] for t in tris for i in t])
        parts.append(_vertices(roof, np.array([0.0, 0.0, 1.0]), roof_rgb, np.zeros(3), 0))
    return np.concatenate(parts) if parts else np.empty((0, _FLOATS_PER_VERTEX))


def _offset_polyline(line: FloatArray, offset_m: float) -> FloatArray:
    """Points offset to the left of the travel direction by offset_m (miter-averaged)."""
    d = np.gradient(line, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    left = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return line + left * offset_m


def _strip(
    line: FloatArray, left_m: float, right_m: float, z_m: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Quads between two offsets (left positive) of a polyline: corners (M,3) a, b, c, d."""
    lft = _offset_polyline(line, left_m)
    rgt = _offset_polyline(line, right_m)
    z = np.full((len(line), 1), z_m)
    lft3, rgt3 = np.hstack([lft, z]), np.hstack([rgt, z])
    return rgt3[:-1], rgt3[1:], lft3[1:], lft3[:-1]


def _road_meshes(town: Town, rng: np.random.Generator) -> list[FloatArray]:
    parts: list[FloatArray] = []
    up = np.array([0.0, 0.0, 1.0])
    pairs = {(e.from_node, e.to_node) for e in town.edges.values()}
    for edge in town.edges.values():
        line = edge.shape_m
        if len(line) < 2:
            continue
        half = edge.lane_count * edge.lane_width_m / 2.0
        two_way = (edge.to_node, edge.from_node) in pairs
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
        a, b, c, d = _strip(line, half, -half, _ROAD_Z_M)
        lanes = float(edge.lane_count)
        pa = np.stack([np.full(len(s) - 1, lanes), s[:-1], np.zeros(len(s) - 1)], axis=1)
        pb = np.stack([np.full(len(s) - 1, lanes), s[1:], np.zeros(len(s) - 1)], axis=1)
        pc = np.stack([np.zeros(len(s) - 1), s[1:], np.zeros(len(s) - 1)], axis=1)
        pd = np.stack([np.zeros(len(s) - 1), s[:-1], np.zeros(len(s) - 1)], axis=1)
        params = _quad_tris(pa, pb, pc, pd)
        params[:, 2] = -lanes if two_way else lanes
        parts.append(_vertices(_quad_tris(a, b, c, d), up, np.array([0.28, 0.28, 0.30]), params, 2))
        sides = [(-half, -half - SIDEWALK_WIDTH_M)]
        if not two_way:
            sides.append((half + SIDEWALK_WIDTH_M, half))
        for left_m, right_m in sides:
            a, b, c, d = _strip(line, left_m, right_m, _SIDEWALK_Z_M)
            parts.append(
                _vertices(_quad_tris(a, b, c, d), up, np.array([0.55, 0.54, 0.52]), np.zeros(3), 4)
            )
        parts.extend(_street_furniture(line, s, -half - SIDEWALK_WIDTH_M + 0.8, rng))
    for shape in town.junction_shapes_m.values():
        tris = ear_clip(shape)
        if tris:
            pos = np.array([[shape[i, 0], shape[i, 1], _JUNCTION_Z_M] for t in tris for i in t])
            parts.append(_vertices(pos, up, np.array([0.27, 0.27, 0.29]), np.zeros(3), 4))
    return parts


def _box(center: FloatArray, size: FloatArray, rgb: FloatArray) -> FloatArray:
    """Axis-aligned box with its base at center[2]."""
    cx, cy, z0 = center
    hx, hy, h = size[0] / 2, size[1] / 2, size[2]
    faces = []
    for normal, quad in _unit_box_faces():
        corners = np.array([[cx + q[0] * hx * 2, cy + q[1] * hy * 2, z0 + q[2] * h] for q in quad])
        faces.append(_vertices(corners[[0, 1, 2, 0, 2, 3]], np.array(normal), rgb, np.zeros(3), 0))
    return np.concatenate(faces)


def _unit_box_faces() -> list[tuple[tuple[float, float, float], list[tuple[float, float, float]]]]:
    """Faces of the box x, y in [-0.5, 0.5], z in [0, 1], counter-clockwise from outside."""
    return [
        ((1, 0, 0), [(0.5, -0.5, 0), (0.5, 0.5, 0), (0.5, 0.5, 1), (0.5, -0.5, 1)]),
        ((-1, 0, 0), [(-0.5, 0.5, 0), (-0.5, -0.5, 0), (-0.5, -0.5, 1), (-0.5, 0.5, 1)]),
        ((0, 1, 0), [(0.5, 0.5, 0), (-0.5, 0.5, 0), (-0.5, 0.5, 1), (0.5, 0.5, 1)]),
        ((0, -1, 0), [(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, -0.5, 1), (-0.5, -0.5, 1)]),
        ((0, 0, 1), [(-0.5, -0.5, 1), (0.5, -0.5, 1), (0.5, 0.5, 1), (-0.5, 0.5, 1)]),
    ]


def _street_furniture(
    line: FloatArray, s: FloatArray, offset_m: float, rng: np.random.Generator
) -> list[FloatArray]:
    """Lamp posts and trees along the sidewalk, every ~20 m, seeded."""
    side = _offset_polyline(line, offset_m)
    parts: list[FloatArray] = []
    for s_m in np.arange(8.0, s[-1] - 4.0, 20.0 + rng.uniform(-4, 4)):
        x = np.interp(s_m, s, side[:, 0])
        y = np.interp(s_m, s, side[:, 1])
        if rng.random() < 0.5:
            parts.append(_box(np.array([x, y, 0.0]), np.array([0.18, 0.18, 6.5]), np.full(3, 0.3)))
        else:
            trunk_rgb = np.array([0.35, 0.25, 0.18])
            leaf_rgb = np.array([0.22, 0.42, 0.18]) * rng.uniform(0.8, 1.2)
            parts.append(_box(np.array([x, y, 0.0]), np.array([0.35, 0.35, 2.6]), trunk_rgb))
            size = rng.uniform(2.5, 4.0)
            parts.append(_box(np.array([x, y, 2.4]), np.array([size, size, size * 0.9]), leaf_rgb))
    return parts


def town_mesh(town: Town, seed: int = 0) -> npt.NDArray[np.float32]:
    """All static geometry of the town as (N, 13) float32 vertices."""
    rng = np.random.default_rng(seed)
    parts: list[FloatArray] = []
    xy = np.array(list(town.junctions_m.values()))
    lo, hi = xy.min(axis=0) - 800, xy.max(axis=0) + 800
    ground = np.array([[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0], [hi[0], hi[1], 0.0]])
    ground = np.vstack([ground, [[lo[0], lo[1], 0.0], [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]]])
    parts.append(
        _vertices(ground, np.array([0.0, 0.0, 1.0]), np.array([0.36, 0.38, 0.32]), np.zeros(3), 4)
    )
    parts.extend(_road_meshes(town, rng))
    for i, b in enumerate(town.buildings):
        parts.append(_building_mesh(b.footprint_m, b.height_m, i))
    return np.concatenate(parts).astype(np.float32)


@dataclass(frozen=True)
class Tiles:
    first: npt.NDArray[np.int64]  # first vertex of each tile
    count: npt.NDArray[np.int64]
    centre_m: FloatArray  # (T, 2)
    radius_m: FloatArray  # (T,) every vertex of the tile lies within this of its centre


def tile_mesh(
    mesh: npt.NDArray[np.float32], tile_m: float = _TILE_M
) -> tuple[npt.NDArray[np.float32], Tiles]:
    """Sort triangles into square tiles so a frame draws only the tiles it can see.

    llvmpipe shades every vertex it is given; a town has ~50k, most of them behind the
    camera or far away, and culling them by tile roughly halves the render time.
    """
    tris = mesh.reshape(-1, 3, _FLOATS_PER_VERTEX)
    centroid = tris[:, :, :2].mean(axis=1)
    key = np.floor(centroid / tile_m).astype(np.int64)
    _, tile_of = np.unique(key, axis=0, return_inverse=True)
    tile_of = tile_of.ravel()
    order = np.argsort(tile_of, kind="stable")
    tris, tile_of = tris[order], tile_of[order]
    starts = np.flatnonzero(np.r_[True, np.diff(tile_of) != 0])
    counts = np.diff(np.r_[starts, len(tris)])
    centres = np.empty((len(starts), 2))
    radii = np.empty(len(starts))
    for i, (a, n) in enumerate(zip(starts, counts, strict=True)):
        pts = tris[a : a + n, :, :2].reshape(-1, 2).astype(np.float64)
        centres[i] = (pts.min(axis=0) + pts.max(axis=0)) / 2
        radii[i] = float(np.max(np.hypot(*(pts - centres[i]).T)))
    tiles = Tiles(starts * 3, counts * 3, centres, radii)
    return np.ascontiguousarray(tris.reshape(-1, _FLOATS_PER_VERTEX)), tiles


def _unit_box_vertices() -> npt.NDArray[np.float32]:
    rows = []
    for normal, quad in _unit_box_faces():
        for k in (0, 1, 2, 0, 2, 3):
            rows.append([*quad[k], *normal])
    return np.array(rows, dtype=np.float32)


def perspective(hfov_deg: float, aspect: float, near_m: float, far_m: float) -> FloatArray:
    f_x = 1.0 / math.tan(math.radians(hfov_deg) / 2)
    f_y = f_x * aspect
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f_x, f_y
    m[2, 2] = (far_m + near_m) / (near_m - far_m)
    m[2, 3] = 2 * far_m * near_m / (near_m - far_m)
    m[3, 2] = -1.0
    return m


def look_along(eye: FloatArray, heading_rad: float, pitch_rad: float = 0.0) -> FloatArray:
    """View matrix of a camera at eye looking along heading (z up, no roll)."""
    fwd = np.array(
        [
            math.cos(heading_rad) * math.cos(pitch_rad),
            math.sin(heading_rad) * math.cos(pitch_rad),
            math.sin(pitch_rad),
        ]
    )
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = right, up, -fwd
    m[:3, 3] = -m[:3, :3] @ eye
    return m


class Renderer:
    """Renders frames of one town from a pinhole camera; one EGL context per renderer."""

    def __init__(self, town: Town, camera: CameraConfig, seed: int = 0) -> None:
        import moderngl

        self.camera = camera
        # moderngl's stub types `backend` wrongly (a dict); the runtime takes the name.
        self.ctx = moderngl.create_standalone_context(backend="egl")  # type: ignore[arg-type]
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.vprog = self.ctx.program(
            vertex_shader=_VEHICLE_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER
        )
        self.sky = self.ctx.program(
            vertex_shader=_SKY_VERTEX_SHADER, fragment_shader=_SKY_FRAGMENT_SHADER
        )
        mesh, self.tiles = tile_mesh(town_mesh(town, seed))
        self.vao = self.ctx.vertex_array(
            self.prog,
            [
                (
                    self.ctx.buffer(mesh.tobytes()),
                    "3f 3f 3f 3f 1f",
                    "in_pos",
                    "in_normal",
                    "in_color",
                    "in_param",
                    "in_kind",
                )
            ],
        )
        self.triangle_count = len(mesh) // 3
        self.box_vbo = self.ctx.buffer(_unit_box_vertices().tobytes())
        self.inst_vbo = self.ctx.buffer(reserve=4096 * 10 * 4, dynamic=True)
        self.vehicle_vao = self.ctx.vertex_array(
            self.vprog,
            [
                (self.box_vbo, "3f 3f", "in_pos", "in_normal"),
                (self.inst_vbo, "4f 3f 3f/i", "in_xyh", "in_size", "in_color"),
            ],
        )
        sky_quad = np.array([-1, -1, 1, -1, 1, 1, -1, -1, 1, 1, -1, 1], dtype=np.float32)
        self.sky_vao = self.ctx.vertex_array(
            self.sky, [(self.ctx.buffer(sky_quad.tobytes()), "2f", "in_ndc")]
        )
        w, h = camera.width_px, camera.height_px
        self.fbo = self.ctx.framebuffer(
            color_attachments=[self.ctx.renderbuffer((w, h))],
            depth_attachment=self.ctx.depth_renderbuffer((w, h)),
        )
        # GL's first row is the bottom one; rendering upside down (y flipped in clip space,
        # so triangles wind the other way) lets the read-back be the image as is, no copy.
        self.proj = np.diag([1.0, -1.0, 1.0, 1.0]) @ perspective(camera.hfov_deg, w / h, 0.3, 800.0)
        self.ctx.front_face = "cw"
        self.tan_half_vfov = math.tan(math.radians(camera.hfov_deg) / 2) * h / w

    def set_light(self, light: Light) -> None:
        fog = light.sky_horizon_rgb
        for prog in (self.prog, self.vprog):
            _set(prog, "u_sun_dir", light.sun_dir)
            _set(prog, "u_sun_rgb", light.sun_rgb)
            _set(prog, "u_ambient", light.ambient_rgb)
            _set(prog, "u_fog_rgb", fog)
            _set(prog, "u_fog_density", light.fog_density_per_m)
            _set(prog, "u_lit_share", light.window_lit_share)
            _set(prog, "u_headlight", light.headlight)
        _set(self.sky, "u_zenith", light.sky_zenith_rgb)
        _set(self.sky, "u_horizon", light.sky_horizon_rgb)
        _set(self.sky, "u_tan_half_vfov", self.tan_half_vfov)

    def render(
        self,
        x_m: float,
        y_m: float,
        heading_rad: float,
        vehicles: VehiclesNow | None,
        pitch_rad: float = 0.0,
    ) -> npt.NDArray[np.uint8]:
        """One RGB frame (H, W, 3) uint8 from the ego pose (vehicle centre, net frame)."""
        import moderngl

        cam = self.camera
        eye = np.array(
            [
                x_m + cam.forward_offset_m * math.cos(heading_rad),
                y_m + cam.forward_offset_m * math.sin(heading_rad),
                cam.mount_height_m,
            ]
        )
        mvp = (self.proj @ look_along(eye, heading_rad, pitch_rad)).astype("f4")
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 1.0)
        self.ctx.disable(self._depth_flag() | self._cull_flag())
        self.sky_vao.render()
        self.ctx.enable(self._depth_flag() | self._cull_flag())
        for prog in (self.prog, self.vprog):
            uniform = prog["u_mvp"]
            assert isinstance(uniform, moderngl.Uniform)
            uniform.write(mvp.T.tobytes())
            _set(prog, "u_eye", tuple(float(v) for v in eye))
            _set(prog, "u_fwd", (math.cos(heading_rad), math.sin(heading_rad), 0.0))
        for first, count in self._visible_runs(eye, heading_rad):
            self.vao.render(first=first, vertices=count)
        if vehicles is not None and len(vehicles.ids):
            inst = _vehicle_instances(vehicles, eye)
            if len(inst):
                self.inst_vbo.orphan(max(len(inst) * 40, 40))
                self.inst_vbo.write(inst.tobytes())
                self.vehicle_vao.render(instances=len(inst))
        img = np.empty((cam.height_px, cam.width_px, 3), dtype=np.uint8)
        self.fbo.read_into(img, components=3, alignment=1)
        return img

    def _visible_runs(self, eye: FloatArray, heading_rad: float) -> list[tuple[int, int]]:
        """Vertex ranges of the tiles that can be in view (merged when adjacent)."""
        t = self.tiles
        d = np.hypot(t.centre_m[:, 0] - eye[0], t.centre_m[:, 1] - eye[1])
        along = (t.centre_m[:, 0] - eye[0]) * math.cos(heading_rad) + (
            t.centre_m[:, 1] - eye[1]
        ) * math.sin(heading_rad)
        # In front (with its radius as slack), and not beyond the draw distance.
        visible = (d - t.radius_m < _DRAW_DISTANCE_M) & (along > -t.radius_m)
        runs: list[tuple[int, int]] = []
        for first, count in zip(t.first[visible], t.count[visible], strict=True):
            if runs and runs[-1][0] + runs[-1][1] == first:
                runs[-1] = (runs[-1][0], runs[-1][1] + int(count))
            else:
                runs.append((int(first), int(count)))
        return runs

    def _depth_flag(self) -> int:
        import moderngl

        return int(moderngl.DEPTH_TEST)

    def _cull_flag(self) -> int:
        import moderngl

        return int(moderngl.CULL_FACE)

    def release(self) -> None:
        self.ctx.release()


def _set(prog: Any, name: str, value: float | tuple[float, ...]) -> None:
    # Uniforms the compiler optimised out are absent; setting them would raise KeyError.
    if name in prog:
        prog[name].value = value


def _vehicle_instances(
    v: VehiclesNow, eye: FloatArray, max_dist_m: float = 250.0
) -> npt.NDArray[np.float32]:
    near = np.hypot(v.x_m - eye[0], v.y_m - eye[1]) < max_dist_m
    rows = []
    for vid, kind, x, y, h in zip(
        v.ids[near], v.kind[near], v.x_m[near], v.y_m[near], v.heading_rad[near], strict=True
    ):
        k = VEHICLE_KINDS[int(kind)]
        if k.name == "truck":
            rgb = _TRUCK_RGB[vid % len(_TRUCK_RGB)]
        elif k.name == "bus":
            rgb = _BUS_RGB[vid % len(_BUS_RGB)]
        else:
            rgb = _CAR_RGB[vid % len(_CAR_RGB)]
        glass = 1.0 if k.name in ("car", "van") else 0.0
        rows.append([x, y, h, glass, k.length_m, k.width_m, k.height_m, *rgb])
    return np.array(rows, dtype=np.float32).reshape(-1, 10)
