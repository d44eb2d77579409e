"""Delay compensation: the state predicted for a command's instant from the commands sent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.controller.controller import Controller
from nsblab.controller.mission import Mission
from nsblab.controller.prediction import CommandHistory, Predictor, next_waypoint
from nsblab.sim_backend.world import World

LAB = load_config("paper")
IDS = [r.id for r in LAB.robots]


def _advance_to(world: World, t: float) -> None:
    if t - world.t > 1e-12:
        world.advance_to(t)


@pytest.mark.parametrize("delay_s", [0.07, 0.10, 0.14, 0.35])
def test_prediction_is_exact_on_the_world(delay_s):
    """A noiseless offline loop: the controller steps on the predicted state, its commands take
    effect delay_s after each sample; the world reaches each instant where it was predicted."""
    period = LAB.period_s
    world, controller, predictor = World(LAB), Controller(LAB), Predictor(LAB)
    due: list[tuple[float, np.ndarray, np.ndarray]] = []  # (apply_at, wheels, predicted poses)
    checked = 0
    for k in range(60):
        t = k * period
        predicted = predictor.poses_at(world.poses, IDS, t, t + delay_s)
        out = controller.step(predicted, world.target.position)
        for robot_id, (left, right) in zip(IDS, out.wheel_speeds, strict=True):
            predictor.history.record(robot_id, t + delay_s, float(left), float(right))
        due.append((t + delay_s, out.wheel_speeds, predicted))
        while due and due[0][0] <= t + period + 1e-12:
            apply_at, wheels, expected = due.pop(0)
            _advance_to(world, apply_at)
            np.testing.assert_allclose(world.poses, expected, rtol=0, atol=1e-9)
            checked += 1
            for i, (left, right) in enumerate(wheels):
                world.set_wheel_speeds(i, float(left), float(right))
        _advance_to(world, t + period)
    assert checked >= 50
    assert np.abs(world.poses[:, :2] - World(LAB).poses[:, :2]).max() > 0.05  # they did move


def test_no_history_assumes_rest():
    poses = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, -1.0]])
    out = Predictor(LAB).poses_at(poses, IDS[:2], 100.0, 100.14)
    np.testing.assert_allclose(out, poses, rtol=0, atol=1e-15)  # θ re-wrapped: one ulp


def test_command_ends_after_timeout():
    predictor = Predictor(LAB)
    predictor.history.record(IDS[0], 10.0, 0.1, 0.1)
    # Timeout 3 × 70 ms: straight on at 0.1 m/s over [10.0, 10.21), then stopped by the driver.
    assert predictor.timeout_s == pytest.approx(0.21)
    start = np.array([[0.5, 0.5, 0.0]])
    out = predictor.poses_at(start, IDS[:1], 9.9, 10.5)
    np.testing.assert_allclose(out, [[0.5 + 0.1 * 0.21, 0.5, 0.0]], atol=1e-12)
    assert predictor.history.in_force(IDS[0], 10.2, 0.21) == (0.1, 0.1)
    assert predictor.history.in_force(IDS[0], 10.21, 0.21) == (0.0, 0.0)


def test_a_replan_supersedes_later_commands():
    history = CommandHistory(IDS)
    history.record(IDS[0], 1.0, 0.1, 0.1)
    history.record(IDS[0], 1.07, 0.2, 0.2)
    history.record(IDS[0], 1.05, 0.0, 0.0)  # an at-once stop before the queued 1.07
    assert [(s.apply_at, s.left) for s in history.sent(IDS[0])] == [(1.0, 0.1), (1.05, 0.0)]


def test_keep_s_bounds_the_history():
    history = CommandHistory(IDS, keep_s=1.0)
    for k in range(100):
        history.record(IDS[0], k * 0.07, 0.1, 0.1)
    sent = history.sent(IDS[0])
    newest = 99 * 0.07
    assert len(sent) <= math.ceil(1.0 / 0.07) + 2
    assert sent[0].apply_at <= newest - 1.0  # the one in force at the horizon's start is kept


def test_target_prediction_follows_its_velocity_and_stops_at_the_waypoint():
    target, velocity = np.array([0.8, 1.1]), np.array([0.0, -0.02])
    ahead = Predictor.target_at(target, velocity, 5.0, 5.14)
    np.testing.assert_allclose(ahead, [0.8, 1.1 - 0.0028])
    near = Predictor.target_at(target, velocity, 5.0, 5.14, waypoint=np.array([0.8, 1.099]))
    np.testing.assert_allclose(near, [0.8, 1.099])


def test_next_waypoint_is_none_once_arrived():
    mission = Mission(LAB)
    np.testing.assert_array_equal(next_waypoint(mission), [0.76, 0.70])
    mission.waypoints = []
    assert next_waypoint(mission) is None


def test_task_errors_are_the_steps_errors():
    controller = Controller(LAB)
    world = World(LAB)
    out = controller.step(world.poses, world.target.position, np.array([0.01, 0.0]))
    errors = controller.task_errors(world.poses, world.target.position, np.array([0.01, 0.0]))
    assert errors == out.errors
