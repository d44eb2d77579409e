"""The controller node and a user task of the wrong shape (issue 20): refused at start when the
start poses show it; when only a later formation does, the mission stops, every robot gets zero
commands and the reason is in the mission replies, and the node goes on answering."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
import yaml

from nsblab.bus import PoseSet
from nsblab.config import Lab, load_config
from nsblab.controller.node import ControllerNode
from nsblab.controller.tasks.base import TaskShapeError
from tests.controller.test_controller_node import Rig, wait_for

# Right for the paper's six robots, wrong for any other team size: J is always (1, 12).
FIXED_WIDTH_TASK = """
import numpy as np
from nsblab.config.tasks import TaskParams
from nsblab.controller.tasks import Formation, Task


class SixWide(Task):
    class Params(TaskParams):
        pass

    def value(self, f: Formation) -> np.ndarray:
        return np.zeros(1)

    def jacobian(self, f: Formation) -> np.ndarray:
        return np.zeros((1, {width}))
"""


def lab_with_task(folder: Path, width: int) -> Lab:
    (folder / "six_wide.py").write_text(FIXED_WIDTH_TASK.format(width=width), encoding="utf-8")
    lab_file = folder / "lab.yaml"
    data = {
        "base": "paper",
        "lab": f"t{uuid.uuid4().hex[:10]}",
        "zenoh": {},
        "controller": {"tasks": [{"type": "obstacle_avoidance"}, {"type": "six_wide.py:SixWide"}]},
        "mission": {"phases": None, "start_moving": "immediately"},
    }
    lab_file.write_text(yaml.safe_dump(data), encoding="utf-8")
    return load_config(lab_file)


def test_a_task_wrong_at_the_start_poses_stops_the_node_from_starting(tmp_path: Path) -> None:
    lab = lab_with_task(tmp_path, width=10)
    with pytest.raises(TaskShapeError, match=r"jacobian\(\) returned shape \(1, 10\), expected"):
        ControllerNode(lab, bus=None)  # type: ignore[arg-type]  (refused before the bus is used)


def test_a_task_wrong_later_stops_the_mission_and_the_robots(tmp_path: Path) -> None:
    rig = Rig(lab_with_task(tmp_path, width=12))
    try:
        node = rig.controller()
        assert rig.ask("start").accepted
        assert rig.cycle().mission == "escorting"
        seq = rig.feed(moved={6: (5.0, 5.0)})  # robot 6 leaves the arena: five robots, 2l = 10
        assert all(c.left == 0 and c.right == 0 for c in rig.commands_for(seq))
        reply = wait_for(lambda: (r := rig.ask("state")).state == "stopped" and r)
        assert reply, rig.ask("state")
        expected = "task 'SixWide' (class SixWide in six_wide.py): jacobian() returned shape "
        assert reply.detail.startswith(expected + "(1, 12), expected (1, 10)"), reply.detail
        later = rig.feed()  # the node goes on answering, every robot held
        assert all(c.left == 0 and c.right == 0 for c in rig.commands_for(later))
        assert node.bus.stats.handler_errors[PoseSet.KIND] == 0  # handled, not a failing handler
    finally:
        rig.close()
