"""A team of two robot kinds: saturation and the unicycle conversion use each robot's own
axle, Δ_P, speed unit, wheel limits and v_max (the file gives them per robot)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from nsblab.config import Lab, load_config
from nsblab.config.schema import SATURATION_METHODS, SATURATION_SPACES
from nsblab.controller.controller import Controller
from nsblab.controller.dense import DenseController
from nsblab.experiments.offline import prepare, simulate
from nsblab.khepera.kinematics import point_speed

KHEPERA = {
    "half_axle_m": 0.0265,
    "delta_p_m": 0.0265,
    "speed_unit_m_s": 0.008,
    "wheel_speed_min_m_s": -0.15,
    "wheel_speed_max_m_s": 0.15,
    "v_max_m_s": 0.15,
}
BIG = {
    "half_axle_m": 0.040,
    "delta_p_m": 0.040,
    "speed_unit_m_s": 0.010,
    "wheel_speed_min_m_s": -0.08,
    "wheel_speed_max_m_s": 0.12,
    "wheel_speed_physical_max_m_s": 1.27,
    "v_max_m_s": 0.10,
}
BIG_IDS = (2, 4, 6)


@pytest.fixture(scope="module")
def mixed_lab() -> Lab:
    data = load_config("paper").model_dump()
    data["robots"] = [{**r, **(BIG if r["id"] in BIG_IDS else KHEPERA)} for r in data["robots"]]
    return Lab.model_validate(data)


def per_robot(lab: Lab, name: str) -> np.ndarray:
    return np.array([getattr(r, name) for r in lab.robots])


def eq12(v_p: np.ndarray, theta: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Rim speeds (left, right) of v_P, written out: f ∓ (b/Δ_P)(−sin θ v_x + cos θ v_y)."""
    forward = np.cos(theta) * v_p[:, 0] + np.sin(theta) * v_p[:, 1]
    turn = ratio * (-np.sin(theta) * v_p[:, 0] + np.cos(theta) * v_p[:, 1])
    return np.column_stack((forward - turn, forward + turn))


@pytest.mark.parametrize(
    ("method", "space"), list(itertools.product(SATURATION_METHODS, SATURATION_SPACES))
)
def test_each_robot_is_held_to_its_own_limits(mixed_lab: Lab, method: str, space: str) -> None:
    lab = mixed_lab
    unit, v_max = per_robot(lab, "speed_unit_m_s"), per_robot(lab, "v_max_m_s")
    lower, upper = per_robot(lab, "wheel_speed_min_m_s"), per_robot(lab, "wheel_speed_max_m_s")
    ratio = per_robot(lab, "half_axle_m") / per_robot(lab, "delta_p_m")
    physical = per_robot(lab, "wheel_speed_physical_max_m_s")
    controller = Controller(lab, method=method, space=space)
    reference = DenseController(lab, method=method, space=space)
    rng = np.random.default_rng(7)
    for _ in range(20):
        poses = np.column_stack((rng.uniform(0.2, 1.4, (6, 2)), rng.uniform(-math.pi, math.pi, 6)))
        target, velocity = rng.uniform(0.3, 1.2, 2), rng.uniform(-0.05, 0.05, 2)
        out = controller.step(poses, target, velocity)
        wheels = out.wheel_speeds
        units = wheels / unit[:, None]
        np.testing.assert_allclose(units, np.rint(units), atol=1e-9)  # own speed unit
        demand = eq12(out.p_velocity, poses[:, 2], ratio)
        if method == "none":
            demand = np.clip(demand, -physical[:, None], physical[:, None])
        else:
            assert (wheels >= lower[:, None] - 1e-12).all()
            assert (wheels <= upper[:, None] + 1e-12).all()
            demand = np.clip(demand, lower[:, None], upper[:, None])
        # quantised from eq. (12) with the robot's own b/Δ_P: within one of its units
        assert (np.abs(wheels - demand) <= unit[:, None] + 1e-12).all()
        if method != "none" and (space == "operational" or method == "sequential_norm"):
            assert (point_speed(wheels, ratio) <= v_max + 1e-9).all()
            assert (np.hypot(*out.p_velocity.T) <= v_max + 1e-9).all()
        dense = reference.step(poses, target, velocity)
        np.testing.assert_allclose(out.p_velocity, dense.p_velocity, atol=1e-9)
        np.testing.assert_allclose(wheels, dense.wheel_speeds, atol=1e-12)


@pytest.mark.slow
def test_mixed_escort_offline(mixed_lab: Lab) -> None:
    result = simulate(prepare(mixed_lab))
    states = [str(s) for s in result.trace["state_names"][result.trace["state"]]]
    assert "done" in states
    p_speed = result.trace["p_speed"]
    v_max = per_robot(mixed_lab, "v_max_m_s")
    assert (p_speed <= v_max + 1e-9).all()
    assert p_speed[:, np.isin(per_robot(mixed_lab, "id"), BIG_IDS)].max() > 0.5 * 0.10
