"""The controller node with an actuation delay L, on a real Zenoh bus: every command carries its
instant (capture + L), the step runs on the predicted state (or the measured one with
``compensation: none``), telemetry reports the measured state's errors, and stops act at once."""

from __future__ import annotations

import socket
import threading
import time
import uuid
from collections.abc import Iterator

import numpy as np
import pytest

from nsblab.bus import Bus, EStop, PoseSet, RobotPose, TargetEstimate, Telemetry, WheelCommand
from nsblab.config import Lab, load_config
from nsblab.controller.controller import Controller
from nsblab.controller.mission import Mission
from nsblab.controller.node import ControllerNode
from nsblab.controller.prediction import Predictor
from nsblab.sim_backend.world import start_poses

TARGET = (0.80, 1.10, 0.0, -0.02)  # x, y, vx, vy: the target moving as the mission sends it


def _lab(delay_s: float, compensation: str, mission: dict | None = None) -> Lab:
    return load_config(
        "paper",
        overrides={
            "lab": f"t{uuid.uuid4().hex[:10]}",
            "zenoh": {},
            "mission": mission or {"phases": None, "start_moving": "immediately"},
            "controller": {"actuation_delay_s": delay_s, "compensation": compensation},
        },
    )


class DelayRig:
    """Plays the vision node (pose sets with chosen stamps) against one controller node."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            rendezvous = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        self.bus = Bus(lab, "vision", listen=[rendezvous])
        self.poses = self.bus.publisher(self.bus.keys.poses, PoseSet)
        self.commands: list[WheelCommand] = []
        self.telemetry: list[Telemetry] = []
        self._lock = threading.Lock()
        self.bus.subscribe(self.bus.keys.cmd_all, WheelCommand, self._keep(self.commands))
        self.bus.subscribe(self.bus.keys.telemetry, Telemetry, self._keep(self.telemetry))
        self.node_bus = Bus(lab, "controller", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
        self.node = ControllerNode(lab, self.node_bus, autostart=True)
        self.node.start()
        assert self.poses.wait_matching(5.0)
        self.seq = 0

    def _keep(self, into: list):
        def keep(message, key: str) -> None:
            with self._lock:
                into.append(message)

        return keep

    def feed(self, stamp: float, poses: np.ndarray | None = None) -> PoseSet:
        self.seq += 1
        poses = start_poses(self.lab) if poses is None else poses
        robots = [
            RobotPose(id=r.id, x=float(p[0]), y=float(p[1]), theta=float(p[2]))
            for r, p in zip(self.lab.robots, poses, strict=True)
        ]
        x, y, vx, vy = TARGET
        pose_set = PoseSet(
            seq=self.seq,
            stamp=stamp,
            robots=robots,
            target=TargetEstimate(x=x, y=y, vx=vx, vy=vy),
        )
        self.poses.put(pose_set)
        return pose_set

    def answers(self, seq: int) -> dict[int, WheelCommand]:
        n = len(self.lab.robots)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with self._lock:
                found = {c.robot: c for c in self.commands if c.seq == seq}
            if len(found) >= n:
                return found
            time.sleep(0.005)
        raise AssertionError(f"no commands for every robot answering pose set {seq}")

    def telemetry_for(self, seq: int) -> Telemetry:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with self._lock:
                found = next((t for t in self.telemetry if t.seq == seq), None)
            if found is not None:
                return found
            time.sleep(0.005)
        raise AssertionError(f"no telemetry for pose set {seq}")

    def close(self) -> None:
        self.node_bus.close()
        self.bus.close()


@pytest.fixture
def rig_of() -> Iterator:
    rigs: list[DelayRig] = []

    def make(
        delay_s: float = 0.14, compensation: str = "predict", mission: dict | None = None
    ) -> DelayRig:
        rigs.append(DelayRig(_lab(delay_s, compensation, mission)))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def _wheels(commands: dict[int, WheelCommand], lab: Lab) -> np.ndarray:
    return np.array([[commands[r.id].left, commands[r.id].right] for r in lab.robots])


def _target() -> tuple[np.ndarray, np.ndarray]:
    return np.array(TARGET[:2]), np.array(TARGET[2:])


def test_commands_carry_apply_at_stamp_plus_L(rig_of):
    rig = rig_of(0.14)
    sent = rig.feed(time.time())
    commands = rig.answers(sent.seq)
    assert {c.apply_at for c in commands.values()} == {sent.stamp + 0.14}
    assert any(c.left or c.right for c in commands.values())


def test_zero_delay_omits_apply_at(rig_of):
    rig = rig_of(0.0)
    sent = rig.feed(time.time())
    assert all(c.apply_at is None for c in rig.answers(sent.seq).values())


def test_stale_and_estop_zeros_act_at_once(rig_of):
    rig = rig_of(0.14)
    stale = rig.feed(time.time() - 2.0)
    commands = rig.answers(stale.seq)
    assert all((c.left, c.right, c.apply_at) == (0.0, 0.0, None) for c in commands.values())
    rig.bus.put(rig.bus.keys.estop, EStop(engaged=True, by="test", stamp=time.time()))
    deadline = time.monotonic() + 5.0
    while not rig.node.estop and time.monotonic() < deadline:
        time.sleep(0.005)
    held = rig.feed(time.time())
    commands = rig.answers(held.seq)
    assert all((c.left, c.right, c.apply_at) == (0.0, 0.0, None) for c in commands.values())


def test_predict_steps_on_predicted_poses(rig_of):
    """The second pose set's step sees the robots moved by the first set's commands (in force
    from its instant on) and the target moved by its velocity over L."""
    rig = rig_of(0.14, "predict")
    lab, ids = rig.lab, [r.id for r in rig.lab.robots]
    first_stamp = time.time()
    first = rig.answers(rig.feed(first_stamp).seq)
    second_stamp = first_stamp + 0.07
    second = rig.answers(rig.feed(second_stamp).seq)
    expected_predictor = Predictor(lab)
    for robot_id, (left, right) in zip(ids, _wheels(first, lab), strict=True):
        expected_predictor.history.record(robot_id, first_stamp + 0.14, left, right)
    measured = start_poses(lab)
    predicted = expected_predictor.poses_at(measured, ids, second_stamp, second_stamp + 0.14)
    assert np.abs(predicted - measured).max() > 1e-3  # the first commands do move them
    target, velocity = _target()
    goal = Predictor.target_at(target, velocity, second_stamp, second_stamp + 0.14)
    expected = Controller(lab).step(predicted, goal, velocity, ids)
    np.testing.assert_allclose(_wheels(second, lab), expected.wheel_speeds, atol=1e-12)
    on_measured = Controller(lab).step(measured, target, velocity, ids)
    assert np.abs(_wheels(second, lab) - on_measured.wheel_speeds).max() > 0


def test_compensation_none_steps_on_measured_poses(rig_of):
    rig = rig_of(0.14, "none")
    lab, ids = rig.lab, [r.id for r in rig.lab.robots]
    stamp = time.time()
    rig.answers(rig.feed(stamp).seq)
    commands = rig.answers(rig.feed(stamp + 0.07).seq)
    target, velocity = _target()
    expected = Controller(lab).step(start_poses(lab), target, velocity, ids)
    np.testing.assert_allclose(_wheels(commands, lab), expected.wheel_speeds, atol=1e-12)
    assert {c.apply_at for c in commands.values()} == {stamp + 0.07 + 0.14}


def test_telemetry_errors_are_of_the_measured_state(rig_of):
    rig = rig_of(0.14, "predict")
    lab = rig.lab
    stamp = time.time()
    rig.answers(rig.feed(stamp).seq)
    telemetry = rig.telemetry_for(rig.feed(stamp + 0.07).seq)
    target, velocity = _target()
    errors = Controller(lab).task_errors(start_poses(lab), target, velocity)
    assert telemetry.task_errors == pytest.approx([errors[n] for n in telemetry.tasks], abs=1e-12)


def test_the_phases_hierarchy_runs_on_the_predicted_state(rig_of):
    """A phase with its own tasks: the step is that phase's on the predicted state, the commands
    carry apply_at, telemetry names the phase's tasks with the measured state's errors."""
    gather = {
        "name": "gather",
        "target": "still",
        "tasks": [{"type": "obstacle_avoidance"}, {"type": "centroid"}],
        "until": "never",
    }
    rig = rig_of(0.14, "predict", {"phases": [gather], "on_move": None})
    lab, ids = rig.lab, [r.id for r in rig.lab.robots]
    stamp = time.time()
    first = rig.answers(rig.feed(stamp).seq)
    second = rig.feed(stamp + 0.07)
    commands = rig.answers(second.seq)
    assert {c.apply_at for c in commands.values()} == {second.stamp + 0.14}
    predictor = Predictor(lab)
    for robot_id, (left, right) in zip(ids, _wheels(first, lab), strict=True):
        predictor.history.record(robot_id, stamp + 0.14, left, right)
    measured = start_poses(lab)
    predicted = predictor.poses_at(measured, ids, second.stamp, second.stamp + 0.14)
    target, velocity = _target()
    goal = Predictor.target_at(target, velocity, second.stamp, second.stamp + 0.14)
    controller = Controller(lab, mission=Mission(lab))
    expected = controller.step(predicted, goal, velocity, ids, phase=0)
    np.testing.assert_allclose(_wheels(commands, lab), expected.wheel_speeds, atol=1e-12)
    telemetry = rig.telemetry_for(second.seq)
    assert (telemetry.mission, telemetry.tasks) == ("gather", ["obstacle_avoidance", "centroid"])
    errors = controller.task_errors(measured, target, velocity, ids, phase=0)
    assert telemetry.task_errors == pytest.approx([errors[n] for n in telemetry.tasks], abs=1e-12)
