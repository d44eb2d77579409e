"""The singularity-robust inverse: exact far from singularities, finite and bounded at them."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.controller.controller import Controller
from nsblab.controller.pinv import damped_pinv, gain_bound, solve_cyclic_spd
from nsblab.controller.tasks import Formation, build_tasks

LAMBDA = 1e-3
TARGET = np.array([0.8, 0.75])


def test_damped_inverse_is_the_pseudo_inverse_of_a_well_conditioned_matrix() -> None:
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(4, 9))
    np.testing.assert_allclose(damped_pinv(jac, 1e-8), np.linalg.pinv(jac), atol=1e-10)
    np.testing.assert_allclose(damped_pinv(jac, 0.0), np.linalg.pinv(jac), atol=1e-12)


def test_damped_inverse_equals_the_gram_formula() -> None:
    rng = np.random.default_rng(1)
    jac = rng.normal(size=(5, 8))
    gram = jac @ jac.T + LAMBDA**2 * np.eye(5)
    np.testing.assert_allclose(damped_pinv(jac, LAMBDA), jac.T @ np.linalg.inv(gram), atol=1e-12)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-6, LAMBDA, 1e-2])
def test_damped_inverse_gain_stays_bounded_near_a_singularity(scale: float) -> None:
    jac = np.array([[1.0, 0.0, 0.0], [1.0, scale, 0.0]])  # rank 1 at scale 0
    inverse = damped_pinv(jac, LAMBDA)
    assert np.isfinite(inverse).all()
    assert np.linalg.norm(inverse, 2) <= gain_bound(LAMBDA) * (1 + 1e-9)


@pytest.mark.parametrize("n", [3, 4, 5, 17, 200])
def test_cyclic_solver_matches_a_dense_solve(n: int) -> None:
    rng = np.random.default_rng(n)
    u = rng.normal(size=(n, 2))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    diag = 2.0 + LAMBDA**2 + 0 * u[:, 0]
    off = -np.sum(u * np.roll(u, -1, axis=0), axis=1)
    dense = np.diag(diag) + np.diag(off[:-1], 1) + np.diag(off[:-1], -1)
    dense[0, -1] = dense[-1, 0] = off[-1]
    rhs = rng.normal(size=n)
    np.testing.assert_allclose(
        solve_cyclic_spd(diag, off, rhs), np.linalg.solve(dense, rhs), rtol=1e-9, atol=1e-9
    )


def test_cyclic_solver_survives_the_singular_laplacian() -> None:
    # All edges parallel: J Jᵀ is the cyclic Laplacian (singular); only the damping keeps it SPD.
    n = 8
    diag = np.full(n, 2.0 + LAMBDA**2)
    off = np.full(n, -1.0)
    rhs = np.ones(n)  # exactly along the null direction: the answer is rhs / λ²
    x = solve_cyclic_spd(diag, off, rhs)
    np.testing.assert_allclose(x, rhs / LAMBDA**2, rtol=1e-6)


def formation(points: np.ndarray) -> Formation:
    return Formation(
        points, points - np.array([0.0265, 0.0]), TARGET, np.zeros(2), np.zeros((0, 3))
    )


def ring(size: int, radius: float = 0.3) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, size, endpoint=False)
    return TARGET + radius * np.column_stack((np.cos(angles), np.sin(angles)))


def degenerate_formations() -> dict[str, np.ndarray]:
    line = np.column_stack((np.linspace(0.2, 1.4, 6), np.full(6, 0.75)))  # through the target
    coincident = ring(6)
    coincident[1] = coincident[0]
    at_centre = ring(6)
    at_centre[2] = TARGET
    return {
        "collinear through the target": line,
        "collinear off the target": line + np.array([0.0, 0.4]),
        "two coincident robots": coincident,
        "a robot on the centre": at_centre,
        "all on the centre": np.tile(TARGET, (6, 1)),
        "all coincident elsewhere": np.tile(TARGET + 0.5, (6, 1)),
    }


@pytest.mark.parametrize("name", sorted(degenerate_formations()))
@pytest.mark.parametrize("nudge", [0.0, 1e-9, 1e-6, 1e-4])
def test_task_velocities_stay_finite_and_bounded_at_singular_formations(
    paper_lab, name: str, nudge: float
) -> None:
    rng = np.random.default_rng(7)
    points = degenerate_formations()[name] + nudge * rng.normal(size=(6, 2))
    for task in build_tasks(paper_lab.controller):
        step = task.linearize(formation(points))
        v = step.velocity()
        assert np.isfinite(v).all(), task.name
        # ‖J^# y‖ ≤ ‖y‖/(2λ) for the damped inverse
        bound = np.linalg.norm(step.reference()) * gain_bound(paper_lab.controller.damping)
        assert np.linalg.norm(v) <= bound * (1 + 1e-9) + 1e-15, task.name
        projected = step.project(np.ones_like(points))
        assert np.isfinite(projected).all()
        assert np.linalg.norm(projected) <= np.linalg.norm(np.ones_like(points)) * (1 + 1e-9)


@pytest.mark.parametrize("name", sorted(degenerate_formations()))
@pytest.mark.parametrize("projection", ["nested", "augmented"])
def test_controller_output_is_finite_and_within_limits_at_singular_formations(
    paper_lab, name: str, projection: str
) -> None:
    points = degenerate_formations()[name]
    poses = np.column_stack((points - [0.0265, 0.0], np.zeros(6)))
    out = Controller(paper_lab, projection=projection).step(poses, TARGET)
    assert np.isfinite(out.task_velocities).all()
    assert np.isfinite(out.p_velocity).all()
    assert np.all(np.abs(out.wheel_speeds) <= 0.15)
    assert np.all(np.linalg.norm(out.p_velocity, axis=1) <= 0.15 * (1 + 1e-12))
