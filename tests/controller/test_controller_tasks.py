"""Each task's Jacobian against central finite differences of its error, and its telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsblab.controller.tasks import (
    CentroidTask,
    CircumferenceTask,
    Formation,
    ObstacleAvoidanceTask,
    PolygonTask,
)
from nsblab.controller.tasks.polygon import angular_order

TARGET = np.array([0.8, 0.75])


def formation(points: np.ndarray, centres: np.ndarray | None = None, obstacles=None) -> Formation:
    return Formation(
        points=points,
        centres=points - 0.02 if centres is None else centres,
        target=TARGET,
        target_velocity=np.array([0.01, -0.02]),
        obstacles=np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, float),
    )


def numeric_jacobian(task, f: Formation, h: float = 1e-7) -> np.ndarray:
    """∂σ/∂p = −∂(σ_d − σ)/∂p by central differences, the obstacles held fixed."""
    flat = f.points.ravel()
    columns = []
    for j in range(flat.size):
        step = np.zeros_like(flat)
        step[j] = h
        plus = task.error(formation((flat + step).reshape(-1, 2), f.centres, f.obstacles))
        minus = task.error(formation((flat - step).reshape(-1, 2), f.centres, f.obstacles))
        columns.append(-(plus - minus) / (2 * h))
    return np.column_stack(columns)


TASKS = {
    "obstacle": lambda: ObstacleAvoidanceTask(1.0, 0.2, 1e-3, activation="distance"),
    "circumference": lambda: CircumferenceTask(0.5, 0.3, 1e-3),
    "centroid": lambda: CentroidTask(2.0, 1e-3),
    "polygon": lambda: PolygonTask(3.0, 0.3, 1e-3),
}


@pytest.mark.parametrize("name", sorted(TASKS))
@pytest.mark.parametrize("size", [2, 3, 6, 11])
def test_jacobian_matches_finite_differences(name: str, size: int) -> None:
    rng = np.random.default_rng(size)
    task = TASKS[name]()
    points = TARGET + rng.uniform(-0.35, 0.35, (size, 2))
    f = formation(points, obstacles=[[0.6, 0.6, 0.05]])
    analytic = task.jacobian(f)
    assert analytic.shape == (task.error(f).shape[0], 2 * size)
    if name != "obstacle":
        assert analytic.shape[0] > 0
    np.testing.assert_allclose(analytic, numeric_jacobian(task, f), atol=1e-6)


def test_obstacle_rows_only_for_robots_inside_the_safety_distance() -> None:
    points = np.array([[0.8, 0.85], [1.3, 0.75], [1.35, 0.75], [0.2, 0.2]])
    centres = points.copy()
    step = TASKS["obstacle"]().linearize(formation(points, centres))
    # robot 0 is 0.10 from the target; robots 1 and 2 are 0.05 apart; robot 3 is alone
    assert step.robots.tolist() == [0, 1, 2]
    np.testing.assert_allclose(step.error, [0.1, 0.15, 0.15])
    np.testing.assert_allclose(step.u[0], [0.0, 1.0])
    np.testing.assert_allclose(step.u[1:], [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(step.robot_error(), [0.1, 0.15, 0.15, 0.0])
    assert step.error_norm() == pytest.approx(0.15)


def test_static_obstacle_clearance_is_measured_to_its_rim() -> None:
    points = np.array([[0.3, 0.3]])
    step = TASKS["obstacle"]().linearize(formation(points, obstacles=[[0.3, 0.5, 0.1]]))
    assert step.robots.tolist() == [0]
    assert step.error[0] == pytest.approx(0.2 - 0.1)
    np.testing.assert_allclose(step.u[0], [0.0, -1.0])


def test_brute_force_and_tree_searches_agree_on_large_teams() -> None:
    rng = np.random.default_rng(3)
    points = TARGET + rng.uniform(-2, 2, (300, 2))
    f = formation(points, points + rng.normal(0, 0.01, (300, 2)))
    brute = ObstacleAvoidanceTask(1.0, 0.2, 1e-3, brute_force=True).linearize(f)
    tree = ObstacleAvoidanceTask(1.0, 0.2, 1e-3, brute_force=False).linearize(f)
    assert brute.rows > 10
    np.testing.assert_array_equal(brute.robots, tree.robots)
    np.testing.assert_allclose(brute.u, tree.u)


def test_set_based_rows_are_released_when_lower_tasks_already_open_the_gap() -> None:
    points = np.array([[1.3, 0.75], [1.35, 0.75]])
    step = ObstacleAvoidanceTask(1.0, 0.2, 1e-3).linearize(formation(points, points.copy()))
    assert step.conditional and step.released().rows == 0
    apart = np.array([[-0.2, 0.0], [0.2, 0.0]])  # faster than Λ(d − σ) = 0.15 m/s
    assert step.refine(apart).rows == 0
    slow = np.array([[-0.1, 0.0], [0.0, 0.3]])  # robot 0 opens too slowly, robot 1 sideways
    assert step.refine(slow).robots.tolist() == [0, 1]
    assert step.refine(np.array([[-0.2, 0.0], [0.0, 0.3]])).robots.tolist() == [1]
    literal = ObstacleAvoidanceTask(1.0, 0.2, 1e-3, activation="distance")
    assert not literal.linearize(formation(points, points.copy())).conditional


def test_circumference_error_and_rows() -> None:
    points = TARGET + np.array([[0.3, 0.0], [0.0, -0.1]])
    step = TASKS["circumference"]().linearize(formation(points))
    np.testing.assert_allclose(step.error, [0.0, 0.5 * (0.09 - 0.01)], atol=1e-15)
    np.testing.assert_allclose(step.jacobian(), [[0.3, 0, 0, 0], [0, 0, 0, -0.1]])


def test_centroid_feeds_the_target_velocity_forward() -> None:
    points = TARGET + np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, -0.1]])
    f = formation(points)
    with_ff = CentroidTask(2.0, 0.0).linearize(f)
    np.testing.assert_allclose(with_ff.error, [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(with_ff.reference(), [0.01, -0.02])
    without = CentroidTask(2.0, 0.0, feed_forward=False).linearize(f)
    np.testing.assert_allclose(without.reference(), [0.0, 0.0], atol=1e-15)


def test_polygon_orders_by_angle_and_uses_the_team_size() -> None:
    angles = np.array([2.0, -1.0, 0.5, 3.0, -2.5])
    points = TARGET + 0.3 * np.column_stack((np.cos(angles), np.sin(angles)))
    assert angular_order(points, TARGET).tolist() == [4, 1, 2, 0, 3]
    step = TASKS["polygon"]().linearize(formation(points))
    ordered = angles[[4, 1, 2, 0, 3]]
    gaps = np.diff(np.append(ordered, ordered[0] + 2 * np.pi))
    lengths = 2 * 0.3 * np.sin(gaps / 2)
    np.testing.assert_allclose(step.error, 2 * 0.3 * math.sin(math.pi / 5) - lengths)
    # per robot: the edge from that robot to its successor counter-clockwise
    assert step.robot_error()[4] == pytest.approx(step.error[0])
    assert step.robot_error()[3] == pytest.approx(step.error[4])


def test_regular_polygon_on_the_circle_has_zero_errors() -> None:
    size = 7
    angles = np.linspace(0, 2 * np.pi, size, endpoint=False) + 0.1
    points = TARGET + 0.3 * np.column_stack((np.cos(angles), np.sin(angles)))
    f = formation(points)
    for name in ("circumference", "polygon"):
        np.testing.assert_allclose(TASKS[name]().error(f), 0.0, atol=1e-12)
    np.testing.assert_allclose(TASKS["centroid"]().error(f), 0.0, atol=1e-12)


def test_a_single_robot_has_no_polygon_edge() -> None:
    step = TASKS["polygon"]().linearize(formation(np.array([[0.5, 0.5]])))
    assert step.rows == 0
    np.testing.assert_array_equal(step.velocity(), np.zeros((1, 2)))
    v = np.array([[0.1, -0.2]])
    np.testing.assert_array_equal(step.project(v), v)
