"""Saturation management: scale factors ᾱ_k for the per-task commands (paper §III).

Every strategy is a pure function of the per-task commands q (shape (n_tasks, n), row k is q*_k,
highest priority first) and the bounds, and returns ᾱ (shape (n_tasks,)); the command sent is
q_tot = Σ_k ᾱ_k q*_k. The components are the x, y velocities of every robot's point P
(operational space, bounds ±v_max) or the wheel rim speeds (actuator space, per-wheel limits that
may be asymmetric); the units are those of q (m/s).

* ``sequential`` — the paper's rule, eq. (10): with c_1 = [lower, upper],
  ᾱ_k = max{α ∈ (0, 1] : α q*_k ∈ c_k}, or 0 when no α in (0, 1] fits, and
  c_{k+1} = c_k − ᾱ_k q*_k. A task that cannot fit gets 0 and a later one may still act.
* ``uniform`` — one factor for the whole sum: ᾱ_k = max{α ∈ (0, 1] : α Σ q*_k ∈ c_1}.
* ``worst_case`` — the earlier rule of [12]/[8], as we read it: one symmetric capacity
  κ_1 = min_j min(−lower_j, upper_j) for all actuators; ᾱ_k = min(1, κ_k / ‖q*_k‖_∞) and
  κ_{k+1} = κ_k − ᾱ_k ‖q*_k‖_∞, i.e. each task is assumed to use its infinity norm on every
  actuator. Always feasible, often over-conservative (the paper's shortcomings 1–3). In a mixed
  team κ_1 is the smallest capacity of any robot's wheels, as the paper defines it; the other
  methods bound every component by its own robot's limit.
* ``none`` — ᾱ_k = 1; the hardware then clips every wheel on its own.
* ``sequential_norm`` — the sequential rule on each robot's exact Euclidean speed bound
  ‖r_i + α q*_{k,i}‖ ≤ v_i,max (r_i the command already granted to robot i): a quadratic in α
  per robot, solved in closed form; optionally intersected with a box (actuator space).

Float rounding: a residual bound within ``RESIDUAL_TOL`` (relative to the largest bound) of zero
is snapped to zero, so an exhausted component stays exhausted (ᾱ = 0 for a task that needs it,
not 1e-9) and rounding never pushes 0 outside the residual box.

``operational_beta`` is eq. (11)'s β = min(1, min_i v_i,max/‖v_i‖), which turns the per-component
box of operational space into the Euclidean bound of every robot.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from nsblab.config.schema import SATURATION_METHODS, SATURATION_SPACES
from nsblab.errors import UserError

RESIDUAL_TOL = 1e-12


def check_method(method: str) -> str:
    if method not in SATURATION_METHODS:
        raise UserError(
            f"unknown saturation method {method!r}; valid methods: {', '.join(SATURATION_METHODS)}"
        )
    return method


def check_space(space: str) -> str:
    if space not in SATURATION_SPACES:
        raise UserError(
            f"unknown saturation space {space!r}; valid spaces: {', '.join(SATURATION_SPACES)}"
        )
    return space


def _commands(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, ...]:
    q = np.asarray(q, dtype=float)
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    if q.ndim != 2 or lower.shape != (q.shape[1],) or upper.shape != (q.shape[1],):
        raise ValueError(
            f"q must be (n_tasks, n) and the bounds (n,): got q {q.shape}, lower {lower.shape}, "
            f"upper {upper.shape}"
        )
    if not (np.isfinite(q).all() and np.isfinite(lower).all() and np.isfinite(upper).all()):
        raise ValueError("saturation inputs must be finite")
    return q, lower, upper


def box_interval(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[float, float]:
    """The interval [a, b] of α ≥ 0 with lower ≤ α q ≤ upper component-wise (a > b: empty)."""
    positive = q > 0
    negative = q < 0
    zero = ~(positive | negative)
    if np.any(zero & ((lower > 0) | (upper < 0))):
        return 1.0, 0.0  # a component that cannot move is outside its bounds
    safe = np.where(zero, 1.0, q)
    with np.errstate(over="ignore"):  # a tiny command gives an infinite, correct, ratio
        lo_ratio = lower / safe
        hi_ratio = upper / safe
    start = np.where(positive, lo_ratio, np.where(negative, hi_ratio, -np.inf))
    stop = np.where(positive, hi_ratio, np.where(negative, lo_ratio, np.inf))
    return max(0.0, float(start.max(initial=-np.inf))), float(stop.min(initial=np.inf))


def largest_scale(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """max{α ∈ (0, 1] : lower ≤ α q ≤ upper}, or 0 when the set is empty."""
    start, stop = box_interval(q, lower, upper)
    return _pick(start, stop)


def _pick(start: float, stop: float) -> float:
    stop = min(stop, 1.0)
    return stop if stop > 0.0 and stop >= start else 0.0


def no_scaling(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """ᾱ_k = 1 for every task: the raw NSB sum (eq. (4)), left for the hardware to clip."""
    q, _, _ = _commands(q, lower, upper)
    return np.ones(q.shape[0])


def uniform_scaling(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """One factor for the summed command: ᾱ_k = max{α ∈ (0, 1] : α Σ_k q*_k within bounds}."""
    q, lower, upper = _commands(q, lower, upper)
    return np.full(q.shape[0], largest_scale(q.sum(axis=0), lower, upper))


def worst_case_scaling(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The infinity-norm rule of [12]/[8] with one symmetric capacity (see the module doc)."""
    q, lower, upper = _commands(q, lower, upper)
    capacity = max(0.0, float(min(np.min(-lower, initial=np.inf), np.min(upper, initial=np.inf))))
    tol = RESIDUAL_TOL * _scale(lower, upper)
    alpha = np.zeros(q.shape[0])
    for k, row in enumerate(q):
        peak = float(np.max(np.abs(row), initial=0.0))
        if peak == 0.0:
            alpha[k] = 1.0
        elif capacity > 0.0:
            alpha[k] = min(1.0, capacity / peak)
            capacity -= alpha[k] * peak
            capacity = 0.0 if capacity <= tol else capacity
    return alpha


