"""The Controller API, the unicycle map against the world, quantisation and the output limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from nsblab.controller.controller import Controller, ControlOutput
from nsblab.controller.unicycle import quantise_wheels
from nsblab.errors import UserError
from nsblab.khepera.kinematics import from_wheels, point_speed, to_wheels, wheel_matrices
from nsblab.sim_backend.world import World, start_poses

TARGET = np.array([0.80, 1.10])
METHODS = ["none", "uniform", "worst_case", "sequential", "sequential_norm"]


def test_step_returns_the_documented_output(paper_lab) -> None:
    out = Controller(paper_lab).step(start_poses(paper_lab), TARGET)
    assert isinstance(out, ControlOutput)
    assert out.robot_ids == [1, 2, 3, 4, 5, 6]
    assert out.task_names == ["obstacle_avoidance", "circumference", "centroid", "polygon"]
    assert out.wheel_speeds.shape == (6, 2) and out.p_velocity.shape == (6, 2)
    assert out.task_velocities.shape == (4, 6, 2)
    assert out.alpha.shape == (4,) and 0 < out.beta <= 1
    assert set(out.errors) == set(out.task_names) == set(out.sigma_errors)
    assert out.sigma_errors["centroid"].shape == (2,)
    assert all(out.sigma_errors[n].shape == (6,) for n in out.task_names if n != "centroid")
    # robot 6 starts 0.08 m from the target: the obstacle task reports its violation
    assert out.errors["obstacle_avoidance"] == pytest.approx(0.2 - math.hypot(0.0665, -0.07))
    np.testing.assert_allclose(
        out.p_velocity, np.tensordot(out.alpha, out.task_velocities, 1) * out.beta
    )


def test_wheel_speeds_are_multiples_of_the_speed_unit(paper_lab) -> None:
    out = Controller(paper_lab).step(start_poses(paper_lab), TARGET)
    units = out.wheel_speeds / 0.008
    np.testing.assert_allclose(units, np.round(units), atol=1e-9)
    assert np.any(out.wheel_speeds != 0)


def test_a_team_that_lost_a_robot_steps_with_the_others(paper_lab) -> None:
    ctrl = Controller(paper_lab)
    poses = start_poses(paper_lab)
    out = ctrl.step(poses[[0, 1, 2, 4, 5]], TARGET, robot_ids=[1, 2, 3, 5, 6])
    assert out.robot_ids == [1, 2, 3, 5, 6] and out.wheel_speeds.shape == (5, 2)
    # robots 1, 2, 3, 5 on the row y = 0.6: edges between them follow the order by angle
    edge = 2 * 0.3 * math.sin(math.pi / 5)
    points = poses[[0, 1, 2, 4, 5], :2] + 0.0265 * np.column_stack(
        (np.cos(poses[[0, 1, 2, 4, 5], 2]), np.sin(poses[[0, 1, 2, 4, 5], 2]))
    )
    lengths = edge - out.sigma_errors["polygon"]
    nearest = np.min(np.linalg.norm(points[:, None] - points[None], axis=2) + 9 * np.eye(5), 1)
    assert np.all(lengths >= nearest - 1e-12)
    with pytest.raises(ValueError, match="unknown robot ids"):
        ctrl.step(poses[:2], TARGET, robot_ids=[1, 99])
    with pytest.raises(ValueError, match="shape"):
        ctrl.step(poses, TARGET, robot_ids=[1, 2])


def test_non_finite_input_is_rejected(paper_lab) -> None:
    poses = start_poses(paper_lab)
    poses[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        Controller(paper_lab).step(poses, TARGET)


def test_unknown_method_space_projection_are_user_errors(paper_lab) -> None:
    with pytest.raises(UserError, match=r"'greedy'.*none, uniform, worst_case, sequential"):
        Controller(paper_lab, method="greedy")
    with pytest.raises(UserError, match=r"'joint'.*operational, actuator"):
        Controller(paper_lab, space="joint")
    with pytest.raises(UserError, match=r"'stacked'.*nested, augmented"):
        Controller(paper_lab, projection="stacked")
    lab = paper_lab.model_copy(deep=True)
    lab.controller.damping = 0.0
    with pytest.raises(UserError, match="damping"):
        Controller(lab)


def test_constructor_overrides_the_config(paper_lab) -> None:
    ctrl = Controller(paper_lab, method="uniform", space="actuator", projection="augmented")
    assert (ctrl.method, ctrl.space, ctrl.projection) == ("uniform", "actuator", "augmented")
    out = ctrl.step(start_poses(paper_lab), TARGET)
    assert np.all(out.alpha == out.alpha[0]) and out.beta == 1.0


def test_none_sends_the_raw_sum_and_lets_the_wheels_clip(paper_lab) -> None:
    out = Controller(paper_lab, method="none").step(start_poses(paper_lab), TARGET)
    np.testing.assert_array_equal(out.alpha, np.ones(4))
    np.testing.assert_allclose(out.p_velocity, out.task_velocities.sum(0))
    assert np.max(np.linalg.norm(out.p_velocity, axis=1)) > 0.15  # unmanaged: too fast
    # Clipped only where the motors stop: the robot's physical ±127 units, not the controller's
    # ±0.15 m/s (the driver's clamp to those comes later, on a live robot).
    assert np.all(np.abs(out.wheel_speeds) <= 127 * 0.008 + 1e-12)
    assert np.max(np.abs(out.wheel_speeds)) > 0.15


# --- unicycle ------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(
    arrays(float, (4, 2), elements=st.floats(-0.2, 0.2)),
    arrays(float, 4, elements=st.floats(-np.pi, np.pi)),
    st.floats(0.3, 3.0),
)
def test_wheel_map_inverts_and_matches_the_matrix_of_eq_12(v_p, theta, ratio) -> None:
    cos, sin, ratios = np.cos(theta), np.sin(theta), np.full(4, ratio)
    wheels = to_wheels(v_p, cos, sin, ratios)
    np.testing.assert_allclose(from_wheels(wheels, cos, sin, ratios), v_p, atol=1e-12)
    matrices = wheel_matrices(cos, sin, ratios)
    np.testing.assert_allclose(np.einsum("lij,lj->li", matrices, v_p), wheels, atol=1e-12)
    np.testing.assert_allclose(point_speed(wheels, ratios), np.linalg.norm(v_p, axis=1), atol=1e-12)


def test_wheel_speeds_move_point_p_with_the_commanded_velocity(paper_lab) -> None:
    """Eq. (12) against the world's exact unicycle kinematics (independent code)."""
    world = World(paper_lab)
    rng = np.random.default_rng(2)
    world.poses[:, 2] = rng.uniform(-np.pi, np.pi, 6)
    v_p = rng.uniform(-0.1, 0.1, (6, 2))
    theta = world.poses[:, 2]
    ratio = np.full(6, 0.0265 / 0.0265)
    world.wheel_speeds[:] = to_wheels(v_p, np.cos(theta), np.sin(theta), ratio)
    before = world.control_points()
    dt = 1e-6
    world.step(dt)
    np.testing.assert_allclose((world.control_points() - before) / dt, v_p, atol=1e-6)
    np.testing.assert_allclose(
        world.control_point_speeds(), np.linalg.norm(v_p, axis=1), atol=1e-12
    )


