"""Issue 20 item 9: a rendezvous phase after the paper lab's entrapment, with the top-priority
obstacle avoidance (d = 0.20 m) above a rendezvous at a point. Offline, the whole phase.

With ``obstacles: all`` (a row for every obstacle within d) the inequality σ ≥ d holds within
TOLERANCE_M over the whole phase; with the paper's one row per robot (``nearest``) a crowd at
one point stays ~5–10 cm inside d — the limitation docs/tasks.md explains."""

from __future__ import annotations

import numpy as np

import nsblab

TOLERANCE_M = 0.012  # measured 9.8 mm (the entry transient; 3 mm at the end)


def mission(obstacles: str) -> dict:
    return {
        "target_start": {"x": 0.80, "y": 1.10},
        "duration_s": 30,
        "phases": [
            {"name": "entrapping", "target": "still", "until": "entrapped"},
            {
                "name": "meet",
                "tasks": [
                    {
                        "type": "obstacle_avoidance",
                        "gain": 1.0,
                        "safety_distance_m": 0.20,
                        "obstacles": obstacles,
                    },
                    {"type": "rendezvous", "gain": 1.0, "at": {"x": 0.80, "y": 0.75}},
                ],
                "until": {"timeout_s": 20},
            },
            {"name": "done", "until": "never"},
        ],
    }


def worst_violation(obstacles: str) -> float:
    """max over the meet phase of max_i (d − σ_i) (m), from the trace's errors."""
    trace = nsblab.Experiment("paper").run(mission(obstacles), where="offline").trace
    meet = trace["state"] == [str(s) for s in trace["state_names"]].index("meet")
    column = [str(n) for n in trace["task_names"]].index("obstacle_avoidance")
    assert meet.sum() > 250  # the phase ran its 20 s
    return float(np.nanmax(trace["errors"][meet, column]))


def test_every_obstacle_within_d_keeps_the_crowd_apart() -> None:
    assert worst_violation("all") <= TOLERANCE_M


def test_one_row_per_robot_lets_a_crowd_inside_d() -> None:
    assert worst_violation("nearest") > 0.03