def sequential_scaling(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The paper's rule, eq. (10): ᾱ_k = max{α ∈ (0,1] : α q*_k ∈ [c_lo_k, c_hi_k]}, else 0.

    q: (n_tasks, n) per-task commands, highest priority first; lower, upper: (n,) bounds of
    every component (any units, lower ≤ upper expected; a box that excludes 0 is allowed and
    simply makes more tasks infeasible). The residual box after task k is c_k − ᾱ_k q*_k.
    Returns ᾱ, shape (n_tasks,), each 0 or in (0, 1].
    """
    q, lower, upper = _commands(q, lower, upper)
    lo, hi = lower.copy(), upper.copy()
    if lower.size and lower.max() <= 0.0 <= upper.min():
        tol = RESIDUAL_TOL * max(-float(lower.min()), float(upper.max()))
        return _sequential_around_zero(q, lo, hi, tol)
    tol = RESIDUAL_TOL * _scale(lower, upper)
    alpha = np.zeros(q.shape[0])
    for k, row in enumerate(q):
        a = largest_scale(row, lo, hi)
        if a > 0.0:
            alpha[k] = a
            _shrink(lo, hi, a * row, tol)
    return alpha


def _sequential_around_zero(
    q: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float
) -> np.ndarray:
    """Eq. (10) for a box around 0, which stays around 0 (every granted command fits): only each
    moving component's room in its own direction binds, ᾱ_k = min(1, min_j room_j / q_kj)."""
    up = q > 0.0
    moving = q != 0.0
    safe = np.where(moving, q, 1.0)
    alpha = np.zeros(q.shape[0])
    for k in range(q.shape[0]):
        with np.errstate(over="ignore"):  # a tiny command gives an infinite, correct, ratio
            ratio = np.where(up[k], hi, lo) / safe[k]
        a = min(1.0, float(ratio[moving[k]].min(initial=np.inf)))
        if a > 0.0:
            alpha[k] = a
            used = a * q[k]
            lo -= used
            hi -= used
            lo[lo >= -tol] = 0.0  # exhausted stays exhausted; rounding never excludes 0
            hi[hi <= tol] = 0.0
    return alpha


def _scale(lower: np.ndarray, upper: np.ndarray) -> float:
    return float(max(np.max(np.abs(lower), initial=0.0), np.max(np.abs(upper), initial=0.0)))


def _shrink(lo: np.ndarray, hi: np.ndarray, used: np.ndarray, tol: float) -> None:
    """c_{k+1} = c_k − ᾱ_k q*_k in place, residuals within tol of zero snapped to zero."""
    lo -= used
    hi -= used
    lo[np.abs(lo) <= tol] = 0.0
    hi[np.abs(hi) <= tol] = 0.0
    # (a bound crossing 0 by more than tol is a box that never contained 0: left as it is)


def disc_interval(r: np.ndarray, q: np.ndarray, radius: np.ndarray) -> tuple[float, float]:
    """The interval [a, b] of α ≥ 0 with ‖r_i + α q_i‖ ≤ radius_i for every row i (a > b: empty).

    Per row, with q scaled to q̂ = q/s (s = max|q_i|, so tiny or huge commands neither underflow
    nor overflow) and β = s α: ‖q̂‖² β² + 2 (r·q̂) β + ‖r‖² − ρ² ≤ 0, whose roots are taken in the
    cancellation-free form t = −(b + sign(b)√D), β = t/a and c/t.
    """
    scale = np.abs(q).max(axis=1)
    c = (r * r).sum(axis=1) - radius * radius
    c[np.abs(c) <= RESIDUAL_TOL * radius * radius] = 0.0  # on the rim, not outside by rounding
    still = scale == 0.0
    if np.any(still & (c > 0.0)):
        return 1.0, 0.0  # a robot outside its disc that this task does not move
    moving = ~still
    scale, c = scale[moving], c[moving]
    unit = q[moving] / scale[:, None]
    a = (unit * unit).sum(axis=1)  # in [1, 2]
    b = (r[moving] * unit).sum(axis=1)
    disc = np.maximum(b * b - a * c, 0.0) if np.all(c <= 0.0) else b * b - a * c
    if np.any(disc < 0.0):
        return 1.0, 0.0
    t = -(b + np.copysign(np.sqrt(disc), b))
    nonzero = t != 0.0  # t = 0 only for a double root at 0 (r on the rim, q tangent)
    safe_t = np.where(nonzero, t, 1.0)
    with np.errstate(over="ignore"):
        r1 = np.where(nonzero, t / a, 0.0) / scale
        r2 = np.where(nonzero, c / safe_t, 0.0) / scale
    start = np.minimum(r1, r2)
    stop = np.maximum(r1, r2)
    return max(0.0, float(start.max(initial=-np.inf))), float(stop.min(initial=np.inf))


def sequential_norm_scaling(
    v: np.ndarray,
    v_max: np.ndarray,
    q: np.ndarray | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> np.ndarray:
    """Sequential scaling on every robot's exact Euclidean speed bound, optionally with a box.

    v: (n_tasks, l, 2) per-task velocities of the robots' points P (m/s); v_max: (l,) bounds.
    ᾱ_k = max{α ∈ (0, 1] : ‖r_i + α v_{k,i}‖ ≤ v_max,i ∀i} (and, when q/lower/upper are given,
    also α q_k inside the residual box), else 0; r_i accumulates ᾱ_k v_{k,i}.
    """
    v = np.asarray(v, dtype=float)
    v_max = np.asarray(v_max, dtype=float)
    if v.ndim != 3 or v.shape[2] != 2 or v_max.shape != (v.shape[1],):
        raise ValueError(f"v must be (n_tasks, l, 2) and v_max (l,): got {v.shape}, {v_max.shape}")
    if not (np.isfinite(v).all() and np.isfinite(v_max).all()):
        raise ValueError("saturation inputs must be finite")
    boxed = q is not None
    if boxed:
        q, lo, hi = _commands(q, lower, upper)
        tol = RESIDUAL_TOL * _scale(lo, hi)
        lo, hi = lo.copy(), hi.copy()
    granted = np.zeros(v.shape[1:])
    alpha = np.zeros(v.shape[0])
    for k in range(v.shape[0]):
        start, stop = disc_interval(granted, v[k], v_max)
        if boxed:
            box_start, box_stop = box_interval(q[k], lo, hi)
            start, stop = max(start, box_start), min(stop, box_stop)
        a = _pick(start, stop)
        if a > 0.0:
            alpha[k] = a
            granted += a * v[k]
            if boxed:
                _shrink(lo, hi, a * q[k], tol)
    return alpha


def operational_beta(v: np.ndarray, v_max: np.ndarray) -> float:
    """β = min(1, min_i v_i,max / ‖v_i‖), eq. (11); v (l, 2) in m/s, v_max (l,)."""
    speed = np.sqrt((v * v).sum(axis=1))
    over = speed > v_max
    if not over.any():
        return 1.0
    return float(np.min(v_max[over] / speed[over]))


BOX_STRATEGIES: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "none": no_scaling,
    "uniform": uniform_scaling,
    "worst_case": worst_case_scaling,
    "sequential": sequential_scaling,
}
