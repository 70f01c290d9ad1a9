"""On the tiny world, a short training gives a localizer that beats "always the mean training
position" by a clear factor on the held-out drive (issue 15), and the evaluation writes every
row, subset and plot it promises. Scored against the world's true pose."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from ml.data.record import read_manifest
from ml.evaluate.localize_run import ERRORS, REPORT, evaluate_localizer
from ml.tasks.localizer import LocalizerTask, load_localizer, predict
from ml.train import TrainConfig, train
from tests.ml.nets.localizer_setup import TINY_SIZES

STEPS = 300
# Asserted with room below what was measured (within 25 m: 3.0x and 3.3x; median: 1.9x, 2.1x).
WITHIN_FACTOR = 2.0
MEDIAN_FACTOR = 1.5


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    # Two OpenMP threads on a shared 2-core machine spin against the other jobs (bench/localize).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def ours2_run(tiny_world: Path, tmp_path_factory: pytest.TempPathFactory, one_thread: None) -> Path:
    out = tmp_path_factory.mktemp("ours2")
    config = TrainConfig(
        task="localizer",
        task_options={
            "method": "ours2",
            "manifest": str(tiny_world / "manifest.json"),
            **TINY_SIZES,
            "saliency_steps": 20,
            "saliency_images": 32,
        },
        steps=STEPS,
        batch_size=16,
        lr=1e-3,
        log_every=0,
        device="cpu",
    )
    train(config, out)
    return out


@pytest.fixture(scope="module")
def report(ours2_run: Path, tiny_world: Path) -> dict[str, object]:
    return evaluate_localizer(
        ours2_run, tiny_world / "manifest.json", ours2_run / "eval", tiny_world / "truth"
    )


def _mean_position_errors_m(tiny_world: Path) -> np.ndarray:
    """ "Always the mean training position", scored on the test frames the report scores."""
    task = LocalizerTask(manifest=str(tiny_world / "manifest.json"), **TINY_SIZES)  # type: ignore[arg-type]
    mean = task.dataset("train").pose[:, :2].mean(axis=0)
    test = task.dataset("test")
    errors = []
    for k, drive in enumerate(test.drive_ids):
        with np.load(tiny_world / "truth" / f"{drive}.npz") as npz:
            frames = test.frame_of[test.drive_of == k]
            xy = np.stack((npz["true_x_m"][frames], npz["true_y_m"][frames]), axis=1)
        errors.append(np.hypot(*(xy - mean).T))
    return np.concatenate(errors)


@pytest.mark.parametrize("method", ["ours3", "ours4"])
def test_short_training_beats_the_mean_position(
    report: dict[str, object], tiny_world: Path, method: str
) -> None:
    """At 100 % response, on the held-out drive (at another hour than the training drives):
    twice the baseline's share of frames within 25 m at least, and a median error 1.5 times
    lower. The *mean* error is lower too, but not yet by a clear factor after 300 steps: the
    frames the net misplaces at dusk are misplaced by hundreds of metres (measured: ours3
    104 m, ours4 101 m against the baseline's 139 m; medians 69 m and 60 m against 128 m)."""
    rows = report["rows"]
    assert isinstance(rows, dict)
    baseline = _mean_position_errors_m(tiny_world)
    row = rows[method]["pooled"]
    assert row["n_frames"] == baseline.size
    assert row["response"] == 1.0
    baseline_within = float(np.mean(baseline <= 25.0))
    assert row["pos_within_25m"] > WITHIN_FACTOR * baseline_within, (row, baseline_within)
    assert row["pos_median_m"] * MEDIAN_FACTOR < float(np.median(baseline)), row
    assert row["pos_mean_m"] < float(baseline.mean()), row


def test_evaluation_writes_rows_subsets_and_plots(
    report: dict[str, object], ours2_run: Path, tiny_world: Path
) -> None:
    rows = report["rows"]
    assert isinstance(rows, dict)
    assert set(rows) == {"ours2", "ours3", "ours4"}
    assert report["truth"] == "world"
    tests = [r.drive_id for r in read_manifest(tiny_world / "manifest.json") if r.split == "test"]
    for name, row in rows.items():
        assert set(row["drives"]) == set(tests), name
        assert "occluded" in row["subsets"], name  # the truth files flag trucks ahead
        assert row["infer_ms"] > 0
    assert rows["ours4"]["pooled"]["response"] == 1.0
    assert rows["ours4"]["pooled"]["orient_response"] == 1.0
    saved = json.loads((ours2_run / "eval" / REPORT).read_text())
    assert saved["rows"].keys() == rows.keys()
    with np.load(ours2_run / "eval" / ERRORS) as npz:
        assert npz["ours3.pos_m"].shape == (report["n_frames"],)
    for png in ["cdf.png", *(f"topdown_{d}.png" for d in tests)]:
        assert (ours2_run / "eval" / png).stat().st_size > 1000


def test_load_and_predict_on_frames_of_another_size(ours2_run: Path) -> None:
    model, task, grid = load_localizer(ours2_run)
    assert task.method == "ours2"
    frames = np.random.default_rng(0).integers(0, 256, (3, 90, 160, 3), dtype=np.uint8)
    probs = predict(model, frames)  # resized to the net's 64 x 36 input
    assert probs.shape == (3, 2, grid.height_px, grid.width_px)
    assert probs.min() >= 0.0 and probs.max() <= 1.0
