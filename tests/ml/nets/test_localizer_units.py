"""The localization task's options, its losses, the retrieval baseline and the augmentations,
on hand-made inputs (no world needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ml.augment import Compose, JitterConfig, Occluder, PhotometricJitter
from ml.nets.blocks import StandardizeInput
from ml.nets.retrieval import RetrievalIndex
from ml.roadmap.raster import AreaRaster
from ml.tasks.localizer import LocalizerTask, grid_pose_norm, seg_loss


def test_task_options_are_checked_and_named() -> None:
    with pytest.raises(ValueError, match="method"):
        LocalizerTask(method="posenet99", manifest="m.json")
    with pytest.raises(ValueError, match=r"unknown task_options.*colour"):
        LocalizerTask.from_options({"method": "seg", "manifest": "m.json", "colour": 1})
    with pytest.raises(ValueError, match="out_size_px"):
        LocalizerTask(manifest="m.json", out_width_px=100)  # not a multiple of 16
    with pytest.raises(ValueError, match="manifest"):
        LocalizerTask(method="seg")
    assert LocalizerTask(method="ours2", manifest="m.json").out_maps == 2


def test_seg_loss_prefers_the_dot() -> None:
    target = torch.zeros(2, 1, 32, 32)
    target[:, :, 10:16, 10:16] = 1.0
    perfect = 20.0 * (2.0 * target - 1.0)
    empty = torch.full_like(target, -20.0)
    wrong = torch.roll(perfect, shifts=12, dims=3)
    assert seg_loss(perfect, target, 1.0) < 0.01
    # The dice term charges the empty map the whole of its weight: BCE alone barely would.
    assert seg_loss(empty, target, 1.0) > 0.9
    assert seg_loss(empty, target, 0.0) < seg_loss(wrong, target, 0.0)
    assert seg_loss(wrong, target, 1.0) > seg_loss(empty, target, 0.0)


def test_pose_norm_maps_the_grid_to_unit_square() -> None:
    grid = AreaRaster(np.zeros((64, 64), np.uint8), 100.0, 500.0, 0.5)
    norm = grid_pose_norm(grid)
    corners_px = np.array([[-0.5, -0.5], [63.5, 63.5]])
    corners = torch.from_numpy(grid.to_m(corners_px))
    np.testing.assert_allclose(norm.to_norm(corners).numpy(), [[-1, 1], [1, -1]], atol=1e-9)
    back = norm.to_m(norm.to_norm(corners))
    np.testing.assert_allclose(back.numpy(), corners.numpy())


def test_retrieval_answers_with_the_nearest_frame_pose() -> None:
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(50, 16)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    pose = np.stack([np.arange(50.0), -np.arange(50.0), np.linspace(-3, 3, 50)], axis=1)
    index = RetrievalIndex(desc, pose)
    query = desc[[7, 42, 3]] + 0.05 * rng.normal(size=(3, 16)).astype(np.float32)
    xy, heading = index.query(query / np.linalg.norm(query, axis=1, keepdims=True))
    np.testing.assert_array_equal(xy, pose[[7, 42, 3], :2])
    np.testing.assert_array_equal(heading, pose[[7, 42, 3], 2])
    with pytest.raises(ValueError, match="query"):
        index.query(np.zeros((1, 8), np.float32))


def test_standardize_input_removes_global_light() -> None:
    x = torch.rand(2, 3, 9, 16)
    darker = 0.3 * x + 0.1  # dusk: less light, less contrast
    norm = StandardizeInput()
    # Equal up to the eps that keeps a flat image finite (1e-3 against a std of ~0.09).
    torch.testing.assert_close(norm(darker), norm(x), atol=0.05, rtol=0)


def test_augmentations_are_deterministic_for_a_generator() -> None:
    rgb = np.random.default_rng(1).integers(0, 256, (36, 64, 3), dtype=np.uint8)
    uniform = np.full((36, 64), 1.0 / (36 * 64))
    aug = Compose(PhotometricJitter(JitterConfig(0.8)), Occluder(uniform))
    a = aug(rgb, np.random.default_rng([3, 1, 7]))
    b = aug(rgb, np.random.default_rng([3, 1, 7]))
    c = aug(rgb, np.random.default_rng([3, 2, 7]))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.uint8 and a.shape == rgb.shape
    # Strength 0 is the identity.
    same = PhotometricJitter(JitterConfig(0.0))(rgb, np.random.default_rng(0))
    np.testing.assert_array_equal(same, rgb)
    assert math.isclose(float(uniform.sum()), 1.0)
