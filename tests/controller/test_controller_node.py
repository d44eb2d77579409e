"""The controller node in-process on a real Zenoh bus, fed real pose sets: the mission survives a
restart, the e-stop is visible as such, mission commands are checked, and oversized or foreign
pose sets are dropped and counted while the node keeps answering."""

from __future__ import annotations

import json
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from nsblab.bus import (
    Bus,
    BusError,
    EStop,
    MissionCommand,
    MissionState,
    Point2,
    PoseSet,
    RobotPose,
    TargetEstimate,
    Telemetry,
    WheelCommand,
)
from nsblab.config import Lab, load_config
from nsblab.controller.node import ControllerNode
from nsblab.sim_backend.world import start_poses

ROUTE = [{"x": 0.76, "y": 0.70}, {"x": 0.50, "y": 0.50}]


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _lab(start_moving: str) -> Lab:
    """The paper lab in its own key space; the target of the two-waypoint route sets off as
    ``start_moving`` says."""
    return load_config(
        "paper",
        overrides={
            "lab": f"t{uuid.uuid4().hex[:10]}",
            "zenoh": {},
            "mission": {"phases": None, "start_moving": start_moving, "waypoints": ROUTE},
        },
    )


def wait_for(condition: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while not (value := condition()) and time.monotonic() < deadline:
        time.sleep(0.005)
    return value


class Rig:
    """The test's side of the bus (it plays the vision node and the operator) and the
    controller nodes it starts, on their own sessions."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.rendezvous = _free_endpoint()
        self.bus = Bus(lab, "vision", listen=[self.rendezvous])
        self.keys = self.bus.keys
        self.poses = self.bus.publisher(self.keys.poses, PoseSet)
        self.seq = 0
        self.telemetry: list[Telemetry] = []
        self.commands: list[WheelCommand] = []
        self._lock = threading.Lock()
        self.bus.subscribe(self.keys.telemetry, Telemetry, self._keep(self.telemetry))
        self.bus.subscribe(self.keys.cmd_all, WheelCommand, self._keep(self.commands))
        self.nodes: list[tuple[ControllerNode, Bus]] = []

    def _keep(self, into: list) -> Callable[[Any, str], None]:
        def keep(message: Any, key: str) -> None:
            with self._lock:
                into.append(message)

        return keep

    def controller(self, **options: Any) -> ControllerNode:
        bus = Bus(self.lab, "controller", listen=["tcp/127.0.0.1:0"], connect=[self.rendezvous])
        node = ControllerNode(self.lab, bus, **options)
        node.start()
        self.nodes.append((node, bus))
        assert self.poses.wait_matching(5.0)
        assert wait_for(self.reachable), "the node's mission queryable never answered"
        return node

    def reachable(self) -> MissionState | None:
        """The mission state, or None while the node's queryable has not reached this session."""
        try:
            return self.ask("state", timeout_s=0.2)
        except BusError:
            return None

    def stop(self, node: ControllerNode) -> None:
        """Stop a node: its session closes as a killed process's would."""
        node.bus.close()
        self.nodes = [(n, b) for n, b in self.nodes if n is not node]

    def feed(
        self,
        target: tuple[float, float] = (0.76, 0.70),
        moved: dict[int, tuple[float, float]] | None = None,
    ) -> int:
        """Publish one pose set of the robots at their start poses (those in ``moved`` at the
        given x, y instead); returns its seq."""
        self.seq += 1
        moved = moved or {}
        robots = [
            RobotPose(id=r.id, x=float(p[0]), y=float(p[1]), theta=float(p[2]))
            if r.id not in moved
            else RobotPose(id=r.id, x=moved[r.id][0], y=moved[r.id][1], theta=float(p[2]))
            for r, p in zip(self.lab.robots, start_poses(self.lab), strict=True)
        ]
        poses = PoseSet(
            seq=self.seq,
            stamp=time.time(),
            robots=robots,
            target=TargetEstimate(x=target[0], y=target[1]),
        )
        self.poses.put(poses)
        return self.seq

    def cycle(self) -> Telemetry:
        """Feed one pose set and wait for the telemetry answering it."""
        seq = self.feed()
        found = wait_for(lambda: next((t for t in self.telemetry if t.seq == seq), None))
        assert found is not None, f"no telemetry for pose set {seq}"
        return found

    def commands_for(self, seq: int) -> list[WheelCommand]:
        """The commands answering pose set ``seq``, once every robot has one."""
        n = len(self.lab.robots)
        wait_for(lambda: len([c for c in self.commands if c.seq == seq]) >= n)
        with self._lock:
            return [c for c in self.commands if c.seq == seq]

    def ask(
        self, action: str, target: tuple[float, float] | None = None, timeout_s: float = 2.0
    ) -> MissionState:
        point = None if target is None else Point2(x=target[0], y=target[1])
        command = MissionCommand(action=action, target=point, by="test")
        return self.bus.request(self.keys.mission, command, MissionState, timeout_s=timeout_s)

    def close(self) -> None:
        for _node, bus in self.nodes:
            bus.close()
        self.bus.close()


@pytest.fixture
def rig_for() -> Iterator[Callable[[str], Rig]]:
    rigs: list[Rig] = []

    def make(start_moving: str = "entrapped") -> Rig:
        rigs.append(Rig(_lab(start_moving)))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


# --- the mission survives a restart -----------------------------------------------------------


def test_a_restarted_controller_resumes_the_mission_where_it_was(
    rig_for: Callable[[str], Rig], tmp_path: Path
) -> None:
    rig = rig_for("immediately")
    state_file = tmp_path / "mission.json"
    first = rig.controller(mission_state=state_file)
    assert rig.ask("state").state == "waiting"  # no file: a fresh start
    assert rig.ask("start").accepted
    assert wait_for(lambda: rig.cycle().mission == "escorting")
    # The target stands on the first waypoint: one of the two is done.
    assert first.mission.next_waypoint == 1
    # The file is written after the phase changes, not with it: wait for it, then check it.
    assert wait_for(lambda: json.loads(state_file.read_text())["mission"]["state"] == "escorting")
    saved = json.loads(state_file.read_text())
    assert saved["lab"] == rig.lab.lab and saved["mission"]["state"] == "escorting"
    before = first.mission.snapshot()

    rig.stop(first)
    back = time.monotonic()
    second = rig.controller(mission_state=state_file)  # returns once its queryable answers
    reply = rig.ask("state")
    assert time.monotonic() - back < 1.0
    assert reply.state == "escorting" and reply.detail == "", reply.detail
    assert (reply.goal.x, reply.goal.y) == (ROUTE[-1]["x"], ROUTE[-1]["y"])
    assert second.mission.next_waypoint == 1
    # The mission clock runs on: the same event times, and the new cycles later than them.
    for name in ("started_at", "target_started_at", "waypoints"):
        assert second.mission.snapshot()[name] == before[name]
    telemetry = rig.cycle()
    assert telemetry.mission == "escorting"
    assert second.mission.t > before["t"]
    assert any(w.left or w.right for w in rig.commands_for(telemetry.seq))  # still driving


def _corrupt(path: Path, lab: Lab) -> None:
    path.write_text("{not json")


def _other_lab(path: Path, lab: Lab) -> None:
    path.write_text(json.dumps({"lab": "elsewhere", "stamp": 1.0, "clock_origin": 0.0}))


def _impossible(path: Path, lab: Lab) -> None:
    mission = {
        "state": "escorting",
        "paused": False,
        "waypoints": [[0.5, 0.5]],
        "next_waypoint": 3,
        "t": 10.0,
        "started_at": 1.0,
        "entrapped_at": None,
        "target_started_at": 1.0,
        "target_arrived_at": None,
        "done_at": None,
        "leg_t": 1.0,
        "leg_pending": False,
    }
    record = {
        "lab": lab.lab,
        "stamp": time.time(),
        "clock_origin": 0.0,
        "boot": "",
        "mission": mission,
    }
    path.write_text(json.dumps(record))


@pytest.mark.parametrize(
    ("write", "reason"),
    [
        (_corrupt, "Expecting property name"),
        (_other_lab, "of lab 'elsewhere'"),
        (_impossible, "next waypoint 3 past a route of 1"),
    ],
)
def test_a_mission_file_it_cannot_use_holds_the_mission_paused_and_says_why(
    rig_for: Callable[[str], Rig], tmp_path: Path, write, reason: str
) -> None:
    rig = rig_for("entrapped")
    state_file = tmp_path / "mission.json"
    write(state_file, rig.lab)
    node = rig.controller(mission_state=state_file)
    reply = rig.ask("state")
    assert reply.state == "paused" and reply.accepted
    assert str(state_file) in reply.detail and reason in reply.detail
    assert rig.cycle().mission == "paused"
    assert node.held
    resumed = rig.ask("resume")
    assert resumed.accepted and resumed.state == "entrapping" and resumed.detail == ""
    # The held mission was saved over the unusable file, and now the resumed one.
    assert wait_for(lambda: json.loads(state_file.read_text())["mission"]["paused"] is False)


# --- e-stop, stop and move_target -------------------------------------------------------------


def test_the_estop_freezes_the_mission_and_reads_as_such_until_the_reset(
    rig_for: Callable[[str], Rig],
) -> None:
    rig = rig_for("immediately")
    node = rig.controller()
    assert rig.ask("start").accepted
    assert wait_for(lambda: rig.cycle().mission == "escorting")
    assert any(w.left or w.right for w in rig.commands_for(rig.cycle().seq))

    rig.bus.put(rig.keys.estop, EStop(engaged=True, by="test", stamp=time.time()))
    assert wait_for(lambda: node.estop)
    frozen_at = node.mission.t
    for _ in range(3):
        telemetry = rig.cycle()
        assert telemetry.mission == "stopped (e-stop)"
        assert telemetry.task_errors and any(telemetry.task_errors)  # still computed
        assert all(w == [0.0, 0.0] for w in telemetry.wheel_speeds)
        assert all(v == [0.0, 0.0] for v in telemetry.p_velocity)
        commands = rig.commands_for(telemetry.seq)
        assert len(commands) == len(rig.lab.robots)
        assert all(c.left == 0 and c.right == 0 for c in commands)
    assert node.mission.t == frozen_at  # no update while latched
    assert rig.ask("state").state == "stopped (e-stop)"
    for action in ("start", "resume"):
        refused = rig.ask(action)
        assert not refused.accepted and refused.detail == "e-stop latched"

    rig.bus.put(rig.keys.estop, EStop(engaged=False, by="test", stamp=time.time()))
    assert wait_for(lambda: not node.estop)
    telemetry = rig.cycle()
    assert telemetry.mission == "escorting"
    assert any(w.left or w.right for w in rig.commands_for(telemetry.seq))


def test_a_controller_restarted_during_an_estop_still_holds_every_robot(
    rig_for: Callable[[str], Rig], tmp_path: Path
) -> None:
    rig = rig_for("immediately")
    state_file = tmp_path / "mission.json"
    first = rig.controller(mission_state=state_file)
    assert rig.ask("start").accepted
    assert wait_for(lambda: rig.cycle().mission == "escorting")
    rig.bus.put(rig.keys.estop, EStop(engaged=True, by="test", stamp=time.time()))
    assert wait_for(lambda: json.loads(state_file.read_text()).get("estop") is True)
    rig.stop(first)

    second = rig.controller(mission_state=state_file)  # never heard the e-stop itself
    assert second.estop and rig.ask("state").state == "stopped (e-stop)"
    telemetry = rig.cycle()
    assert all(c.left == 0 and c.right == 0 for c in rig.commands_for(telemetry.seq))
    rig.bus.put(rig.keys.estop, EStop(engaged=False, by="test", stamp=time.time()))
    assert wait_for(lambda: not second.estop)
    assert rig.cycle().mission == "escorting"


def test_a_robot_seen_outside_the_arena_is_held_and_the_team_carries_on(
    rig_for: Callable[[str], Rig],
) -> None:
    rig = rig_for("immediately")
    rig.controller()
    assert rig.ask("start").accepted
    outside = rig.lab.robots[0].id
    beyond = rig.lab.arena.width_m + rig.lab.arena.leave_margin_m + 0.05
    seq = rig.feed(moved={outside: (beyond, 0.5)})
    commands = {c.robot: c for c in rig.commands_for(seq)}
    assert (commands[outside].left, commands[outside].right) == (0.0, 0.0)
    assert any(c.left or c.right for r, c in commands.items() if r != outside)
    telemetry = wait_for(lambda: next((t for t in rig.telemetry if t.seq == seq), None))
    assert [(h.id, h.reason) for h in telemetry.excluded] == [(outside, "left the arena")]
    assert outside not in telemetry.robots


def test_stop_ends_the_mission_and_a_target_outside_the_arena_is_refused(
    rig_for: Callable[[str], Rig],
) -> None:
    rig = rig_for("entrapped")
    rig.controller()
    assert rig.ask("start").accepted
    outside = rig.ask("move_target", (2.0, 0.5))
    assert not outside.accepted
    assert outside.detail == "target (2, 0.5) m is outside the arena 0..1.6 x 0..1.5 m"
    assert outside.goal == Point2(x=ROUTE[-1]["x"], y=ROUTE[-1]["y"])  # the route unchanged
    inside = rig.ask("move_target", (1.6, 0.0))
    assert inside.accepted and inside.goal == Point2(x=1.6, y=0.0)
    stopped = rig.ask("stop")
    assert stopped.accepted and stopped.state == "stopped"
    again = rig.ask("stop")
    assert not again.accepted and again.detail == "stop has no effect in stopped"
    assert rig.cycle().mission == "stopped"


# --- bounded work per message ---------------------------------------------------------------


def duplicate_pose_set(entries: int = 60_000) -> bytes:
    """A pose set of ``entries`` copies of robot 1 (≈ 2 MB at 60 000): invalid, and big."""
    robots = [{"id": 1, "x": 0.1, "y": 0.1, "theta": 0.0}] * entries
    return json.dumps(
        {"v": 1, "kind": "pose_set", "seq": 1, "stamp": time.time(), "robots": robots}
    ).encode()


def test_oversized_and_foreign_pose_sets_are_dropped_and_counted(
    rig_for: Callable[[str], Rig],
) -> None:
    rig = rig_for("entrapped")
    rig.controller()
    payload = duplicate_pose_set()
    assert len(payload) > 2_000_000
    rig.bus.session.put(rig.keys.poses, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    stats = wait_for(lambda: _dropped(rig) >= 1 and rig.bus.stats_of("controller"))
    assert stats.dropped == {"pose_set": 1} and stats.received.get("pose_set", 0) == 0
    # The node answers the next pose set at once.
    seq = rig.feed()
    assert len(rig.commands_for(seq)) == len(rig.lab.robots)
    # Seven distinct robots for a lab of six: small enough to decode, but not this lab's.
    foreign = [RobotPose(id=i, x=0.2, y=0.2, theta=0.0) for i in range(1, 8)]
    rig.seq += 1
    rig.poses.put(PoseSet(seq=rig.seq, stamp=time.time(), robots=foreign))
    assert wait_for(lambda: _dropped(rig) == 2)
    seq = rig.feed()
    assert len(rig.commands_for(seq)) == len(rig.lab.robots)
    assert rig.bus.stats_of("controller").handler_errors == {}


def _dropped(rig: Rig) -> int:
    return rig.bus.stats_of("controller").dropped.get("pose_set", 0)


# --- missions of phases -------------------------------------------------------------------------


def test_next_ends_a_phase_that_waits_for_the_operator_and_is_refused_otherwise() -> None:
    phases = [
        {"name": "hold", "until": "operator"},
        {"name": "go", "target": "route", "until": {"timeout_s": 100}},
    ]
    mission = {"phases": phases, "on_move": None, "waypoints": ROUTE}
    overrides = {"lab": f"t{uuid.uuid4().hex[:10]}", "zenoh": {}, "mission": mission}
    rig = Rig(load_config("paper", overrides=overrides))
    try:
        rig.controller()
        assert rig.ask("start").accepted
        assert wait_for(lambda: rig.cycle().mission == "hold")
        state = rig.ask("state")
        assert (state.phase_index, state.phases) == (0, ["hold", "go"])
        assert state.until == "until operator, then go" and state.progress == "operator ✗"
        assert rig.cycle().target_moving is False
        assert rig.ask("next").accepted
        telemetry = rig.cycle()
        assert telemetry.mission == "go" and telemetry.target_moving is True
        refused = rig.ask("next")
        assert not refused.accepted and refused.state == "go"
        assert refused.detail == "phase 'go' does not end on the operator (until 100 s)"
    finally:
        rig.close()
