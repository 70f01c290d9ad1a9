"""A small served world: a simulated town, prepared as the product's jobs would
(ml.sim.prepared), a localizer and a navigator trained on it by the real trainer for a few
dozen steps, each exported to ONNX beside its checkpoint and serving spec.

What the inference benchmark (bench/serve.py) and the inference route tests serve; the app
side (an area, its map version and the two runs as active models) is app/served.py. Small and
short, for 2 shared cores: the nets are not good, they are real (same code, same files as a
retrain through the API), which is what serving latency and parity need.
"""

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ml import export, infer
from ml.data.record import read_manifest
from ml.roadmap.mapjson import road_map_from_json
from ml.sim.prepared import prepare_world
from ml.sim.world import WorldConfig, simulate_world
from ml.train import TrainConfig, train

WORLD = WorldConfig(
    drives=3,
    minutes=1.0,
    seed=11,
    width_px=160,
    height_px=90,
    plan_simulations=30,
    test_share=0.34,
    town="grid",
)
# A segmentation localizer on a 64 x 64 output grid (a dot there is drawn after a few dozen
# steps), the paper's navigator for a handful.
LOCALIZER_OPTIONS: dict[str, Any] = {
    "method": "seg",
    "out_width_px": 64,
    "out_height_px": 64,
    "dot_radius_px": 8.0,
    "width": 8,
}
NAVIGATOR_OPTIONS: dict[str, Any] = {"method": "ours"}
LOCALIZER_STEPS = 120  # fewer leave the dots off the roads (no position to route from)
NAVIGATOR_STEPS = 3
# The nets the product trains by default (ml/tasks/localizer.py: a 128 x 128 output, width 16;
# ml/tasks/navigator.py's paper net, which the tiny world already serves): what serving costs
# a driver, beside the tiny nets' floor.
DEFAULT_LOCALIZER_OPTIONS: dict[str, Any] = {"method": "seg"}
DEFAULT_LOCALIZER_STEPS = 150
# A run's files a served model needs (app/registry.py names them the same).
RUN_FILES = ("checkpoint.pt", "config.json", "serving.json", "model.onnx")
KINDS = ("localizer", "navigator")


@dataclass(frozen=True)
class ServedConfig:
    world: WorldConfig = WORLD
    localizer_options: dict[str, Any] = field(default_factory=lambda: dict(LOCALIZER_OPTIONS))
    navigator_options: dict[str, Any] = field(default_factory=lambda: dict(NAVIGATOR_OPTIONS))
    localizer_steps: int = LOCALIZER_STEPS
    navigator_steps: int = NAVIGATOR_STEPS
    batch_size: int = 8

    def __post_init__(self) -> None:
        if self.localizer_steps < 1 or self.navigator_steps < 1 or self.batch_size < 1:
            raise ValueError(f"invalid ServedConfig {self}")


@dataclass(frozen=True)
class Served:
    prepared: Path  # ml.sim.prepared's folder: manifest.json, map.json, drives/
    runs: dict[str, Path]  # kind -> run folder (RUN_FILES)
    test_frames: Path  # the held-out drive's frames folder
    nodes: list[str]  # the map's node ids, sorted
    # A training drive's frames: a net trained for a few dozen steps finds the dot on a good
    # part of these, and on few held-out frames; routes need positions.
    seen_frames: Path

    @property
    def map_json(self) -> Path:
        return self.prepared / "map.json"


def export_run(run_dir: Path, first_train_frames: Path) -> Path:
    """serving.json and model.onnx (parity-checked against torch) for a finished run."""
    raw = infer.write_serving_spec(run_dir, first_train_frames)
    spec: infer.LocalizerSpec | infer.NavigatorSpec
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    if raw["kind"] == "localizer":
        spec = infer.localizer_spec(raw)
        inputs, outputs = export.LOCALIZER_INPUTS, export.LOCALIZER_OUTPUTS
    else:
        spec = infer.navigator_spec(raw)
        inputs, outputs = export.NAVIGATOR_INPUTS, export.NAVIGATOR_OUTPUTS
    module = infer.load_module(run_dir)
    out = run_dir / "model.onnx"
    export.export_checked(module, infer.example_inputs(spec), inputs, outputs, out)
    return out


def _served(root: Path) -> Served:
    records = read_manifest(root / "prepared" / "manifest.json")
    road_map, _ = road_map_from_json(json.loads((root / "prepared" / "map.json").read_text()))
    return Served(
        prepared=root / "prepared",
        runs={kind: root / kind for kind in KINDS},
        test_frames=next(r.frames_dir for r in records if r.split == "test"),
        nodes=sorted(road_map.nodes.ids()),
        seen_frames=next(r.frames_dir for r in records if r.split == "train"),
    )


def default_nets() -> ServedConfig:
    """The served world's town with the product's default localizer (see DEFAULT_...)."""
    return ServedConfig(
        localizer_options=dict(DEFAULT_LOCALIZER_OPTIONS),
        localizer_steps=DEFAULT_LOCALIZER_STEPS,
    )


def build_served(
    root: Path, config: ServedConfig | None = None, reuse: Served | None = None
) -> Served:
    """Simulate, prepare, train and export into root (minutes on 2 cores). reuse: a world
    built before whose simulated and prepared town (the same WorldConfig) is linked instead of
    simulated again, so only the nets are trained."""
    cfg = config or ServedConfig()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if reuse is not None:
        # Symlinks: the prepared manifest names its drives relative to itself.
        for name, target in (
            ("world", reuse.prepared.parent / "world"),
            ("prepared", reuse.prepared),
        ):
            link = root / name
            if not link.exists():
                link.symlink_to(target.resolve(), target_is_directory=True)
        manifest = root / "prepared" / "manifest.json"
    else:
        simulate_world(cfg.world, root / "world")
        manifest = prepare_world(root / "world", root / "prepared", say=lambda message: None)
    first = next(r.frames_dir for r in read_manifest(manifest) if r.split == "train")
    for kind, options, steps in (
        ("localizer", cfg.localizer_options, cfg.localizer_steps),
        ("navigator", cfg.navigator_options, cfg.navigator_steps),
    ):
        train_config = TrainConfig(
            task=kind,
            task_options={**options, "manifest": str(manifest)},
            steps=steps,
            batch_size=cfg.batch_size,
            log_every=0,
        )
        train(train_config, root / kind)
        export_run(root / kind, first)
    return _served(root)


def built_served(root: Path) -> Served | None:
    """A world build_served finished in root before (its last file written), or None."""
    if not (Path(root) / "navigator" / "model.onnx").is_file():
        return None
    return _served(Path(root))


def served_world(
    root: Path, config: ServedConfig | None = None, reuse: Served | None = None
) -> Served:
    """The world built in root before, else built there now (on reuse's town, if given)."""
    return built_served(root) or build_served(root, config, reuse)
