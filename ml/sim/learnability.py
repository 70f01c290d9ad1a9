"""Is localizing from the image learnable in this world? A k-nearest-neighbour check.

Each test frame (from the MP4, as a phone would give it) is matched to its nearest training
frame by a tiny, lighting-normalised thumbnail; it is a hit when that frame was taken within
`radius_m` of the test frame's true position. Chance is the hit rate of a random training
frame. Frames with a truck or bus right ahead (the paper's failure mode) are scored apart.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ml.sim.town import Town

FloatArray = npt.NDArray[np.float64]
THUMB_PX = (32, 18)


@dataclass(frozen=True)
class DriveFrames:
    features: FloatArray  # (N, D) unit-norm, zero-mean thumbnails
    xy_m: FloatArray  # (N, 2) true positions, net frame
    truck_ahead: npt.NDArray[np.bool_]  # (N,)


def thumbnail_features(frames: list[npt.NDArray[np.uint8]]) -> FloatArray:
    """(N, D): grey thumbnails, each made zero-mean and unit-norm (time of day cancels)."""
    import cv2

    thumbs = [
        cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), THUMB_PX, interpolation=cv2.INTER_AREA)
        for f in frames
    ]
    x = np.stack(thumbs).reshape(len(thumbs), -1).astype(np.float64)
    x -= x.mean(axis=1, keepdims=True)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)
    return x


def load_drive_frames(world_dir: Path, name: str, every_n: int) -> DriveFrames:
    import av

    with av.open(str(world_dir / "uploads" / name / "video.mp4")) as container:
        frames: list[npt.NDArray[np.uint8]] = [
            np.asarray(f.to_ndarray(format="rgb24"), dtype=np.uint8)
            for i, f in enumerate(container.decode(video=0))
            if i % every_n == 0
        ]
    with (world_dir / "truth" / name / "poses.csv").open() as f:
        rows = list(csv.DictReader(f))[::every_n][: len(frames)]
    xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    truck = np.array([r["truck_ahead"] == "1" for r in rows])
    return DriveFrames(thumbnail_features(frames[: len(rows)]), xy, truck)


def knn_report(world_dir: Path, every_n: int = 15, radius_m: float = 25.0) -> dict[str, float]:
    """Hit rates of 1-NN localization for the test split of a simulated world."""
    split = json.loads((world_dir / "split.json").read_text())
    train = [load_drive_frames(world_dir, n, every_n) for n in split["train"]]
    test = [load_drive_frames(world_dir, n, every_n) for n in split["test"]]
    feats = np.concatenate([d.features for d in train])
    xy = np.concatenate([d.xy_m for d in train])
    q_feats = np.concatenate([d.features for d in test])
    q_xy = np.concatenate([d.xy_m for d in test])
    q_truck = np.concatenate([d.truck_ahead for d in test])
    nearest = np.argmax(q_feats @ feats.T, axis=1)
    hit = np.hypot(*(xy[nearest] - q_xy).T) <= radius_m
    dist = np.hypot(xy[None, :, 0] - q_xy[:, None, 0], xy[None, :, 1] - q_xy[:, None, 1])
    chance = np.mean(dist <= radius_m, axis=1)
    covered = chance > 0
    return {
        "test_frames": float(len(q_xy)),
        "train_frames": float(len(xy)),
        "covered_share": float(np.mean(covered)),
        "knn_hit_rate": float(np.mean(hit)),
        "chance_hit_rate": float(np.mean(chance)),
        "knn_hit_rate_covered": float(np.mean(hit[covered])) if covered.any() else 0.0,
        "knn_hit_rate_truck_ahead": float(np.mean(hit[q_truck & covered]))
        if (q_truck & covered).any()
        else float("nan"),
        "knn_hit_rate_clear_view": float(np.mean(hit[~q_truck & covered]))
        if (~q_truck & covered).any()
        else float("nan"),
        "truck_ahead_frames": float(np.sum(q_truck & covered)),
    }


def _test_poses(world_dir: Path, name: str, every_n: int) -> tuple[FloatArray, dict[str, object]]:
    with (world_dir / "truth" / name / "poses.csv").open() as f:
        rows = list(csv.DictReader(f))[::every_n]
    cols = ("x_m", "y_m", "heading_rad", "pitch_rad")
    poses = np.array([[float(r[c]) for c in cols] for r in rows])
    truth = json.loads((world_dir / "truth" / name / "truth.json").read_text())
    return poses, truth["config"]


def occlusion_ablation(
    world_dir: Path,
    town: Town,
    every_n: int = 15,
    radius_m: float = 25.0,
    truck_ahead_m: float = 9.0,
) -> dict[str, float]:
    """The paper's failure mode, isolated: the same test poses rendered twice, once clear and
    once with a truck `truck_ahead_m` ahead in the lane, matched against the training frames.
    """
    from ml.sim.render import CameraConfig, Renderer, light_for
    from ml.sim.traffic import KIND_INDEX, VEHICLE_KINDS, VehiclesNow

    split = json.loads((world_dir / "split.json").read_text())
    train = [load_drive_frames(world_dir, n, every_n) for n in split["train"]]
    feats = np.concatenate([d.features for d in train])
    xy = np.concatenate([d.xy_m for d in train])
    hits: dict[str, list[bool]] = {"clear": [], "truck": []}
    truck = VEHICLE_KINDS[KIND_INDEX["truck"]]
    for name in split["test"]:
        poses, config = _test_poses(world_dir, name, every_n)
        cam_conf: dict[str, object] = dict(config["camera"])  # type: ignore[call-overload]
        renderer = Renderer(town, CameraConfig(**cam_conf))  # type: ignore[arg-type]
        renderer.set_light(
            light_for(
                float(config["hour"]),  # type: ignore[arg-type]
                float(config["overcast"]),  # type: ignore[arg-type]
                float(config["fog_density_per_m"]),  # type: ignore[arg-type]
            )
        )
        for case in ("clear", "truck"):
            frames = []
            for x, y, h, pitch in poses:
                ahead = truck_ahead_m + truck.length_m / 2
                vehicles = VehiclesNow(
                    np.array([1], dtype=np.int64),
                    np.array([KIND_INDEX["truck"]], dtype=np.int64),
                    np.array([x + ahead * np.cos(h)]),
                    np.array([y + ahead * np.sin(h)]),
                    np.array([h]),
                )
                frames.append(
                    renderer.render(x, y, h, vehicles if case == "truck" else None, pitch)
                )
            nearest = np.argmax(thumbnail_features(frames) @ feats.T, axis=1)
            hits[case].extend(np.hypot(*(xy[nearest] - poses[:, :2]).T) <= radius_m)
        renderer.release()
    return {f"knn_hit_rate_{k}": float(np.mean(v)) for k, v in hits.items()} | {
        "ablation_frames": float(len(hits["clear"]))
    }
