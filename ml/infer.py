"""A loaded model + map -> localize / navigate on arrays (issue 17); no HTTP, no database.

The service's runtime (app/runtime) keeps one `LoadedLocalizer` / `LoadedNavigator` per model
version and calls the functions here from a thread pool. A model runs through a `Forward`:
numpy arrays in, numpy arrays out, so torch (`TorchForward`) and onnxruntime (`OnnxForward`)
are interchangeable behind it.

Localization of one frame (paper § Learning to Localize): the frame resized to the net's
input, its dot (and half-dot) logits through a sigmoid, decoded by ml.postprocess into a pose
on the output grid; the confidence is the mean dot probability over the decoded disc (1 for a
perfect dot, near 0 when the net barely found one). A session smooths the per-frame answers
over time with Ours3 (`smooth_history`: projection onto the map and a causal line fit over the
last seconds, ml.postprocess.project_and_smooth), whose state is just the recent per-frame
answers, so it can live in a shared cache and two API workers give the same answer. Or with
Ours4 (`filter_step`: ml.postprocess_filter's particle filter on the road graph, the
localization benchmark's best), whose state is a small particle set serialised into the
session (`SESSION_PARTICLES` particles, its random stream seeded from the session and the
step, so any worker continues it exactly).

PoseNet runs (posenet15 / posenet17) serve too: the net regresses (x, y) in the output grid's
normalised units and the heading as (cos, sin) (ml.nets.posenet); there is no dot map, so the
confidence is the regressed position's closeness to a mapped road, exp(-d / 10 m) (1 on a
road, 0.37 at 10 m: a regression says nothing of its own doubt, and a pose far from every
road the car can be on is the one sign of a wrong one), and Ours4 falls back to Ours3.

Navigation of one frame (paper § Learning to Navigate): the current RGB frame, three gray
frames of the last 2 s, and the two 1 px = 1 m map crops around the pose (all roads; the
route only) -> 7 ego-frame points, whose per-second speed and steering come from
ml.trajectory (the one definition).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from ml.data.localize import RGB_MEAN, RGB_STD, output_grid
from ml.postprocess import Estimate, Estimates, SmoothConfig, decode_frame, project_and_smooth
from ml.postprocess_filter import FilterConfig, FilterOutput, RoadGraphFilter
from ml.roadmap.graph import SegmentId
from ml.roadmap.map import RoadMap
from ml.roadmap.project import MapProjector, ProjectConfig
from ml.roadmap.raster import AreaRaster, area_raster, ego_crop, route_layer
from ml.trajectory import TRAJ_STEPS, speed_steering_to_traj, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]
Forward = Callable[..., tuple[npt.NDArray[Any], ...]]

GRAY_FRAMES = 3  # the navigator's past frames, newest first
PAST_OFFSETS_S = (0.7, 1.3, 2.0)  # ml.frames.FramesConfig's default; a run records its own


class TorchForward:
    """An nn.Module in eval mode behind the Forward interface (CPU or a CUDA device)."""

    def __init__(self, module: Any, device: str = "cpu") -> None:
        import torch

        self._torch = torch
        self.device = torch.device(device)
        self.module = module.to(self.device).eval()

    def __call__(self, *inputs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], ...]:
        torch = self._torch
        with torch.inference_mode():
            out = self.module(
                *(torch.from_numpy(np.ascontiguousarray(x)).to(self.device) for x in inputs)
            )
        outs = out if isinstance(out, tuple | list) else (out,)
        return tuple(o.detach().cpu().numpy() for o in outs)


class OnnxForward:
    """An exported model (ml/export.py) in onnxruntime; inputs in the export's order."""

    def __init__(self, path: Path, threads: int = 1) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        # One intra-op thread: the API runs many requests side by side in its thread pool.
        options.intra_op_num_threads = threads
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.names = [i.name for i in self.session.get_inputs()]

    def __call__(self, *inputs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], ...]:
        feeds = {n: np.ascontiguousarray(x) for n, x in zip(self.names, inputs, strict=True)}
        return tuple(np.asarray(o) for o in self.session.run(None, feeds))


# --------------------------------------------------------------------------- localize


