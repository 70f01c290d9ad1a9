"""The navigation nets: the paper's loss on a worked example, winner-takes-all, equal backbone
budgets, output shapes, and direction accuracy on a hand-made intersection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ml.evaluate.navigation import (
    direction_accuracy,
    direction_hits,
    ego_to_local,
    intersection_case,
)
from ml.nets.budget import within
from ml.nets.navigator import (
    TrajectoryNet,
    backbone_budget,
    example_inputs,
    mean_euclidean_loss,
    winner_takes_all_loss,
)
from ml.nets.pilotnet import CommandNet
from ml.tasks.navigator import METHODS, NavigatorTask, command_targets, predict
from ml.trajectory import TRAJ_STEPS
from tests.ml.junction import AB, LEFT, RIGHT, TO_C, along, road_map

# Seven predicted points against a truth at the origin: distances 5, 0, 13, 10, 1, 1, 17.
WORKED_PRED = [[3.0, 4.0], [0.0, 0.0], [5.0, 12.0], [6.0, 8.0], [0.0, 1.0], [1.0, 0.0], [8.0, 15.0]]


def _task(method: str) -> NavigatorTask:
    return NavigatorTask(method=method, manifest="unused.json")


def test_loss_is_the_papers_mean_euclidean_distance() -> None:
    pred = torch.tensor([WORKED_PRED])
    true = torch.zeros(1, TRAJ_STEPS, 2)
    # L = sum_n sqrt((x_t - x_p)^2 + (y_t - y_p)^2) / N = (5 + 0 + 13 + 10 + 1 + 1 + 17) / 7.
    assert mean_euclidean_loss(pred, true).item() == pytest.approx(47.0 / 7.0)
    # A batch averages the per-example losses: the second example is exact.
    batch = torch.stack((pred[0], true[0]))
    assert mean_euclidean_loss(batch, torch.zeros(2, TRAJ_STEPS, 2)).item() == pytest.approx(
        47.0 / 14.0
    )


def test_winner_takes_all_scores_the_closest_hypothesis_plus_its_confidence() -> None:
    true = torch.zeros(1, TRAJ_STEPS, 2)
    hyps = torch.stack((torch.tensor(WORKED_PRED), torch.zeros(TRAJ_STEPS, 2)))[None]
    logits = torch.zeros(1, 2)
    # The exact hypothesis wins (distance 0); equal logits cost ln 2 of cross-entropy.
    loss = winner_takes_all_loss(hyps, logits, true)
    assert loss.item() == pytest.approx(math.log(2.0))
    # Confident in the winner: the confidence term vanishes.
    sure = winner_takes_all_loss(hyps, torch.tensor([[-30.0, 30.0]]), true)
    assert sure.item() == pytest.approx(0.0, abs=1e-6)
    # K = 1 is exactly the paper's loss.
    one = winner_takes_all_loss(hyps[:, :1], logits[:, :1], true)
    assert one.item() == pytest.approx(47.0 / 7.0)


def test_backbones_of_every_method_share_one_budget() -> None:
    budgets = {m: backbone_budget(_task(m).make_model()) for m in METHODS}
    assert within(budgets, "ours", 0.2), budgets
    assert budgets["ours_multimodal"] == budgets["ours"]  # only the head differs


@pytest.mark.parametrize("method", METHODS)
def test_every_method_predicts_seven_ego_points(method: str) -> None:
    model = _task(method).make_model()
    out = predict(model, example_inputs(batch=2))
    assert out.traj_m.shape == (2, TRAJ_STEPS, 2)
    assert np.isfinite(out.traj_m).all()
    if method == "ours_multimodal":
        assert out.hypotheses_m is not None and out.confidence is not None
        assert out.hypotheses_m.shape == (2, 3, TRAJ_STEPS, 2)
        np.testing.assert_allclose(out.confidence.sum(axis=1), 1.0, rtol=1e-6)
    else:
        assert out.hypotheses_m is None
    assert model.training  # predict restores the mode it found


def test_command_targets_follow_the_one_definition() -> None:
    # 10 m/s straight ahead, then a step to the left at 45 degrees.
    true = torch.tensor([[[10.0 * (k + 1), 0.0] for k in range(TRAJ_STEPS)]])
    true[0, -1] = true[0, -2] + torch.tensor([3.0, 3.0])
    speed, steer = command_targets(true)
    np.testing.assert_allclose(speed[0, :-1].numpy(), 10.0, rtol=1e-6)
    assert speed[0, -1].item() == pytest.approx(math.hypot(3.0, 3.0))
    assert steer[0, -1].item() == pytest.approx(math.pi / 4)


def test_command_nets_are_scored_through_the_inverse() -> None:
    model = _task("hecker7").make_model()
    assert isinstance(model, CommandNet)
    # Zero weights, head bias: speed 1 (x 10 m/s) and steering 0 every second -> 10 m a step.
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.head.bias[:TRAJ_STEPS] = 1.0
    out = predict(model, example_inputs())
    np.testing.assert_allclose(out.traj_m[0, :, 0], 10.0 * np.arange(1, TRAJ_STEPS + 1))
    np.testing.assert_allclose(out.traj_m[0, :, 1], 0.0, atol=1e-9)


def test_multimodal_net_outputs_k_trajectories_and_logits() -> None:
    net = TrajectoryNet(modes=4)
    traj, logits = net(*example_inputs(batch=3))
    assert traj.shape == (3, 4, TRAJ_STEPS, 2) and logits.shape == (3, 4)


def test_task_options_are_checked() -> None:
    with pytest.raises(ValueError, match="method"):
        NavigatorTask(method="alvinn", manifest="m.json")
    with pytest.raises(ValueError, match="predictions"):
        NavigatorTask(manifest="m.json", location="predicted")
    with pytest.raises(ValueError, match="modes"):
        NavigatorTask(method="ours_multimodal", manifest="m.json", modes=1)
    with pytest.raises(ValueError, match="unknown"):
        NavigatorTask.from_options({"manifest": "m.json", "lr": 0.1})


# --------------------------------------------------------------------------- direction accuracy


def _ego(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = xy - pose[:2]
    return np.stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]), axis=1)


def test_direction_accuracy_on_a_hand_made_intersection() -> None:
    rm = road_map()
    # 70 m along A > B (x = -30, 20 m before the junction's disc), heading east, turning left
    # at 6 m/s: points 1-3 s are still on A > B (every route shares them: not scored), 4-7 s
    # are on the left turn and B > C.
    xy, heading, _ = along(rm, TO_C, 70.0 + 6.0 * np.arange(TRAJ_STEPS + 1))
    pose = np.array([xy[0, 0], xy[0, 1], heading[0]])
    true_ego = _ego(xy[1:], pose)
    case = intersection_case(rm, TO_C, 0, 70.0)
    assert case is not None
    assert case.turns == (LEFT, RIGHT) and case.correct == 0
    assert intersection_case(rm, TO_C, 0, 20.0) is None  # 70 m from the node: not at it
    # The map is symmetric about A > B: the mirrored trajectory takes the right turn exactly.
    mirror_ego = true_ego * np.array([1.0, -1.0])
    poses = pose[None]
    results = {}
    for name, ego in (("true", true_ego), ("mirror", mirror_ego)):
        local = ego_to_local(ego[None], poses)[0]
        true_local = ego_to_local(true_ego[None], poses)[0]
        hit, scored = direction_hits(case, local, true_local)
        results[name] = direction_accuracy(hit[None], scored[None])
        np.testing.assert_array_equal(scored, [False, False, False, True, True, True, True])
    np.testing.assert_array_equal(results["true"][3:], 1.0)
    np.testing.assert_array_equal(results["mirror"][3:], 0.0)
    assert np.isnan(results["true"][:3]).all()
    # The in-road of the case is A > B whichever way the car goes on.
    assert all(t.in_road == AB for t in case.turns)
