"""ml.trajectory: THE per-second speed and steering, and its inverse back to points.

Round trips trajectory -> (speed, steering) -> trajectory on straights, constant-radius
curves, a stop and random walks; plus hand-computed values so the definition itself (not just
self-consistency) is pinned.
"""

import math

import numpy as np
import pytest

from ml.trajectory import (
    TRAJ_STEP_S,
    TRAJ_STEPS,
    speed_steering_to_traj,
    traj_to_speed_steering,
)


def _arc_m(radius_m: float, speed_mps: float, steps: int = TRAJ_STEPS) -> np.ndarray:
    """Ego-frame points of a car on a circle of signed radius (left positive), 1 s apart."""
    s_m = speed_mps * TRAJ_STEP_S * np.arange(1, steps + 1)
    phi = s_m / radius_m
    return np.stack((radius_m * np.sin(phi), radius_m * (1.0 - np.cos(phi))), axis=-1)


def test_constants_are_the_papers_seven_seconds() -> None:
    assert TRAJ_STEPS == 7 and TRAJ_STEP_S == 1.0


def test_speed_steering_of_simple_trajectories() -> None:
    straight = np.stack((10.0 * np.arange(1, 8), np.zeros(7)), axis=1)
    speed, steering = traj_to_speed_steering(straight)
    assert np.allclose(speed, 10.0) and np.allclose(steering, 0.0)
    # First step 45 degrees to the left, then straight left.
    traj = np.array([[1.0, 1.0], [1.0, 3.0]])
    speed, steering = traj_to_speed_steering(traj)
    assert np.allclose(speed, [math.sqrt(2), 2.0])
    assert np.allclose(steering, [math.pi / 4, math.pi / 2])
    speed, _ = traj_to_speed_steering(straight, step_s=0.5)
    assert np.allclose(speed, 20.0)


@pytest.mark.parametrize("radius_m", [25.0, -25.0, 80.0, -300.0])
def test_curve_steering_grows_by_the_turned_angle(radius_m: float) -> None:
    speed_mps = 8.0
    speed, steering = traj_to_speed_steering(_arc_m(radius_m, speed_mps))
    dphi = speed_mps * TRAJ_STEP_S / radius_m
    # The chord of an arc step k points at the mean heading of that step, (k - 1/2) dphi,
    # measured in the ego frame at t; its length is 2 R sin(dphi / 2).
    k = np.arange(1, TRAJ_STEPS + 1)
    assert np.allclose(steering, (k - 0.5) * dphi, atol=1e-12)
    assert np.allclose(speed, 2 * abs(radius_m) * abs(math.sin(dphi / 2)), atol=1e-12)
    assert np.all(np.sign(steering) == np.sign(radius_m))


def test_round_trip_on_straights_curves_and_a_stop() -> None:
    straight = np.stack((12.0 * np.arange(1, 8), np.zeros(7)), axis=1)
    stop = np.zeros((TRAJ_STEPS, 2))
    # Slowing into a stop: the last steps have zero length, whose steering is defined as 0.
    braking = np.stack((np.minimum(np.arange(1, 8), 4) * 3.0, np.zeros(7)), axis=1)
    batch = np.stack(
        (straight, _arc_m(20.0, 6.0), _arc_m(-40.0, 10.0), _arc_m(15.0, 14.0), stop, braking)
    )
    speed, steering = traj_to_speed_steering(batch)
    assert speed.shape == steering.shape == (6, TRAJ_STEPS)
    assert np.allclose(speed_steering_to_traj(speed, steering), batch, atol=1e-9)
    assert np.all(steering[4] == 0.0) and np.all(steering[5, 4:] == 0.0)


def test_speed_steering_are_exact_inverses() -> None:
    rng = np.random.default_rng(0)
    traj = np.cumsum(rng.normal(0, 5, (50, 4, TRAJ_STEPS, 2)), axis=-2)
    speed, steering = traj_to_speed_steering(traj)
    assert speed.shape == (50, 4, TRAJ_STEPS)
    assert np.allclose(speed_steering_to_traj(speed, steering), traj, atol=1e-9)
    speed = rng.uniform(0.1, 30, (100, TRAJ_STEPS))
    steering = rng.uniform(-math.pi, math.pi, (100, TRAJ_STEPS))
    s2, st2 = traj_to_speed_steering(speed_steering_to_traj(speed, steering))
    assert np.allclose(s2, speed, atol=1e-9)
    assert np.allclose(np.angle(np.exp(1j * (st2 - steering))), 0.0, atol=1e-9)


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError):
        traj_to_speed_steering(np.zeros((TRAJ_STEPS, 3)))
    with pytest.raises(ValueError):
        speed_steering_to_traj(np.zeros((2, TRAJ_STEPS)), np.zeros((2, TRAJ_STEPS - 1)))