@dataclass(frozen=True)
class LocalizerSpec:
    """What inference needs to know of how the localizer was trained (ml.data.localize)."""

    rgb_size_px: tuple[int, int] = (160, 90)  # (width, height) of the net's input
    out_size_px: tuple[int, int] = (128, 128)  # (width, height) of the output grid
    dot_radius_px: float = 15.0
    margin_m: float = 20.0
    out_maps: int = 1  # 1: dot; 2: dot + half-dot (heading)
    method: str = "seg"  # a posenet method regresses the pose: no dot map
    smoothing: str | None = None  # a session's smoothing when the request names none

    @property
    def regression(self) -> bool:
        return self.method in POSENET_METHODS

    def __post_init__(self) -> None:
        if self.method not in (*SEG_METHODS, *POSENET_METHODS):
            raise ValueError(f"LocalizerSpec.method {self.method!r} is not a served method")
        if self.smoothing not in (None, *SMOOTHING_METHODS):
            raise ValueError(f"LocalizerSpec.smoothing must be one of {SMOOTHING_METHODS}")
        if self.out_maps not in (1, 2):
            raise ValueError("LocalizerSpec.out_maps must be 1 or 2")
        if not self.dot_radius_px >= 1.0:
            raise ValueError("LocalizerSpec.dot_radius_px must be >= 1")


@dataclass(frozen=True, eq=False)
class LoadedLocalizer:
    forward: Forward
    spec: LocalizerSpec
    grid: AreaRaster  # the output grid on the model's map
    road_projector: MapProjector | None = None  # PoseNet's confidence: distance to a road

    @classmethod
    def build(cls, forward: Forward, spec: LocalizerSpec, road_map: RoadMap) -> LoadedLocalizer:
        grid = output_grid(road_map, spec.out_size_px, spec.margin_m)
        # No distance cut-off: the confidence falls off smoothly however far the pose is.
        roads = (
            MapProjector.build(road_map, ProjectConfig(max_dist_m=math.inf))
            if spec.regression
            else None
        )
        return cls(forward, spec, grid, roads)


@dataclass(frozen=True, eq=False)
class FrameLocalization:
    estimate: Estimate  # local frame, metres and radians CCW from x
    confidence: float  # [0, 1]
    # The dot (and half-dot) probability maps on the output grid, for Ours4; None for PoseNet.
    dot_prob: FloatArray | None = None
    half_prob: FloatArray | None = None


