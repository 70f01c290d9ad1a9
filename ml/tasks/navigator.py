"""The navigation nets as one ml.train task (issue 16 item 2; paper § Learning to Navigate).

    {"task": "navigator", "task_options": {"method": "ours", "manifest": ".../manifest.json"}}

Methods (`METHODS`), every one trained by the same loop on the same NavigateDataset examples:

- ours: the three-branch TrajectoryNet, loss = the paper's mean Euclidean distance over the
  7 points (ml.nets.navigator.mean_euclidean_loss);
- ours_nomap: the same without the map branch (the paper's ablation);
- ours_multimodal: K = `modes` trajectories with a confidence each, winner-takes-all (beyond
  the paper);
- pilotnet7, hecker7: 7 speeds + 7 steering angles. Their targets come from the true points
  through the one definition (ml.trajectory.traj_to_speed_steering), and their predictions go
  back to points through its inverse, so every method is scored on every metric.

`location` picks the crop centre of the examples: "true" (the labels) or "predicted" (a
localizer's estimates in the `predictions` folder, ml.data.navigate.read_estimates). The map is
`map.json` beside the manifest unless `map` names another.

`load_navigator(checkpoint_dir)` rebuilds a trained net from its checkpoint and config, and
`predict(model, batch)` runs it on a batch: the evaluation's and (later) serving's one way in.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
from torch import nn
from torch.utils.data import Dataset

from ml.data.navigate import LOCATIONS, Location, NavigateConfig, NavigateDataset
from ml.data.record import DriveRecord, read_manifest
from ml.evaluate.navigation import MIN_STEER_SPEED_MPS
from ml.nets.hecker import hecker7
from ml.nets.navigator import (
    OURS_NOMAP_SPEC,
    OURS_SPEC,
    TrajectoryNet,
    best_mode,
    mean_euclidean_loss,
    winner_takes_all_loss,
)
from ml.nets.pilotnet import SPEED_SCALE_MPS, STEER_SCALE_RAD, CommandNet, pilotnet7
from ml.roadmap.map import RoadMap
from ml.roadmap.mapjson import road_map_from_json
from ml.train import CHECKPOINT, CONFIG, Batch, OptionValue, TrainConfig
from ml.trajectory import speed_steering_to_traj, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]

METHODS: Final = ("ours", "pilotnet7", "hecker7", "ours_nomap", "ours_multimodal")
COMMAND_METHODS: Final = ("pilotnet7", "hecker7")
MAP_FILE: Final = "map.json"


def _fail(message: str) -> None:
    raise ValueError(message)


@dataclass(frozen=True)
class NavigatorTask:
    """task_options of a navigator run (all scalars: they live in the run's config.json)."""

    method: str = "ours"
    manifest: str = ""
    map: str = ""  # map document; "": map.json beside the manifest
    location: str = "true"
    predictions: str = ""  # estimates folder for location "predicted"
    modes: int = 3  # hypotheses of ours_multimodal (the others have one)
    conf_weight: float = 1.0  # weight of the multimodal confidence cross-entropy
    crop_px: int = 128
    frame_stride: int = 1

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            _fail(f"task_options.method: expected one of {METHODS}, got {self.method!r}")
        if not self.manifest:
            _fail("task_options.manifest: the path of a prepared manifest.json is required")
        if self.location not in LOCATIONS:
            _fail(f"task_options.location: expected one of {LOCATIONS}, got {self.location!r}")
        if self.location == "predicted" and not self.predictions:
            _fail("task_options.predictions: location 'predicted' needs an estimates folder")
        if not isinstance(self.modes, int) or self.modes < 1:
            _fail("task_options.modes: expected an integer >= 1")
        if self.method == "ours_multimodal" and self.modes < 2:
            _fail("task_options.modes: ours_multimodal needs >= 2 hypotheses")
        if not self.conf_weight >= 0:
            _fail("task_options.conf_weight: expected a number >= 0")
        if not isinstance(self.crop_px, int) or self.crop_px < 8:
            _fail("task_options.crop_px: expected an integer >= 8")
        if not isinstance(self.frame_stride, int) or self.frame_stride < 1:
            _fail("task_options.frame_stride: expected an integer >= 1")

    @classmethod
    def from_options(cls, options: Mapping[str, OptionValue]) -> NavigatorTask:
        unknown = set(options) - {f.name for f in fields(cls)}
        if unknown:
            _fail(f"unknown task_options for navigator: {sorted(unknown)}")
        return cls(**options)  # type: ignore[arg-type]  # values are checked in __post_init__

    @property
    def map_path(self) -> Path:
        return Path(self.map) if self.map else Path(self.manifest).parent / MAP_FILE

    def data_config(
        self, location: str | None = None, predictions: str | None = None
    ) -> NavigateConfig:
        loc: Location = "predicted" if (location or self.location) == "predicted" else "true"
        return NavigateConfig(
            crop_px=self.crop_px,
            location=loc,
            predictions=self.predictions if predictions is None else predictions,
            frame_stride=self.frame_stride,
        )

    def make_model(self) -> nn.Module:
        if self.method == "pilotnet7":
            return pilotnet7()
        if self.method == "hecker7":
            return hecker7()
        if self.method == "ours_nomap":
            return TrajectoryNet(OURS_NOMAP_SPEC)
        if self.method == "ours_multimodal":
            return TrajectoryNet(OURS_SPEC, modes=self.modes)
        return TrajectoryNet(OURS_SPEC)

    def dataset(
        self, split: str, config: NavigateConfig | None = None, stride: int | None = None
    ) -> NavigateDataset:
        """The examples of one split of the manifest's drives."""
        records = records_of(self, split)
        if not records:
            _fail(f"{self.manifest}: no {split} drives")
        config = config or self.data_config()
        if stride is not None:
            config = replace(config, frame_stride=stride)
        return NavigateDataset(records, load_map(self.map_path), config)

    def make_dataset(self) -> Dataset[Batch]:
        # Examples are numpy tuples (rgb, gray, maps, traj); the default collate makes tensors.
        return self.dataset("train")  # type: ignore[return-value]

    def loss(self, model: nn.Module, batch: Batch) -> torch.Tensor:
        rgb, gray, maps, true_m = batch
        if self.method in COMMAND_METHODS:
            speed, steer = model(rgb, gray, maps)
            return command_loss(speed, steer, true_m)
        traj, logits = model(rgb, gray, maps)
        if self.method == "ours_multimodal":
            return winner_takes_all_loss(traj, logits, true_m, self.conf_weight)
        return mean_euclidean_loss(traj[:, 0], true_m)


def load_map(path: Path) -> RoadMap:
    road_map, _ = road_map_from_json(json.loads(Path(path).read_text()))
    return road_map


def command_targets(true_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 7, 2) true points -> (speed_mps (B, 7), steering_rad (B, 7)) by ml/trajectory.py.

    The numpy definition itself, not a torch copy of it: targets need no gradient, and one
    definition cannot drift from another.
    """
    speed, steer = traj_to_speed_steering(true_m.detach().cpu().double().numpy())
    as_t = {"dtype": true_m.dtype, "device": true_m.device}
    return torch.as_tensor(speed, **as_t), torch.as_tensor(steer, **as_t)  # type: ignore[arg-type]


def command_loss(
    speed_mps: torch.Tensor, steer_rad: torch.Tensor, true_m: torch.Tensor
) -> torch.Tensor:
    """L1 on speed and steering in the head's units (10 m/s, 0.5 rad), each second alike.

    L1 because Table 2 scores mean absolute errors. Steering of a step slower than
    MIN_STEER_SPEED_MPS is left out, as in the metric: a standing car has no direction, and
    its atan2 of noise would teach the net noise.
    """
    t_speed, t_steer = command_targets(true_m)
    speed_term = (speed_mps - t_speed).abs().mean() / SPEED_SCALE_MPS
    moving = (t_speed >= MIN_STEER_SPEED_MPS).to(steer_rad.dtype)
    steer_err = (steer_rad - t_steer).abs() * moving
    steer_term = steer_err.sum() / moving.sum().clamp(min=1.0) / STEER_SCALE_RAD
    return speed_term + steer_term


# --------------------------------------------------------------------------- inference


@dataclass(frozen=True, eq=False)
class NavPrediction:
    """A batch's answer: traj_m (N, 7, 2) ego points of the chosen hypothesis; for a
    multi-modal net also hypotheses_m (N, K, 7, 2) and confidence (N, K) summing to 1."""

    traj_m: FloatArray
    hypotheses_m: FloatArray | None = None
    confidence: FloatArray | None = None


@torch.no_grad()
def predict(model: nn.Module, batch: Sequence[torch.Tensor]) -> NavPrediction:
    """Run a navigation net (eval mode) on (rgb, gray, maps[, ...]) uint8 tensors."""
    device = next(model.parameters()).device
    rgb, gray, maps = (t.to(device) for t in batch[:3])
    was_training = model.training
    model.eval()
    try:
        if isinstance(model, CommandNet):
            speed, steer = model(rgb, gray, maps)
            traj = speed_steering_to_traj(
                speed.double().cpu().numpy(), steer.double().cpu().numpy()
            )
            return NavPrediction(traj)
        traj_t, logits = model(rgb, gray, maps)
    finally:
        model.train(was_training)
    if traj_t.shape[1] == 1:
        return NavPrediction(traj_t[:, 0].double().cpu().numpy())
    return NavPrediction(
        best_mode(traj_t, logits).double().cpu().numpy(),
        traj_t.double().cpu().numpy(),
        torch.softmax(logits, dim=1).double().cpu().numpy(),
    )


@dataclass(frozen=True, eq=False)
class LoadedNavigator:
    model: nn.Module
    task: NavigatorTask
    config: TrainConfig
    step: int
    train_s: float


def load_navigator(checkpoint_dir: Path, device: str | torch.device = "cpu") -> LoadedNavigator:
    """The trained net of a navigator run folder (config.json + checkpoint.pt), in eval mode."""
    checkpoint_dir = Path(checkpoint_dir)
    config = TrainConfig.load(checkpoint_dir / CONFIG)
    if config.task != "navigator":
        _fail(f"{checkpoint_dir}: a {config.task!r} run, not a navigator")
    task = NavigatorTask.from_options(config.task_options)
    state = torch.load(checkpoint_dir / CHECKPOINT, map_location=device, weights_only=True)
    model = task.make_model()
    model.load_state_dict(state["model"])
    model.to(device).eval()
    return LoadedNavigator(
        model, task, config, int(state["step"]), float(state.get("train_s", 0.0))
    )


def records_of(task: NavigatorTask, split: str) -> list[DriveRecord]:
    """The manifest's drives of one split ("train" or "test")."""
    return [r for r in read_manifest(Path(task.manifest)) if r.split == split]
