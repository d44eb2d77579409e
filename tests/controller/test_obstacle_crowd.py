"""Issue 20 item 9: a rendezvous phase after the paper lab's entrapment, with the top-priority
obstacle avoidance (d = 0.20 m) above a rendezvous at a point — the phase docs/tasks.md shows
("Obstacle avoidance at the top of the hierarchy"), read from the page. Offline, the whole phase.

With ``obstacles: all`` (a row for every obstacle within d) the inequality σ ≥ d holds within
TOLERANCE_M over the whole phase; with the paper's one row per robot (``nearest``) a crowd at
one point stays ~9 cm inside d — the limitation docs/tasks.md explains. The first test also
fails without the kept rows settled to a fixed point (``nsb._settle``): 5.3 cm measured."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml

import nsblab

TOLERANCE_M = 0.012  # measured 9.8 mm (the robots closing in at the start; 3 mm at the end)
GUIDE = Path(__file__).resolve().parents[2] / "docs" / "tasks.md"


def guide_section() -> str:
    text = GUIDE.read_text(encoding="utf-8")
    return text.split("## Obstacle avoidance at the top of the hierarchy", 1)[1]


def guide_phase(obstacles: str) -> dict:
    """The guide's rendezvous phase, with its obstacle rule set to ``obstacles``."""
    block = re.search(r"```yaml\n(.*?)```", guide_section(), flags=re.S)
    assert block is not None
    (phase,) = yaml.safe_load(block.group(1))
    assert phase["tasks"][0]["obstacles"] == "all"
    phase["tasks"][0]["obstacles"] = obstacles
    return phase


def mission(obstacles: str) -> dict:
    return {
        "target_start": {"x": 0.80, "y": 1.10},
        "duration_s": 30,
        "phases": [
            {"name": "entrapping", "target": "still", "until": "entrapped"},
            guide_phase(obstacles),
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


def test_the_guide_states_this_tolerance() -> None:
    assert f"≤ {TOLERANCE_M * 1e3:.0f} mm over its 20 s" in guide_section()


def test_every_obstacle_within_d_keeps_the_crowd_apart() -> None:
    assert worst_violation("all") <= TOLERANCE_M


def test_one_row_per_robot_lets_a_crowd_inside_d() -> None:
    assert worst_violation("nearest") > 0.03
