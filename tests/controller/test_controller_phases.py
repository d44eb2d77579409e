"""One task hierarchy per mission phase: ``Controller(lab, mission=…)`` and ``step(phase=k)``."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from pydantic import TypeAdapter

from nsblab.config.tasks import TaskConfig
from nsblab.controller.controller import Controller

ENTRIES = TypeAdapter(list[TaskConfig])


def phases(*hierarchies: list[dict] | None) -> SimpleNamespace:
    return SimpleNamespace(
        phases=[
            SimpleNamespace(tasks=None if h is None else ENTRIES.validate_python(h))
            for h in hierarchies
        ]
    )


@pytest.fixture()
def start_poses(paper_lab) -> np.ndarray:
    return np.array([[r.start.x, r.start.y, r.start.theta] for r in paper_lab.robots])


def test_each_phase_runs_its_own_hierarchy(paper_lab, start_poses) -> None:
    mission = phases(
        None,
        [{"type": "obstacle_avoidance"}, {"type": "centroid"}],
        [{"type": "obstacle_avoidance"}, {"type": "centroid"}],
    )
    ctrl = Controller(paper_lab, mission=mission)
    default = Controller(paper_lab)
    assert ctrl.phase_count == 3
    assert ctrl.tasks_of(1) is ctrl.tasks_of(2)  # equal hierarchies are built once
    assert ctrl.task_names == default.task_names  # the union, in order of first appearance
    assert ctrl.phase_task_names(1) == ["obstacle_avoidance", "centroid"]
    target = np.array([0.8, 1.1])
    first = ctrl.step(start_poses, target, phase=0)
    np.testing.assert_array_equal(
        first.wheel_speeds, default.step(start_poses, target).wheel_speeds
    )
    second = ctrl.step(start_poses, target, phase=1)
    assert second.task_names == ["obstacle_avoidance", "centroid"]
    assert set(second.errors) == {"obstacle_avoidance", "centroid"}
    assert second.task_velocities.shape[0] == 2


def test_a_phase_the_mission_does_not_have_is_refused(paper_lab, start_poses) -> None:
    ctrl = Controller(paper_lab, mission=phases(None))
    with pytest.raises(ValueError, match="no phase 3; the mission has 1"):
        ctrl.step(start_poses, np.array([0.8, 1.1]), phase=3)


def test_task_errors_are_the_phase_steps_errors(paper_lab, start_poses) -> None:
    """What telemetry reports for the measured state under compensation: the phase's tasks."""
    ctrl = Controller(paper_lab, mission=phases(None, [{"type": "centroid"}]))
    target, velocity = np.array([0.8, 1.1]), np.array([0.01, 0.0])
    for phase in (0, 1):
        out = ctrl.step(start_poses, target, velocity, phase=phase)
        assert ctrl.task_errors(start_poses, target, velocity, phase=phase) == out.errors
    assert list(ctrl.task_errors(start_poses, target, velocity, phase=1)) == ["centroid"]
