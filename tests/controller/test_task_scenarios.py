"""Short offline scenarios for the new built-in tasks: the controller drives the simulated world
(exact arcs, wheel speeds quantised as the firmware does) for at most 20 simulated seconds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsblab.config import Lab
from nsblab.controller.controller import Controller
from nsblab.khepera.kinematics import control_points
from nsblab.sim_backend.world import World, random_start_poses

from .conftest import team_lab


def run(lab: Lab, poses: np.ndarray, seconds: float) -> tuple[World, list, list[np.ndarray]]:
    """Drive the world with the lab's controller; returns the world, the outputs and the
    control points of every step."""
    world = World(lab, poses)
    controller = Controller(lab)
    outputs, points = [], []
    delta_p = np.array([r.delta_p_m for r in lab.robots])
    for k in range(math.ceil(seconds / lab.period_s)):
        out = controller.step(world.poses.copy(), world.target.position.copy())
        for i, (left, right) in enumerate(out.wheel_speeds):
            world.set_wheel_speeds(i, float(left), float(right))
        world.advance_to((k + 1) * lab.period_s)
        outputs.append(out)
        points.append(control_points(world.poses, delta_p))
    return world, outputs, points


def lab_with(size: int, tasks: list[dict]) -> Lab:
    return team_lab(size, controller={"tasks": tasks})


def test_go_to_point_moves_only_its_robots() -> None:
    goals = [{"x": 1.2, "y": 1.2}, {"x": 0.4, "y": 0.3}]
    lab = lab_with(6, [{"type": "go_to_point", "robots": [2, 5], "goal": goals, "gain": 2.0}])
    start = random_start_poses(lab, 1)
    world, _, points = run(lab, start, 15.0)
    reached = np.hypot(*(points[-1][[1, 4]] - [[1.2, 1.2], [0.4, 0.3]]).T)
    assert reached.max() < 0.01
    np.testing.assert_array_equal(world.poses[[0, 2, 3, 5]], start[[0, 2, 3, 5]])


def test_boundary_keeps_robots_driven_at_a_wall_inside() -> None:
    margin = 0.1
    lab = lab_with(
        6,
        [
            {"type": "obstacle_avoidance", "safety_distance_m": 0.1},
            {"type": "go_to_point", "goal": {"x": 1.9, "y": 0.75}},
            {"type": "boundary", "margin_m": margin},  # listed last, runs first
        ],
    )
    _, outputs, points = run(lab, random_start_poses(lab, 2), 20.0)
    assert outputs[0].task_names[0] == "boundary"
    edge = np.array(
        [np.minimum.reduce([p[:, 0], 1.6 - p[:, 0], p[:, 1], 1.5 - p[:, 1]]) for p in points]
    )
    # a row switches on once violated, so a robot may overshoot by one period at v_max
    overshoot = lab.robots[0].v_max_m_s * lab.period_s
    assert edge.min() >= margin - overshoot
    assert points[-1][:, 0].max() > 1.6 - margin - 0.02  # they did reach the wall


SQUARE = [{"x": 0, "y": 0}, {"x": 0.25, "y": 0}, {"x": 0.25, "y": 0.25}, {"x": 0, "y": 0.25}]


@pytest.mark.parametrize("leader", [None, 1])
def test_formation_square_from_random_starts(leader: int | None) -> None:
    tasks = [
        {"type": "obstacle_avoidance", "safety_distance_m": 0.08},
        {"type": "formation", "robots": [1, 2, 3, 4], "offsets": SQUARE, "leader": leader},
    ]
    if leader is not None:
        tasks.append({"type": "go_to_point", "robots": [leader], "goal": {"x": 0.6, "y": 0.5}})
    lab = lab_with(4, tasks)
    _, outputs, points = run(lab, random_start_poses(lab, 3), 15.0)
    assert outputs[-1].errors["formation"] < 0.01
    relative = points[-1] - points[-1][0]
    np.testing.assert_allclose(relative, [[o["x"], o["y"]] for o in SQUARE], atol=0.01)
    if leader is not None:
        assert np.hypot(*(points[-1][0] - [0.6, 0.5])) < 0.01


def test_rendezvous_meets_without_collisions() -> None:
    d = 0.1
    lab = lab_with(
        6,
        [
            {"type": "obstacle_avoidance", "safety_distance_m": d, "gain": 5.0},
            {"type": "rendezvous", "gain": 0.3},
        ],
    )
    world = World(lab, random_start_poses(lab, 4))
    controller = Controller(lab)
    delta_p = np.array([r.delta_p_m for r in lab.robots])
    gaps = []
    for k in range(math.ceil(20.0 / lab.period_s)):
        p, c = control_points(world.poses, delta_p), world.poses[:, :2]
        gaps.append(min(np.hypot(*(p[i] - c[j])) for i in range(6) for j in range(6) if i != j))
        out = controller.step(world.poses.copy(), world.target.position.copy())
        for i, (left, right) in enumerate(out.wheel_speeds):
            world.set_wheel_speeds(i, float(left), float(right))
        world.advance_to((k + 1) * lab.period_s)
    final = control_points(world.poses, delta_p)
    assert np.hypot(*(final - final.mean(axis=0)).T).max() < 0.2
    # The obstacle task holds each robot off its nearest neighbour only (one row per robot),
    # so a crowd closing on one point can dip below d by a little: not a collision.
    assert min(gaps) >= d - 0.02


def test_flocking_aligns_and_stays_together() -> None:
    radius = 0.25
    lab = lab_with(
        5,
        [
            {"type": "boundary", "margin_m": 0.1},
            {"type": "obstacle_avoidance", "safety_distance_m": 0.1},
            {"type": "flocking", "speed_m_s": 0.03, "cohesion_radius_m": radius},
        ],
    )
    start = random_start_poses(lab, 5)
    start[:, :2] = 0.8 + 0.6 * (start[:, :2] - start[:, :2].mean(axis=0))  # near the middle
    world, _, points = run(lab, start, 15.0)
    theta = world.poses[:, 2]
    circular_spread = math.sqrt(-2 * math.log(np.hypot(np.cos(theta).mean(), np.sin(theta).mean())))
    assert circular_spread < 0.3
    final = points[-1]
    assert np.hypot(*(final - final.mean(axis=0)).T).max() <= radius + 0.05
