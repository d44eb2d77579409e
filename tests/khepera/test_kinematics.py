"""Exact arcs: ``advance_arcs`` is the emulated world's motion, straight lines and spins too."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.khepera.kinematics import advance_arcs
from nsblab.sim_backend.world import World

LAB = load_config("paper")


def test_advance_arcs_matches_world_step():
    rng = np.random.default_rng(7)
    world = World(LAB)
    half_axle = np.array([r.half_axle_m for r in LAB.robots])
    for _ in range(50):
        units = rng.integers(-20, 21, (len(LAB.robots), 2))
        for i, (left, right) in enumerate(units):
            world.set_wheel_units(i, int(left), int(right))
        dt = float(rng.uniform(0.001, 0.2))
        expected = advance_arcs(world.poses, world.wheel_speeds, half_axle, dt)
        world.step(dt)
        np.testing.assert_allclose(world.poses, expected, rtol=0, atol=1e-12)


def test_advance_arcs_straight_and_spin():
    poses = np.array([[0.2, 0.3, np.pi / 2], [0.5, 0.5, 0.0]])
    wheels = np.array([[0.1, 0.1], [-0.05, 0.05]])  # straight ahead; spin on the spot
    half_axle = np.array([0.0265, 0.025])
    out = advance_arcs(poses, wheels, half_axle, 2.0)
    np.testing.assert_allclose(out[0], [0.2, 0.5, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(out[1, :2], [0.5, 0.5], atol=1e-12)
    assert out[1, 2] == pytest.approx(((0.1 / 0.05) * 2.0 + np.pi) % (2 * np.pi) - np.pi)
    np.testing.assert_array_equal(poses[0], [0.2, 0.3, np.pi / 2])  # the input is kept


def test_a_quarter_circle_ends_where_geometry_says():
    # v = 0.05 m/s, ω = 0.5 rad/s: radius 0.1 m; π s is a quarter turn left from heading 0.
    b = 0.0265
    wheels = np.array([[0.05 - 0.5 * b, 0.05 + 0.5 * b]])
    out = advance_arcs(np.zeros((1, 3)), wheels, np.array([b]), np.pi)
    np.testing.assert_allclose(out[0], [0.1, 0.1, np.pi / 2], atol=1e-12)