@settings(max_examples=150, deadline=None)
@given(
    arrays(float, (5, 2), elements=st.floats(-0.4, 0.4)),
    st.floats(0.2, 5.0),
    st.floats(0.02, 0.3),
    st.integers(-20, -1),
    st.integers(1, 20),
    st.booleans(),
)
def test_quantised_wheels_stay_inside_the_limits_and_the_speed_bound(
    wheels, ratio, v_max, lower, upper, bounded
) -> None:
    unit = np.full(5, 0.008)
    lo, hi, ratios = np.full(5, float(lower)), np.full(5, float(upper)), np.full(5, ratio)
    vmax = np.full(5, v_max)
    out = quantise_wheels(wheels, unit, lo, hi, ratios, vmax if bounded else None)
    units = out / 0.008
    np.testing.assert_allclose(units, np.round(units), atol=1e-9)
    assert np.all(units >= lower - 1e-9) and np.all(units <= upper + 1e-9)
    if bounded:
        assert np.all(point_speed(out, ratios) <= v_max + 1e-12)
    # when the nearest lattice point is admissible it is the one chosen
    nearest = np.round(wheels / 0.008)
    admissible = np.all((nearest >= lower) & (nearest <= upper), axis=1)
    if bounded:
        admissible &= point_speed(nearest * 0.008, ratios) <= v_max + 1e-12
    np.testing.assert_allclose(units[admissible], nearest[admissible], atol=1e-9)


# --- the limits of the whole step ------------------------------------------------------------


@st.composite
def formations(draw):
    size = draw(st.integers(2, 10))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    spread = draw(st.floats(0.05, 0.6))
    xy = np.array([0.8, 0.75]) + rng.uniform(-spread, spread, (size, 2))
    poses = np.column_stack((xy, rng.uniform(-np.pi, np.pi, size)))
    target = np.array([0.8, 0.75]) + rng.uniform(-0.3, 0.3, 2)
    return poses, target, rng.uniform(-0.05, 0.05, 2)


@pytest.mark.parametrize("method", ["uniform", "worst_case", "sequential", "sequential_norm"])
@settings(max_examples=40, deadline=None)
@given(problem=formations())
def test_operational_space_never_exceeds_v_max(make_lab, method, problem) -> None:
    poses, target, velocity = problem
    lab = make_lab(poses.shape[0], robot={"half_axle_m": 0.0265, "delta_p_m": 0.02})
    out = Controller(lab, method=method, space="operational").step(poses, target, velocity)
    assert np.all(np.linalg.norm(out.p_velocity, axis=1) <= 0.15 * (1 + 1e-12))
    ratio = np.full(poses.shape[0], 0.0265 / 0.02)
    assert np.all(point_speed(out.wheel_speeds, ratio) <= 0.15 + 1e-12)
    assert np.all(np.abs(out.wheel_speeds) <= 0.15 + 1e-12)
    assert out.alpha.min() >= 0 and out.alpha.max() <= 1


