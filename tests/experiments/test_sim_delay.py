"""Issue 12's offline evidence: the escort with an actuation delay, with and without prediction.

Deterministic runs (the paper's start poses, no noise), so the goal figures are asserted: at
140 ms with prediction, entrapment within 5 % and the escort's RMS task errors within 10 % of the
zero-delay run; without compensation the loop degrades visibly at 350 ms; ‖v_P‖ ≤ v_max in every
run. Delay 0 is pinned to the trace the simulator produced before delays were in seconds.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.controller.controller import Controller
from nsblab.controller.mission import Mission
from nsblab.experiments import offline
from nsblab.experiments.compare import goal_lines, worst_escort_change
from nsblab.experiments.trace import Trace

# sha256 of the 12 s paper-start trace (every key but the timings), made by the simulator of
# commit 4144c23, before this change.
ZERO_DELAY_TRACE = "5c9fd8a537bb7e1424ae58a4b035765a8f920d521d957b26788f6f678432d438"


def trace_hash(trace: Trace) -> str:
    digest = hashlib.sha256()
    for key in sorted(trace):
        if key != "step_us":
            digest.update(key.encode())
            digest.update(np.ascontiguousarray(trace[key]).tobytes())
    return digest.hexdigest()


def test_delay_zero_is_bit_identical_to_before():
    setup = offline.prepare(load_config("paper"), duration_s=12.0)
    assert trace_hash(offline.simulate(setup).trace) == ZERO_DELAY_TRACE
    both = offline.simulate(setup.with_delay(0.0, "none")).trace
    assert trace_hash(both) == ZERO_DELAY_TRACE  # at 0 s there is nothing to compensate


@pytest.fixture(scope="module")
def delay_runs():
    setup = offline.prepare(load_config("paper"), duration_s=40.0)  # 30 s of escort
    runs = [
        (delay, compensation, offline.simulate(setup.with_delay(delay, compensation)).summary)
        for delay, compensation in [
            (0.0, "none"),
            *((d, c) for d in (0.14, 0.35) for c in ("none", "predict")),
        ]
    ]
    return {(d, c): s for d, c, s in runs}, runs


def _entrapment_change(runs, delay, compensation) -> float:
    reference = runs[(0.0, "none")]["entrapment_time_s"]
    return runs[(delay, compensation)]["entrapment_time_s"] / reference - 1


@pytest.mark.slow
def test_prediction_meets_the_goal_at_140ms(delay_runs):
    runs, listed = delay_runs
    assert abs(_entrapment_change(runs, 0.14, "predict")) <= 0.05
    assert worst_escort_change(runs[(0.14, "predict")], runs[(0.0, "none")]) <= 0.10
    assert all("✓" in line for line in goal_lines(listed))


@pytest.mark.slow
def test_without_compensation_a_long_delay_degrades_visibly(delay_runs):
    runs, _ = delay_runs
    assert _entrapment_change(runs, 0.35, "none") > 0.10
    assert abs(_entrapment_change(runs, 0.35, "predict")) <= 0.05
    none_swings = runs[(0.35, "none")]["wheel_sign_changes_per_s"]
    assert none_swings > 1.5 * runs[(0.35, "predict")]["wheel_sign_changes_per_s"]


@pytest.mark.slow
def test_speed_bound_holds_with_delay(delay_runs):
    runs, _ = delay_runs
    for summary in runs.values():
        assert summary["max_robot_speed_m_s"] <= summary["config"]["v_max_m_s"] + 1e-9


def test_a_mission_with_phases_runs_delayed_and_predicted():
    """Each phase's hierarchy runs on the predicted state; the trace's errors are those of the
    measured state for that phase's tasks (NaN for the union's others), as telemetry reports."""
    phases = [
        {
            "name": "gather",
            "target": "still",
            "tasks": [{"type": "obstacle_avoidance"}, {"type": "centroid"}],
            "until": {"timeout_s": 2},
        },
        {"name": "escort", "target": "route", "until": "never"},
    ]
    lab = load_config("paper", overrides={"mission": {"phases": phases, "on_move": None}})
    setup = offline.prepare(lab, duration_s=5.0).with_delay(0.14, "predict")
    trace = offline.simulate(setup).trace
    names = [str(n) for n in trace["task_names"]]
    visited = [str(trace["state_names"][s]) for s in np.unique(trace["state"])]
    assert visited == ["gather", "escort"]
    phase_names = [p.name for p in lab.mission.phase_list()]
    controller = Controller(lab, mission=Mission(lab))
    for k in range(0, len(trace["t"]), 7):
        phase = phase_names.index(str(trace["state_names"][trace["state"][k]]))
        errors = controller.task_errors(
            trace["poses"][k], trace["target"][k], trace["target_velocity"][k], phase=phase
        )
        expected = [errors.get(name, np.nan) for name in names]
        np.testing.assert_array_equal(trace["errors"][k], expected)
    gathering = trace["state"] == list(trace["state_names"]).index("gather")
    assert np.isnan(trace["errors"][gathering, names.index("polygon")]).all()
    unpredicted = offline.simulate(setup.with_delay(0.14, "none")).trace
    assert not np.array_equal(trace["wheel_cmd"], unpredicted["wheel_cmd"])
