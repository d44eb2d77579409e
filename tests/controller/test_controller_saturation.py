"""Property tests of the saturation rules (hypothesis) and the paper's remark on eq. (10)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from nsblab.controller.saturation import (
    largest_scale,
    operational_beta,
    sequential_norm_scaling,
    sequential_scaling,
    uniform_scaling,
    worst_case_scaling,
)

TOL = 1e-12
speeds = st.floats(-2.0, 2.0, allow_nan=False, allow_subnormal=False)
limits = st.floats(1e-3, 1.0, allow_nan=False)


@st.composite
def problems(draw, zero_inside: bool = True):
    """(q, lower, upper): per-task commands and per-component, possibly asymmetric, bounds."""
    n_tasks = draw(st.integers(1, 5))
    n = draw(st.integers(1, 8))
    q = draw(arrays(float, (n_tasks, n), elements=speeds))
    if draw(st.booleans()):  # exercise exact zeros: tasks that leave components alone
        q[draw(arrays(bool, q.shape))] = 0.0
    upper = draw(arrays(float, n, elements=limits))
    lower = -draw(arrays(float, n, elements=limits))
    if not zero_inside:
        shift = draw(arrays(float, n, elements=st.floats(-1.5, 1.5)))
        lower, upper = lower + shift, upper + shift
    return q, lower, upper


def inside(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    scale = max(1.0, np.abs(lower).max(), np.abs(upper).max())
    return bool(np.all(x >= lower - TOL * scale) and np.all(x <= upper + TOL * scale))


def reference_largest_scale(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """max α ∈ (0, 1] with α q in a box that contains 0, written independently."""
    ratios = [upper[j] / q[j] if q[j] > 0 else lower[j] / q[j] for j in range(q.size) if q[j]]
    return min([1.0, *ratios])


@settings(max_examples=150, deadline=None)
@given(problems())
def test_sequential_respects_bounds_and_every_partial_sum(problem) -> None:
    q, lower, upper = problem
    alpha = sequential_scaling(q, lower, upper)
    assert alpha.shape == (q.shape[0],)
    assert np.all((alpha == 0.0) | ((alpha > 0.0) & (alpha <= 1.0)))
    for k in range(1, q.shape[0] + 1):  # after every task, not only at the end
        assert inside(alpha[:k] @ q[:k], lower, upper)


@settings(max_examples=150, deadline=None)
@given(problems())
def test_sequential_first_factor_is_the_largest_feasible_scale(problem) -> None:
    q, lower, upper = problem
    alpha = sequential_scaling(q, lower, upper)
    expected = reference_largest_scale(q[0], lower, upper)
    assert alpha[0] == pytest.approx(expected, rel=1e-12)
    if alpha[0] < 1.0:  # any larger scale leaves the box
        assert not inside(alpha[0] * (1 + 1e-6) * q[0], lower, upper)


@settings(max_examples=150, deadline=None)
@given(problems())
def test_sequential_zero_only_when_no_scale_fits(problem) -> None:
    """ᾱ_k = 0 for a non-zero command means some component had no room left in its direction;
    ᾱ_k < 1 means a component of the residual box binds."""
    q, lower, upper = problem
    alpha = sequential_scaling(q, lower, upper)
    lo, hi = lower.copy(), upper.copy()
    for k in range(q.shape[0]):
        row = q[k]
        if alpha[k] == 0.0 and np.any(row):
            blocked = ((row > 0) & (hi <= TOL)) | ((row < 0) & (lo >= -TOL))
            assert blocked.any()
        elif 0.0 < alpha[k] < 1.0:
            used = alpha[k] * row
            binding = np.isclose(used, hi, rtol=1e-9, atol=1e-15) | np.isclose(
                used, lo, rtol=1e-9, atol=1e-15
            )
            assert binding.any()
        lo -= alpha[k] * row
        hi -= alpha[k] * row


@settings(max_examples=120, deadline=None)
@given(problems(zero_inside=False))
def test_sequential_handles_boxes_that_exclude_zero(problem) -> None:
    q, lower, upper = problem
    assume(np.all(lower <= upper))
    alpha = sequential_scaling(q, lower, upper)
    assert np.all((alpha >= 0) & (alpha <= 1))
    if alpha[0] > 0:
        assert inside(alpha[0] * q[0], lower, upper)
    a = largest_scale(q[0], lower, upper)
    assert a == alpha[0]
    if a == 0.0:  # no α in (0, 1] fits: no candidate of a fine grid is inside the box
        for candidate in np.linspace(1e-6, 1.0, 200):
            x = candidate * q[0]
            assert not (np.all(x >= lower) and np.all(x <= upper))


@settings(max_examples=120, deadline=None)
@given(
    st.lists(st.integers(1, 8), min_size=3, max_size=3),
    st.integers(0, 3),
    st.integers(1, 4),
    st.integers(-4, 4),
)
def test_infeasible_task_gets_zero_while_a_later_task_still_acts(
    bounds: list[int], j: int, push: int, other: int
) -> None:
    """The paper's remark after eq. (10): ᾱ_i = 0 and ᾱ_j > 0 with j > i can happen.

    Task 1 uses all of component 0's upward room exactly (dyadic numbers, no rounding), task 2
    needs more of it and gets 0, task 3 leaves component 0 alone and acts.
    """
    upper = np.array([*bounds, 2.0], dtype=float)
    lower = -upper
    q = np.zeros((3, 4))
    q[0, 0] = 2 * upper[0]  # ᾱ_1 = 1/2 saturates component 0 at its upper bound
    q[1, 0] = push
    q[1, 1 + j % 3] = 1.0
    q[2, 1 + j % 3] = other or 1
    alpha = sequential_scaling(q, lower, upper)
    assert alpha[0] == 0.5
    assert alpha[1] == 0.0
    assert alpha[2] > 0.0
    assert inside(alpha @ q, lower, upper)


@settings(max_examples=150, deadline=None)
@given(problems())
def test_uniform_is_one_feasible_factor(problem) -> None:
    q, lower, upper = problem
    alpha = uniform_scaling(q, lower, upper)
    assert (np.all(alpha == alpha[0]) and 0 < alpha[0] <= 1) or not np.any(q.sum(0))
    assert inside(alpha @ q, lower, upper)
    if alpha[0] < 1:
        assert not inside(alpha[0] * (1 + 1e-6) * q.sum(0), lower, upper)


@settings(max_examples=150, deadline=None)
@given(problems())
def test_worst_case_is_feasible_and_never_less_conservative_on_task_one(problem) -> None:
    q, lower, upper = problem
    alpha = worst_case_scaling(q, lower, upper)
    assert np.all((alpha >= 0) & (alpha <= 1))
    assert inside(alpha @ q, lower, upper)
    assert alpha[0] <= sequential_scaling(q, lower, upper)[0] + 1e-12


def test_worst_case_follows_the_infinity_norm_capacity() -> None:
    lower, upper = np.array([-1.0, -2.0]), np.array([3.0, 1.0])  # one capacity: 1
    q = np.array([[0.5, 0.0], [0.0, 1.0], [0.25, 0.0]])
    np.testing.assert_allclose(worst_case_scaling(q, lower, upper), [1.0, 0.5, 0.0])
    # the sequential rule sees that the components are independent
    np.testing.assert_allclose(sequential_scaling(q, lower, upper), [1.0, 1.0, 1.0])


@st.composite
def velocity_problems(draw):
    n_tasks = draw(st.integers(1, 5))
    robots = draw(st.integers(1, 6))
    v = draw(arrays(float, (n_tasks, robots, 2), elements=st.floats(-0.5, 0.5)))
    v_max = draw(arrays(float, robots, elements=st.floats(0.01, 0.3)))
    return v, v_max


@settings(max_examples=150, deadline=None)
@given(velocity_problems())
def test_sequential_norm_bounds_every_robot_exactly(problem) -> None:
    v, v_max = problem
    alpha = sequential_norm_scaling(v, v_max)
    assert np.all((alpha == 0.0) | ((alpha > 0.0) & (alpha <= 1.0)))
    for k in range(1, v.shape[0] + 1):
        speed = np.linalg.norm(np.tensordot(alpha[:k], v[:k], axes=1), axis=1)
        assert np.all(speed <= v_max * (1 + 1e-9))
    first = np.linalg.norm(v[0], axis=1)
    expected = np.min(np.append(v_max[first > 0] / first[first > 0], 1.0))
    assert alpha[0] == pytest.approx(expected, rel=1e-9)


@settings(max_examples=120, deadline=None)
@given(velocity_problems(), st.data())
def test_sequential_norm_with_a_box_respects_both(problem, data) -> None:
    v, v_max = problem
    q = v.reshape(v.shape[0], -1) * data.draw(st.floats(0.5, 2.0))
    upper = data.draw(arrays(float, q.shape[1], elements=limits))
    lower = -data.draw(arrays(float, q.shape[1], elements=limits))
    alpha = sequential_norm_scaling(v, v_max, q, lower, upper)
    assert inside(alpha @ q, lower, upper)
    speed = np.linalg.norm(np.tensordot(alpha, v, axes=1), axis=1)
    assert np.all(speed <= v_max * (1 + 1e-9))


@settings(max_examples=120, deadline=None)
@given(velocity_problems())
def test_beta_turns_the_box_into_the_euclidean_bound(problem) -> None:
    v, v_max = problem
    q = v.reshape(v.shape[0], -1)
    bound = np.repeat(v_max, 2)
    alpha = sequential_scaling(q, -bound, bound)
    total = np.tensordot(alpha, v, axes=1)
    beta = operational_beta(total, v_max)
    assert 1 / np.sqrt(2) - 1e-12 <= beta <= 1.0
    assert np.all(np.linalg.norm(beta * total, axis=1) <= v_max * (1 + 1e-12))


def test_bad_shapes_and_non_finite_commands_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"shape|must be"):
        sequential_scaling(np.zeros(3), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        sequential_scaling(np.array([[np.nan]]), -np.ones(1), np.ones(1))