def prepare_rgb(image: U8Array, size_px: tuple[int, int]) -> npt.NDArray[np.float32]:
    """(H, W, 3) uint8 RGB -> (1, 3, h, w) float32 normalised as in training."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got {image.shape}")
    resized = cv2.resize(image, size_px, interpolation=cv2.INTER_AREA)
    x = (np.asarray(resized, np.float32).transpose(2, 0, 1) - RGB_MEAN) / RGB_STD
    return np.ascontiguousarray(x[None])


def _sigmoid(x: npt.NDArray[Any]) -> FloatArray:
    return np.asarray(1.0 / (1.0 + np.exp(-np.asarray(x, np.float64))), np.float64)


def _disc_mean(prob: FloatArray, grid: AreaRaster, estimate: Estimate, radius_px: float) -> float:
    col, row = grid.to_px((estimate.x_m, estimate.y_m))
    rows, cols = np.ogrid[0 : prob.shape[0], 0 : prob.shape[1]]
    disc = (cols - col) ** 2 + (rows - row) ** 2 <= radius_px**2
    return float(prob[disc].mean()) if disc.any() else 0.0


def localize_frame(model: LoadedLocalizer, image: U8Array) -> FrameLocalization:
    """One RGB frame (H, W, 3) uint8 -> its pose estimate (ml.postprocess.decode_frame, or
    PoseNet's regression)."""
    (logits, *_) = model.forward(prepare_rgb(image, model.spec.rgb_size_px))
    if model.spec.regression:
        return _posenet_frame(model, np.asarray(logits[0], np.float64))
    probs = _sigmoid(logits[0])
    half = probs[1] if model.spec.out_maps > 1 and probs.shape[0] > 1 else None
    estimate = decode_frame(probs[0], half, model.grid, model.spec.dot_radius_px)
    confidence = (
        _disc_mean(probs[0], model.grid, estimate, model.spec.dot_radius_px)
        if estimate.valid
        else 0.0
    )
    return FrameLocalization(estimate, confidence, probs[0], half)


POSENET_CONFIDENCE_M = 10.0  # distance to a road at which PoseNet's confidence is 1/e


def posenet_norm(grid: AreaRaster) -> tuple[float, float, float]:
    """(centre_x_m, centre_y_m, half_extent_m): ml.tasks.localizer.grid_pose_norm, in numpy
    (the same arithmetic; that module imports torch)."""
    w, h = grid.width_px, grid.height_px
    centre = grid.to_m(np.array([(w - 1) / 2.0, (h - 1) / 2.0]))
    return float(centre[0]), float(centre[1]), max(w, h) / (2.0 * grid.px_per_m)


def _posenet_frame(model: LoadedLocalizer, out: FloatArray) -> FrameLocalization:
    """PoseNet's (4,) output -> the pose (ml.nets.posenet.decode_pose) and the confidence of
    the module docstring."""
    cx, cy, half_m = posenet_norm(model.grid)
    x_m, y_m = float(out[0] * half_m + cx), float(out[1] * half_m + cy)
    heading = math.atan2(float(out[3]), float(out[2]))
    ok = math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(heading)
    if not ok:
        return FrameLocalization(Estimate(math.nan, math.nan, math.nan, False, False), 0.0)
    assert model.road_projector is not None  # built for every regression spec
    dist_m = float(model.road_projector.project([[x_m, y_m]]).dist_m[0])
    confidence = math.exp(-dist_m / POSENET_CONFIDENCE_M)
    return FrameLocalization(Estimate(x_m, y_m, heading, True, True), confidence)


@dataclass(frozen=True)
class Observation:
    """One frame's raw answer in a session's history (JSON-friendly: NaN never stored)."""

    t_s: float
    x_m: float | None
    y_m: float | None
    heading_rad: float | None

    @classmethod
    def of(cls, t_s: float, estimate: Estimate) -> Observation:
        ok = estimate.valid
        return cls(
            t_s,
            estimate.x_m if ok else None,
            estimate.y_m if ok else None,
            estimate.heading_rad if ok and estimate.heading_valid else None,
        )


def smoothing_projector(road_map: RoadMap, config: SmoothConfig | None = None) -> MapProjector:
    """The projector Ours3 uses (its heading limit and distance cut-off)."""
    cfg = config or SmoothConfig()
    return MapProjector.build(
        road_map,
        ProjectConfig(max_heading_diff_rad=cfg.max_heading_diff_rad, max_dist_m=cfg.max_project_m),
    )


def smooth_history(
    history: Sequence[Observation],
    road_map: RoadMap,
    projector: MapProjector,
    config: SmoothConfig | None = None,
) -> Estimate:
    """Ours3 over a session's history (sorted by t_s), read at its last frame."""
    if not history:
        raise ValueError("an empty history has no estimate")
    nan = math.nan
    estimates = Estimates.from_list(
        [
            Estimate(
                nan if o.x_m is None else o.x_m,
                nan if o.y_m is None else o.y_m,
                nan if o.heading_rad is None else o.heading_rad,
                o.x_m is not None,
                o.x_m is not None and o.heading_rad is not None,
            )
            for o in history
        ]
    )
    t = np.array([o.t_s for o in history], dtype=np.float64)
    out = project_and_smooth(t, estimates, road_map, config, projector)
    return out[len(history) - 1]


SESSION_PARTICLES = 256  # small: the particle set travels through the session cache per frame


def session_filter(road_map: RoadMap, model: LoadedLocalizer) -> RoadGraphFilter:
    """The Ours4 filter of a session on this map and model, without state: one per (map,
    model) in a process; filter_step copies it for each frame (its map table is the costly
    part, its particle state is small)."""
    config = FilterConfig(n_particles=SESSION_PARTICLES)
    return RoadGraphFilter(road_map, model.grid, model.spec.dot_radius_px, config)


def _b64(array: npt.NDArray[Any]) -> str:
    import base64

    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode()


def _unb64(text: str, dtype: type[np.generic]) -> npt.NDArray[Any]:
    import base64

    return np.frombuffer(base64.b64decode(text), dtype=dtype).copy()


@dataclass(frozen=True)
class FilterStep:
    output: FilterOutput
    state: dict[str, Any]  # JSON: what the next frame's filter_step starts from
    last_informative_t_s: float | None  # the last frame whose dot map carried information


def filter_step(
    template: RoadGraphFilter,
    state: dict[str, Any] | None,
    seed: int,
    t_s: float,
    frame: FrameLocalization,
) -> FilterStep:
    """One Ours4 step of a session: the particles of `state` (None: a new track; from
    filter_step before, on the same template) moved to t_s and weighed by this frame's dot
    map. Exact and deterministic: the random stream is seeded by (seed, step), so two
    workers continuing the same state give the same answer."""
    import copy

    if frame.dot_prob is None:
        raise ValueError("Ours4 needs the frame's dot map (a segmentation localizer)")
    filt = copy.copy(template)  # shares the map table; the particle arrays are set below
    filt.reset()
    steps = 0
    last_info: float | None = None
    if state is not None:
        steps = int(state["steps"])
        last_info = state.get("last_informative_t_s")
        filt.seg = _unb64(state["seg"], np.int64)
        filt.s_m = _unb64(state["s_m"], np.float64)
        filt.speed_mps = _unb64(state["speed_mps"], np.float64)
        filt.weight = _unb64(state["weight"], np.float64)
        # The filter's own clock and start flag (ml.postprocess_filter keeps them private;
        # this is its serialisation, kept beside the one caller that needs it).
        filt._t_s = float(state["t_s"])
        filt._initialised = bool(state["initialised"])
    filt.rng = np.random.default_rng([seed, steps])
    out = filt.step(t_s, frame.dot_prob, frame.half_prob)
    if out.informative:
        last_info = t_s
    new_state = {
        "steps": steps + 1,
        "t_s": t_s,
        "initialised": bool(filt._initialised),
        "last_informative_t_s": last_info,
        "seg": _b64(filt.seg.astype(np.int64)),
        "s_m": _b64(filt.s_m.astype(np.float64)),
        "speed_mps": _b64(filt.speed_mps.astype(np.float64)),
        "weight": _b64(filt.weight.astype(np.float64)),
    }
    return FilterStep(out, new_state, last_info)


@dataclass(frozen=True)
class MapPlace:
    segment: SegmentId
    dist_along_m: float
    heading_rad: float  # the segment's tangent there


def place_on_map(
    projector: MapProjector, x_m: float, y_m: float, heading_rad: float | None
) -> MapPlace | None:
    """The segment (agreeing with the heading, when there is one) and distance along it."""
    h = None if heading_rad is None or not math.isfinite(heading_rad) else [heading_rad]
    proj = projector.project([[x_m, y_m]], h)
    if not bool(proj.valid[0]):
        return None
    return MapPlace(
        projector.seg_ids[int(proj.segment[0])], float(proj.arc_m[0]), float(proj.heading_rad[0])
    )


# --------------------------------------------------------------------------- navigate


@dataclass(frozen=True)
class NavigatorSpec:
    """The navigator's input sizes (ml.nets.navigator) and how its map crops are drawn."""

    rgb_hw_px: tuple[int, int] = (90, 160)
    gray_hw_px: tuple[int, int] = (54, 96)
    crop_px: int = 128
    road_width_m: float = 3.0
    commands: bool = False  # the net outputs (speed, steering) per second, not points
    past_offsets_s: tuple[float, ...] = PAST_OFFSETS_S  # how far back its gray frames are

    def __post_init__(self) -> None:
        if self.crop_px < 8 or self.road_width_m <= 0:
            raise ValueError("NavigatorSpec: crop_px >= 8 and road_width_m > 0")


@dataclass(frozen=True, eq=False)
class LoadedNavigator:
    forward: Forward
    spec: NavigatorSpec
    all_roads: AreaRaster  # 1 px = 1 m, every segment

    @classmethod
    def build(cls, forward: Forward, spec: NavigatorSpec, road_map: RoadMap) -> LoadedNavigator:
        return cls(forward, spec, area_raster(road_map, road_width_m=spec.road_width_m))


@dataclass(frozen=True)
class FrameGuidance:
    traj_m: FloatArray  # (7, 2) ego frame, x forward, y left, one point per second
    speed_mps: FloatArray  # (7,)
    steering_rad: FloatArray  # (7,)


def to_gray(image: U8Array, hw_px: tuple[int, int]) -> U8Array:
    """(H, W, 3) RGB or (H, W) gray uint8 -> (h, w) gray at the net's size."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = hw_px
    return np.asarray(cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA), np.uint8)


def map_crops(
    model: LoadedNavigator,
    road_map: RoadMap,
    pose: tuple[float, float, float],
    route_segments: Sequence[SegmentId],
) -> U8Array:
    """(2, S, S): the all-roads and route-only crops around pose (x_m, y_m, heading_rad)."""
    x, y, heading = pose
    size = model.spec.crop_px
    # The route is drawn on a small grid around the pose only (half the crop's diagonal).
    half_m = size * math.sqrt(0.5) + 2.0
    x0, y0 = math.floor(x - half_m), math.ceil(y + half_m)
    side = math.ceil(2 * half_m) + 2
    local = AreaRaster(np.zeros((side, side), dtype=np.uint8), float(x0), float(y0), 1.0)
    route = route_layer(local, road_map, list(route_segments), model.spec.road_width_m)
    return np.stack(
        (
            ego_crop(model.all_roads, (x, y), heading, size),
            ego_crop(route, (x, y), heading, size),
        )
    )


def navigate_frame(
    model: LoadedNavigator,
    road_map: RoadMap,
    image: U8Array,
    past_gray: Sequence[U8Array],
    pose: tuple[float, float, float],
    route_segments: Sequence[SegmentId],
) -> FrameGuidance:
    """The current RGB frame, GRAY_FRAMES past frames (about spec.past_offsets_s ago, in
    that order; RGB or gray, any size), the pose and the route -> the 7-point trajectory."""
    if len(past_gray) != GRAY_FRAMES:
        raise ValueError(f"navigate_frame needs {GRAY_FRAMES} past frames, got {len(past_gray)}")
    h, w = model.spec.rgb_hw_px
    rgb = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)[None]
    gray = np.stack([to_gray(g, model.spec.gray_hw_px) for g in past_gray])[None]
    maps = map_crops(model, road_map, pose, route_segments)[None]
    first, second = model.forward(
        np.ascontiguousarray(rgb, np.uint8), np.ascontiguousarray(gray), maps
    )[:2]
    if model.spec.commands:
        # (speed, steering) nets: points through the inverse of the one definition.
        points = speed_steering_to_traj(
            np.asarray(first[0], np.float64), np.asarray(second[0], np.float64)
        )
    else:
        best = int(np.argmax(second[0])) if second.shape[-1] > 1 else 0
        points = np.asarray(first[0, best], np.float64).reshape(TRAJ_STEPS, 2)
    speed, steering = traj_to_speed_steering(points)
    return FrameGuidance(points, speed, steering)


def ego_to_local(points_m: FloatArray, pose: tuple[float, float, float]) -> FloatArray:
    """(K, 2) ego points (x forward, y left) -> the local frame at pose (x, y, heading_rad)."""
    x, y, h = pose
    c, s = math.cos(h), math.sin(h)
    ego = np.asarray(points_m, np.float64)
    return np.stack((x + c * ego[:, 0] - s * ego[:, 1], y + s * ego[:, 0] + c * ego[:, 1]), 1)


# --------------------------------------------------------------------------- runs on disk

SERVING = "serving.json"  # the spec inference needs, written beside a run's checkpoint
SEG_METHODS = ("seg", "ours1", "ours2")
POSENET_METHODS = ("posenet15", "posenet17")
SMOOTHING_METHODS = ("ours3", "ours4")
COMMAND_METHODS = ("pilotnet7", "hecker7")


def _run_config(run_dir: Path) -> dict[str, Any]:
    import json

    from ml.train import CONFIG

    data: dict[str, Any] = json.loads((Path(run_dir) / CONFIG).read_text())
    return data


def _state_dict(run_dir: Path) -> dict[str, Any]:
    import torch

    from ml.train import CHECKPOINT

    state = torch.load(Path(run_dir) / CHECKPOINT, map_location="cpu", weights_only=True)
    model: dict[str, Any] = state["model"]
    return model


def write_serving_spec(run_dir: Path, first_train_frames: Path | None = None) -> dict[str, Any]:
    """Write serving.json for a finished run (its config.json says the task) and return it.

    Localizer: the task's method and sizes (PoseNet's output grid is its position's
    normalisation). Navigator: the frame sizes it was trained on
    (those of the first training drive's frame store: the dataset feeds stored frames as they
    are), its crop size, and whether it outputs points or commands.
    """
    import json

    from ml.data.frames import FrameStore

    config = _run_config(run_dir)
    options = config["task_options"]
    spec: dict[str, Any]
    if config["task"] == "localizer":
        from ml.tasks.localizer import LocalizerTask

        loc = LocalizerTask.from_options(options)
        if loc.method not in (*SEG_METHODS, *POSENET_METHODS):
            raise ValueError(f"localizer method {loc.method!r} has no serving spec")
        spec = {
            "kind": "localizer",
            "method": loc.method,
            "rgb_size_px": list(loc.rgb_size_px),
            "out_size_px": list(loc.out_size_px),
            "dot_radius_px": float(loc.dot_radius_px),
            "margin_m": float(loc.margin_m),
            "out_maps": loc.out_maps,
        }
    elif config["task"] == "navigator":
        from ml.tasks.navigator import NavigatorTask

        nav = NavigatorTask.from_options(options)
        if first_train_frames is None:
            raise ValueError("a navigator's serving spec needs its first training drive's frames")
        store = FrameStore(first_train_frames)
        rgb, gray, _ = store[0]
        offsets: Any = store.config_json.get("past_offsets_s", PAST_OFFSETS_S)
        spec = {
            "kind": "navigator",
            "method": nav.method,
            "rgb_hw_px": [int(rgb.shape[0]), int(rgb.shape[1])],
            "gray_hw_px": [int(gray.shape[1]), int(gray.shape[2])],
            "crop_px": nav.crop_px,
            "road_width_m": 3.0,  # ml.data.navigate.NavigateConfig's default, as trained
            "past_offsets_s": [float(o) for o in offsets],
        }
    else:
        raise ValueError(f"task {config['task']!r} has no serving spec")
    (Path(run_dir) / SERVING).write_text(json.dumps(spec, indent=1))
    return spec


def read_serving_spec(run_dir: Path) -> dict[str, Any]:
    import json

    data: dict[str, Any] = json.loads((Path(run_dir) / SERVING).read_text())
    return data


def localizer_spec(data: dict[str, Any]) -> LocalizerSpec:
    return LocalizerSpec(
        rgb_size_px=(int(data["rgb_size_px"][0]), int(data["rgb_size_px"][1])),
        out_size_px=(int(data["out_size_px"][0]), int(data["out_size_px"][1])),
        dot_radius_px=float(data["dot_radius_px"]),
        margin_m=float(data["margin_m"]),
        out_maps=int(data["out_maps"]),
        method=str(data.get("method", "seg")),
        smoothing=data.get("smoothing"),
    )


def navigator_spec(data: dict[str, Any]) -> NavigatorSpec:
    return NavigatorSpec(
        rgb_hw_px=(int(data["rgb_hw_px"][0]), int(data["rgb_hw_px"][1])),
        gray_hw_px=(int(data["gray_hw_px"][0]), int(data["gray_hw_px"][1])),
        crop_px=int(data["crop_px"]),
        road_width_m=float(data["road_width_m"]),
        commands=str(data["method"]) in COMMAND_METHODS,
        past_offsets_s=tuple(float(o) for o in data.get("past_offsets_s", PAST_OFFSETS_S)),
    )


def load_module(run_dir: Path) -> Any:
    """The run's trained nn.Module in eval mode on the CPU, built from its config.json (no
    data read: the manifest it names may be another machine's)."""
    config = _run_config(run_dir)
    task: Any
    if config["task"] == "localizer":
        from ml.tasks.localizer import LocalizerTask

        task = LocalizerTask.from_options(config["task_options"])
    elif config["task"] == "navigator":
        from ml.tasks.navigator import NavigatorTask

        task = NavigatorTask.from_options(config["task_options"])
    else:
        raise ValueError(f"task {config['task']!r} is neither localizer nor navigator")
    module = task.make_model()
    module.load_state_dict(_state_dict(run_dir))
    return module.eval()


