"""The metrics of one run, from its trace alone (offline, live or recorded alike)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nsblab.experiments.trace import Trace

# Two speed units of 8 mm/s: slower, a wheel counts as at rest for the oscillation figure.
SIGN_DEADBAND_M_S = 0.016


def _first_time(t: np.ndarray, flags: np.ndarray) -> float | None:
    hits = np.flatnonzero(flags)
    return float(t[hits[0]]) if hits.size else None


def _finite(value: float) -> float | None:
    """JSON has no infinity: a distance that does not exist (one robot) is null."""
    return value if math.isfinite(value) else None


def _mean(values: np.ndarray) -> float:
    """The mean over the steps a task ran (NaN where a phase did not have it; NaN if never)."""
    ran = values[~np.isnan(values)]
    return (
        float(ran.mean())
        if ran.size == values.size
        else float(np.mean(ran))
        if ran.size
        else math.nan
    )


def _number(value: float) -> float | None:
    """A task's metric, null for a task that did not run (JSON has no NaN)."""
    return None if math.isnan(value) else float(value)


def pair_distances_min(points: np.ndarray) -> np.ndarray:
    """Smallest distance between two of the l points, for each step: (T, l, 2) → (T,)."""
    if points.shape[1] < 2:
        return np.full(points.shape[0], math.inf)
    gaps = np.linalg.norm(points[:, :, None, :] - points[:, None, :, :], axis=-1)
    upper = np.triu_indices(points.shape[1], k=1)
    return gaps[:, upper[0], upper[1]].min(axis=1)


def escort_rms_errors(trace: Trace) -> dict[str, float | None] | None:
    """RMS of each task's error over the samples of the mission's phase named 'escorting' (None
    if it has none or never enters it; a task that phase lacks is null)."""
    phases = [str(n) for n in trace["state_names"]]
    if "escorting" not in phases:
        return None
    escorting = trace["state"] == phases.index("escorting")
    if not escorting.any():
        return None
    errors = trace["errors"][escorting]
    names = [str(n) for n in trace["task_names"]]
    return {n: _number(np.sqrt(_mean(errors[:, k] ** 2))) for k, n in enumerate(names)}


def wheel_sign_changes_per_s(trace: Trace, deadband_m_s: float = SIGN_DEADBAND_M_S) -> float:
    """Oscillation: sign changes of each applied wheel speed per wheel per second, counting only
    samples with |w| ≥ deadband_m_s (±1-unit flicker near rest is not a swing)."""
    wheels = trace["wheel_applied"]  # (T, l, 2) m/s
    fast = np.abs(wheels) >= deadband_m_s - 1e-9
    signs = np.where(fast, np.sign(wheels), 0).reshape(len(wheels), -1)
    changes = 0
    for column in signs.T:
        moving = column[column != 0]
        changes += int(np.count_nonzero(moving[1:] != moving[:-1]))
    return changes / (signs.shape[1] * len(wheels) * float(trace["period"]))


def summarize(trace: Trace, config: dict[str, Any]) -> dict[str, Any]:
    """The run's metrics from its trace alone (so a recorded live run can be summarised too).

    Times are the first sample at which the condition holds; distances are between axle centres
    at the samples (robots move at most v_max T ≈ 1 cm between samples); speeds are the world's.
    """
    t = trace["t"]
    names = [str(n) for n in trace["task_names"]]
    errors, alpha = trace["errors"], trace["alpha"]
    done = trace["state"] == len(trace["state_names"]) - 2  # the last phase (escort: done)
    limits = trace["wheel_limits"]
    demand = trace["wheel_demand"]
    beyond = (demand < limits[None, :, 0:1] - 1e-9) | (demand > limits[None, :, 1:2] + 1e-9)
    step_us = trace["step_us"]
    centres = trace["poses"][:, :, :2]
    to_target = np.linalg.norm(centres - trace["target"][:, None, :], axis=-1)
    return {
        "entrapment_time_s": _first_time(t, trace["entrapped"]),
        "destination_reached_time_s": _first_time(t, trace["target_arrived"]),
        "done_time_s": _first_time(t, done),
        "max_robot_speed_m_s": float(trace["p_speed"].max()),
        "max_wheel_speed_m_s": float(np.abs(trace["wheel_applied"]).max()),
        "max_command_speed_m_s": float(np.linalg.norm(trace["p_velocity"], axis=-1).max()),
        "max_wheel_demand_m_s": float(np.abs(demand).max()),
        "saturated_fraction": float(beyond.any(axis=(1, 2)).mean()),
        "min_robot_distance_m": _finite(float(pair_distances_min(centres).min())),
        "min_target_distance_m": float(to_target.min()),
        "final_errors": {n: _number(errors[-1, k]) for k, n in enumerate(names)},
        "rms_errors": {n: _number(np.sqrt(_mean(errors[:, k] ** 2))) for k, n in enumerate(names)},
        "escort_rms_errors": escort_rms_errors(trace),
        "wheel_sign_changes_per_s": wheel_sign_changes_per_s(trace),
        "alpha_mean": {n: _number(_mean(alpha[:, k])) for k, n in enumerate(names)},
        "scaled_fraction": {n: float((alpha[:, k] < 1 - 1e-9).mean()) for k, n in enumerate(names)},
        "beta_min": float(trace["beta"].min()),
        "controller_step_us": {
            "median": float(np.median(step_us)),
            "p99": float(np.percentile(step_us, 99)),
        },
        "steps": len(t),
        "simulated_s": float(len(t) * trace["period"]),
        "config": config,
    }
