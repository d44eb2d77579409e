"""The structured O(l) controller equals the plain dense reference to 1e-9."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.controller.controller import Controller
from nsblab.controller.dense import DenseController, dense_compose
from nsblab.controller.nsb import augmented, nested
from nsblab.controller.tasks import Formation, build_tasks

SIZES = [2, 3, 4, 6, 9, 17, 33, 50]
CASES = [
    ("sequential", "operational"),
    ("sequential", "actuator"),
    ("sequential_norm", "operational"),
    ("uniform", "actuator"),
    ("worst_case", "operational"),
    ("none", "operational"),
]


def compare(a, b) -> None:
    np.testing.assert_allclose(a.task_velocities, b.task_velocities, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.alpha, b.alpha, rtol=0, atol=1e-9)
    assert a.beta == pytest.approx(b.beta, abs=1e-9)
    np.testing.assert_allclose(a.p_velocity, b.p_velocity, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.wheel_speeds, b.wheel_speeds, rtol=0, atol=1e-12)
    assert a.errors == pytest.approx(b.errors, abs=1e-12)


@pytest.mark.parametrize("projection", ["nested", "augmented"])
@pytest.mark.parametrize("size", SIZES)
def test_structured_step_equals_dense_reference(
    size: int, projection: str, make_lab, make_formation
) -> None:
    lab = make_lab(size)
    rng = np.random.default_rng(100 + size)
    spread = 0.1 + 0.02 * size  # crowded enough that obstacle rows are active
    for method, space in CASES:
        poses = make_formation(rng, size, spread)
        target = np.array([0.8, 0.75]) + rng.uniform(-0.1, 0.1, 2)
        velocity = rng.uniform(-0.03, 0.03, 2)
        kwargs = {"method": method, "space": space, "projection": projection}
        structured = Controller(lab, **kwargs).step(poses, target, velocity)
        reference = DenseController(lab, **kwargs).step(poses, target, velocity)
        compare(structured, reference)


@pytest.mark.parametrize("size", [5, 12, 40])
def test_structured_compositions_equal_dense_products(size: int, paper_lab) -> None:
    """Composition alone, every task active, literal obstacle rule (no second pass)."""
    rng = np.random.default_rng(size)
    points = np.array([0.8, 0.75]) + rng.uniform(-0.15, 0.15, (size, 2))
    f = Formation(
        points,
        points + 0.01,
        np.array([0.8, 0.75]),
        np.array([0.02, 0.0]),
        np.array([[0.7, 0.7, 0.02]]),
    )
    cfg = paper_lab.controller.model_copy(deep=True)
    cfg.tasks[0].activation = "distance"
    steps = [t.linearize(f) for t in build_tasks(cfg)]
    assert all(s.rows > 0 for s in steps)
    np.testing.assert_allclose(
        nested(steps), dense_compose(steps, "nested", cfg.damping), atol=1e-9
    )
    np.testing.assert_allclose(
        augmented(steps, cfg.damping), dense_compose(steps, "augmented", cfg.damping), atol=1e-9
    )


@pytest.mark.parametrize("first", ["obstacle_avoidance", "polygon"])
def test_sparse_augmented_path_equals_dense_on_a_large_team(
    first, make_lab, make_formation
) -> None:
    """Above 120 robots the augmented Gram goes through the sparse LU."""
    size = 130
    order = [first] + [
        t for t in ("obstacle_avoidance", "circumference", "centroid", "polygon") if t != first
    ]
    lab = make_lab(size, controller={"tasks": [{"type": t} for t in order]})
    poses = make_formation(np.random.default_rng(5), size, 0.9)
    kwargs = {"projection": "augmented"}
    compare(
        Controller(lab, **kwargs).step(poses, [0.8, 0.75]),
        DenseController(lab, **kwargs).step(poses, [0.8, 0.75]),
    )


def test_projections_differ_when_projectors_do_not_commute(make_lab, make_formation) -> None:
    """A sanity check that the comparison above can fail: nested ≠ augmented in general."""
    lab = make_lab(8)
    poses = make_formation(np.random.default_rng(9), 8, 0.3)
    a = Controller(lab, projection="nested").step(poses, [0.8, 0.75])
    b = Controller(lab, projection="augmented").step(poses, [0.8, 0.75])
    assert np.abs(a.task_velocities[2:] - b.task_velocities[2:]).max() > 1e-4


ORDERS = [
    ["circumference", "obstacle_avoidance", "centroid", "polygon"],
    ["polygon", "centroid", "obstacle_avoidance", "circumference"],
    ["centroid", "polygon"],
]


@pytest.mark.parametrize("order", ORDERS, ids=["-".join(o) for o in ORDERS])
@pytest.mark.parametrize("projection", ["nested", "augmented"])
def test_any_task_order_and_static_obstacles_match_the_reference(
    order, projection, make_lab, make_formation
) -> None:
    size = 40  # above the polygon's small-team threshold: the cyclic solver
    tasks = [{"type": name} for name in order]
    lab = make_lab(size, controller={"tasks": tasks}).model_copy(deep=True)
    lab.arena.obstacles = [{"x": 0.7, "y": 0.7, "radius_m": 0.05}, {"x": 1.0, "y": 0.9}]
    rng = np.random.default_rng(len(order))
    for method, space in [("sequential", "operational"), ("sequential_norm", "actuator")]:
        poses = make_formation(rng, size, 0.6)
        kwargs = {"method": method, "space": space, "projection": projection}
        structured = Controller(lab, **kwargs)
        assert structured.task_names == order
        compare(
            structured.step(poses, [0.8, 0.75], [0.01, 0.01]),
            DenseController(lab, **kwargs).step(poses, [0.8, 0.75], [0.01, 0.01]),
        )
