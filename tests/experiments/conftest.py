"""Fixtures of the simulation tests: a synthetic trace for the figures and mission."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.controller.mission import STATE_NAMES

TASKS = ("obstacle_avoidance", "circumference", "centroid", "polygon")


def make_synthetic_trace(steps: int = 120, robots: int = 6, seed: int = 1) -> dict[str, np.ndarray]:
    """A trace with the keys ``simulate`` writes: robots spiralling onto a 0.3 m circle around a
    target that later moves; task velocities and scale factors drawn at random."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * 0.07
    target = np.tile([0.8, 1.1], (steps, 1))
    target[steps // 2 :, 1] -= 0.02 * (t[steps // 2 :] - t[steps // 2])
    angle = 2 * np.pi * np.arange(robots) / robots
    radius = 0.3 + 0.3 * np.exp(-t / 2.0)
    p = target[:, None, :] + radius[:, None, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    heading = np.tile(angle + np.pi / 2, (steps, 1))
    poses = np.concatenate(
        [p - 0.0265 * np.stack([np.cos(heading), np.sin(heading)], -1), heading[..., None]], axis=-1
    )
    task_velocities = rng.normal(0, 0.05, (steps, len(TASKS), robots, 2))
    alpha = rng.uniform(0, 1, (steps, len(TASKS)))
    alpha[:, 0] = 1.0
    p_velocity = np.einsum("tk,tkid->tid", alpha, task_velocities)
    wheels = np.clip(rng.normal(0, 0.1, (steps, robots, 2)), -0.15, 0.15)
    state = np.full(steps, STATE_NAMES.index("entrapping"))
    state[steps // 2 :] = STATE_NAMES.index("escorting")
    state[-10:] = STATE_NAMES.index("done")
    entrapped = np.zeros(steps, bool)
    entrapped[steps // 2 :] = True
    arrived = np.zeros(steps, bool)
    arrived[-12:] = True
    return {
        "t": t,
        "poses": poses,
        "p": p,
        "target": target,
        "target_velocity": np.gradient(target, axis=0) / 0.07,
        "task_velocities": task_velocities,
        "alpha": alpha,
        "beta": np.ones(steps),
        "p_velocity": p_velocity,
        "wheel_demand": wheels * 1.3,
        "wheel_cmd": wheels,
        "wheel_applied": wheels,
        "p_speed": np.linalg.norm(p_velocity, axis=-1),
        "errors": np.abs(rng.normal(0, 0.01, (steps, len(TASKS)))),
        "state": state,
        "entrapped": entrapped,
        "entrapment_error": np.linspace(0.1, 0.0, steps),
        "target_arrived": arrived,
        "step_us": rng.uniform(50, 150, steps),
        "task_names": np.array(TASKS),
        "state_names": np.array(STATE_NAMES),
        "robot_ids": np.arange(1, robots + 1),
        "v_max": np.full(robots, 0.15),
        "wheel_limits": np.tile([-0.15, 0.15], (robots, 1)),
        "wheel_radius": np.full(robots, 0.008),
        "body_radius": np.full(robots, 0.035),
        "radius": np.array(0.3),
        "safety_distance": np.array(0.2),
        "target_radius": np.array(0.04),
        "period": np.array(0.07),
    }


@pytest.fixture
def synthetic_trace() -> dict[str, np.ndarray]:
    return make_synthetic_trace()


@pytest.fixture
def make_trace():
    """The synthetic-trace maker itself (tests cannot import conftest under importlib mode)."""
    return make_synthetic_trace
