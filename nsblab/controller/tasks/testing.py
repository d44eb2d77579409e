"""Checks for task writers: the Jacobian against finite differences, the fast path against
the dense one. Used by nsblab's own tests and meant for yours (docs/tasks.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from nsblab.controller.tasks.base import Formation, Task


def moved(formation: Formation, points: np.ndarray) -> Formation:
    """The formation with its control points replaced (centres move with them)."""
    shift = points - formation.points
    return dataclasses.replace(formation, points=points, centres=formation.centres + shift)


def numeric_jacobian(
    task: Task, formation: Formation, h: float = 1e-7, fixed: Sequence[int] = ()
) -> np.ndarray:
    """∂σ/∂p by central differences of ``task.value`` (m, 2l); the robots of rows ``fixed``
    are not moved (their columns stay 0), as a task holds a leader or the target fixed."""
    flat = formation.points.ravel()
    size = task.value(formation).shape[0]
    columns = []
    for j in range(flat.size):
        if j // 2 in fixed:
            columns.append(np.zeros(size))
            continue
        step = np.zeros_like(flat)
        step[j] = h
        plus = task.value(moved(formation, (flat + step).reshape(-1, 2)))
        minus = task.value(moved(formation, (flat - step).reshape(-1, 2)))
        columns.append((np.asarray(plus) - np.asarray(minus)) / (2 * h))
    return np.column_stack(columns)


def check_jacobian(
    task: Task,
    formation: Formation,
    h: float = 1e-7,
    atol: float = 1e-6,
    fixed: Sequence[int] = (),
) -> float:
    """Assert that ``task.jacobian`` matches central differences of ``task.value``; returns
    the largest difference. ``fixed``: rows held fixed (see ``numeric_jacobian``)."""
    analytic = np.asarray(task.jacobian(formation), dtype=float)
    numeric = numeric_jacobian(task, formation, h, fixed)
    if analytic.shape != numeric.shape:
        raise AssertionError(f"jacobian shape {analytic.shape}, value gives {numeric.shape}")
    worst = float(np.abs(analytic - numeric).max()) if analytic.size else 0.0
    if worst > atol:
        raise AssertionError(f"{task.name}: jacobian off by {worst:.3g} (> {atol:g})")
    return worst


def check_fast_path(task: Task, formation: Formation, atol: float = 1e-12) -> None:
    """Assert that an overridden ``linearize`` agrees with the dense default path: J, σ̃, the
    velocity v_k and the projection N v of a random v."""
    fast = task.linearize(formation)
    dense = Task.linearize(task, formation)
    v = np.random.default_rng(0).normal(size=(formation.size, 2))
    pairs = {
        "J": (fast.jacobian(), dense.jacobian()),
        "error": (fast.error, dense.error),
        "velocity": (fast.velocity(), dense.velocity()),
        "N v": (fast.project(v), dense.project(v)),
    }
    for what, (a, b) in pairs.items():
        if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=atol):
            raise AssertionError(f"{task.name}: the fast path's {what} differs from the dense")