def example_inputs(spec: LocalizerSpec | NavigatorSpec, batch: int = 1) -> tuple[Any, ...]:
    """Random inputs of the net's shapes and dtypes (export, parity, benches)."""
    import torch

    gen = torch.Generator().manual_seed(0)
    if isinstance(spec, LocalizerSpec):
        w, h = spec.rgb_size_px
        return (torch.randn(batch, 3, h, w, generator=gen),)
    u8 = torch.uint8
    return (
        torch.randint(0, 256, (batch, 3, *spec.rgb_hw_px), generator=gen, dtype=u8),
        torch.randint(0, 256, (batch, GRAY_FRAMES, *spec.gray_hw_px), generator=gen, dtype=u8),
        torch.randint(0, 256, (batch, 2, spec.crop_px, spec.crop_px), generator=gen, dtype=u8),
    )


def rebase_run(run_dir: Path, manifest: Path, map_path: Path) -> None:
    """Point a downloaded run's config.json at this machine's manifest and map (the
    evaluation scores it on data prepared here)."""
    import json

    from ml.train import CONFIG

    config = _run_config(run_dir)
    options = dict(config["task_options"])
    options["manifest"] = str(manifest)
    options["map_path" if config["task"] == "localizer" else "map"] = str(map_path)
    config["task_options"] = options
    (Path(run_dir) / CONFIG).write_text(json.dumps(config, indent=2))