@pytest.mark.parametrize("method", ["uniform", "worst_case", "sequential", "sequential_norm"])
@settings(max_examples=40, deadline=None)
@given(problem=formations())
def test_actuator_space_never_exceeds_asymmetric_wheel_limits(make_lab, method, problem) -> None:
    poses, target, velocity = problem
    limits = {"wheel_speed_min_m_s": -0.06, "wheel_speed_max_m_s": 0.13}
    lab = make_lab(poses.shape[0], robot=limits)
    ctrl = Controller(lab, method=method, space="actuator")
    out = ctrl.step(poses, target, velocity)
    assert np.all(out.wheel_speeds >= -0.06 - 1e-12) and np.all(out.wheel_speeds <= 0.13 + 1e-12)
    # before quantisation too: the scaled per-task wheel speeds fit the box
    theta = poses[:, 2]
    ones = np.ones(poses.shape[0])
    continuous = to_wheels(out.p_velocity, np.cos(theta), np.sin(theta), ones)
    assert np.all(continuous >= -0.06 - 1e-12) and np.all(continuous <= 0.13 + 1e-12)


# --- closed loop with the world ------------------------------------------------------------


@pytest.mark.parametrize(
    "method,space",
    [("sequential", "operational"), ("sequential", "actuator"), ("sequential_norm", "operational")],
)
def test_closed_loop_entraps_the_target_safely(paper_lab, method, space) -> None:
    """The paper's start, the world's quantised and clamped wheels: entrapment, safely."""
    ctrl = Controller(paper_lab, method=method, space=space)
    world = World(paper_lab)
    entrapped = None
    for _ in range(int(20 / paper_lab.period_s)):
        out = ctrl.step(world.poses, world.target.position, world.target.velocity)
        for i, (left, right) in enumerate(out.wheel_speeds):
            world.set_wheel_speeds(i, left, right)
        world.step(paper_lab.period_s)
        assert np.all(world.control_point_speeds() <= 0.15 + 1e-12)
        assert world.min_robot_distance() >= 2 * 0.035
        radius = np.sqrt(2 * (0.045 - out.sigma_errors["circumference"]))
        if (
            np.all(np.abs(radius - 0.3) < 0.01)
            and np.all(np.abs(out.sigma_errors["polygon"]) < 0.01)
            and np.linalg.norm(out.sigma_errors["centroid"]) < 0.01
        ):
            entrapped = world.t
            break
    assert entrapped is not None and entrapped < 15.0


# --- the hierarchy ---------------------------------------------------------------------------


def _steps(ctrl: Controller, poses: np.ndarray, target: np.ndarray):
    from nsblab.controller.tasks import Formation

    theta = poses[:, 2]
    points = poses[:, :2] + 0.0265 * np.column_stack((np.cos(theta), np.sin(theta)))
    f = Formation(points, poses[:, :2], target, np.zeros(2), np.zeros((0, 3)))
    return [task.linearize(f) for task in ctrl.tasks]


@pytest.mark.parametrize("projection", ["nested", "augmented"])
@pytest.mark.parametrize("seed", range(5))
def test_lower_tasks_do_not_disturb_the_first_one(make_lab, projection, seed) -> None:
    """J_1 v̄_k ≈ 0 for k > 1, so the sent command moves σ_1 as β ᾱ_1 J_1 v_1 (paper §II)."""
    lab = make_lab(
        8,
        controller={
            "tasks": [
                {"type": "obstacle_avoidance", "activation": "distance"},
                {"type": "circumference"},
                {"type": "centroid"},
                {"type": "polygon"},
            ]
        },
    )
    rng = np.random.default_rng(seed)
    poses = np.column_stack((0.8 + rng.uniform(-0.2, 0.2, (8, 2)), rng.uniform(-3, 3, 8)))
    target = np.array([0.8, 0.75])
    ctrl = Controller(lab, projection=projection)
    out = ctrl.step(poses, target)
    first = _steps(ctrl, poses, target)[0]
    assert first.rows > 0
    for k in range(1, 4):
        assert np.abs(first.apply(out.task_velocities[k])).max() < 1e-4
    expected = out.beta * out.alpha[0] * first.apply(out.task_velocities[0])
    np.testing.assert_allclose(first.apply(out.p_velocity), expected, atol=1e-4)


@pytest.mark.parametrize("seed", range(5))
def test_augmented_projection_keeps_every_level_of_the_hierarchy(make_lab, seed) -> None:
    lab = make_lab(8)
    rng = np.random.default_rng(seed)
    poses = np.column_stack((0.8 + rng.uniform(-0.3, 0.3, (8, 2)), rng.uniform(-3, 3, 8)))
    target = np.array([0.8, 0.75])
    ctrl = Controller(lab, projection="augmented", method="none")
    out = ctrl.step(poses, target)
    steps = _steps(ctrl, poses, target)[1:]  # circumference, centroid, polygon
    for j, step in enumerate(steps):
        for k in range(j + 2, 4):  # v̄_k for tasks below step j (task index j + 1)
            assert np.abs(step.apply(out.task_velocities[k])).max() < 1e-4
