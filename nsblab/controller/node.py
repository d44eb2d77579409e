"""The controller node: answers every pose set with wheel commands and a telemetry message.

It holds the escort mission (waiting, entrapping, escorting, done, stopped) and serves it on the
``controller/mission`` queryable, so an operator can start, pause, resume or move the target.
Robots the cameras lost, that left the arena or whose link is down get a zero command at once
and the team carries on without them; with no target in view every robot is held still. While
an e-stop is engaged, or for a pose set that arrives stale, every robot gets zeros.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from nsblab.bus.messages import (
    EStop,
    HeldRobot,
    MissionCommand,
    MissionState,
    Point2,
    PoseSet,
    RobotState,
    Telemetry,
    WheelCommand,
)
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.controller.controller import Controller, ControlOutput
from nsblab.controller.mission import Mission
from nsblab.logs import event

log = logging.getLogger("nsblab.controller")

# A pose set this old on arrival (capture stamp to now, s) is answered with zeros: ~7 periods,
# far beyond the loop's latency, so only a stalled vision node or a broken clock trips it
# (the machines of a lab keep their clocks in step with NTP/chrony).
STALE_POSES_S = 0.5


class ControllerNode:
    def __init__(self, lab: Lab, bus: Bus, autostart: bool = False) -> None:
        self.lab = lab
        self.bus = bus
        self.controller = Controller(lab)
        self.mission = Mission(lab)
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._ids = [r.id for r in lab.robots]
        self._robots = {r.id: r for r in lab.robots}
        self._commands = {i: bus.publisher(bus.keys.cmd(i), WheelCommand) for i in self._ids}
        self._telemetry = bus.publisher(bus.keys.telemetry, Telemetry)
        self._excluded: dict[int, str] = {}
        self._link_down: set[int] = set()  # robots whose driver reports the link down
        self.estop = False
        self.stale = 0  # pose sets answered with zeros because they arrived too old
        self.cycles = 0
        if autostart:
            self.mission.start()

    def start(self) -> None:
        self.bus.subscribe(self.bus.keys.state_all, RobotState, self._on_state)
        self.bus.subscribe(self.bus.keys.estop, EStop, self._on_estop)
        self.bus.subscribe(self.bus.keys.poses, PoseSet, self._on_poses)
        self.bus.serve(self.bus.keys.mission, MissionCommand, self._on_mission)

    # --- the control cycle ------------------------------------------------------------------

    def _on_state(self, state: RobotState, key: str) -> None:
        """Track which robots' links are down: a robot we cannot command leaves the team.

        No lock: one set operation is atomic, and the control cycle must not wait on this.
        """
        if state.link == "down":
            self._link_down.add(state.robot)
        else:
            self._link_down.discard(state.robot)

    def _on_estop(self, estop: EStop, key: str) -> None:
        """Remember the e-stop too: a driver restarted during one would not know it is latched,
        so the controller holds every robot at zero until the reset."""
        if estop.engaged != self.estop:
            event(log, "e-stop engaged: holding every robot" if estop.engaged else "e-stop reset")
        self.estop = estop.engaged

    def _stale(self, poses: PoseSet) -> bool:
        """A pose set older than STALE_POSES_S at arrival no longer says where the robots are."""
        age = time.time() - poses.stamp
        if age > STALE_POSES_S:
            self.stale += 1
            if self.stale == 1 or self.stale % 100 == 0:
                event(
                    log, "stale pose set: robots held", logging.WARNING, age_s=age, count=self.stale
                )
            return True
        return False

    def _on_poses(self, poses: PoseSet, key: str) -> None:
        started = time.perf_counter()
        if self.estop or self._stale(poses):
            self._send_zeros(poses)
            return
        with self._lock:
            present, matrix = self._usable(poses)
            t = time.monotonic() - self._t0
            out = None
            if present and poses.target is not None:
                target = np.array([poses.target.x, poses.target.y])
                velocity = np.array([poses.target.vx, poses.target.vy])
                self.mission.update(t, matrix, target, present)
                out = self.controller.step(matrix, target, velocity, present)
            drive = out is not None and self.mission.drive
            speeds = dict(zip(present, out.wheel_speeds, strict=True)) if drive else {}
            self._command_every_robot(poses, speeds)
            self.cycles += 1
            if out is not None:
                self._telemetry.put(self._telemetry_of(poses, out, time.perf_counter() - started))

    def _send_zeros(self, poses: PoseSet) -> None:
        with self._lock:
            self._command_every_robot(poses, {})

    def _command_every_robot(self, poses: PoseSet, speeds: dict) -> None:
        """One command per robot answering ``poses``: its speeds, or zero if it has none."""
        for robot_id in self._ids:
            left, right = speeds.get(robot_id, (0.0, 0.0))
            self._commands[robot_id].put(
                WheelCommand(
                    robot=robot_id,
                    seq=poses.seq,
                    stamp=time.time(),
                    capture_stamp=poses.stamp,
                    left=float(left),
                    right=float(right),
                )
            )

    def _usable(self, poses: PoseSet) -> tuple[list[int], np.ndarray]:
        """The robots to control this cycle (seen, known, inside the arena) and their poses."""
        arena = self.lab.arena
        margin = arena.leave_margin_m
        present, rows, excluded = [], [], {}
        seen = {r.id: r for r in poses.robots if r.id in self._robots}
        for robot_id in self._ids:
            pose = seen.get(robot_id)
            if robot_id in self._link_down:
                excluded[robot_id] = "link down"
            elif pose is None:
                excluded[robot_id] = "not seen"
            elif not (
                -margin <= pose.x <= arena.width_m + margin
                and -margin <= pose.y <= arena.height_m + margin
            ):
                excluded[robot_id] = "left the arena"
            else:
                present.append(robot_id)
                rows.append((pose.x, pose.y, pose.theta))
        for robot_id, reason in excluded.items():
            if self._excluded.get(robot_id) != reason:
                event(log, "robot held still", logging.WARNING, robot=robot_id, reason=reason)
        for robot_id in set(self._excluded) - set(excluded):
            event(log, "robot back in the team", robot=robot_id)
        self._excluded = excluded
        return present, np.array(rows, dtype=float).reshape(-1, 3)

    def _telemetry_of(self, poses: PoseSet, out: ControlOutput, cycle_s: float) -> Telemetry:
        scaled = out.alpha[:, None] * np.linalg.norm(out.task_velocities, axis=-1)
        goal = self.mission.waypoints[-1] if self.mission.waypoints else None
        return Telemetry(
            seq=poses.seq,
            stamp=time.time(),
            cycle_s=cycle_s,
            tasks=out.task_names,
            task_errors=[float(out.errors[n]) for n in out.task_names],
            alpha=[float(a) for a in np.clip(out.alpha, 0, 1)],
            beta=float(out.beta),
            robots=out.robot_ids,
            velocity_norms=scaled.tolist(),
            mission=self.phase(),
            goal=Point2(x=float(goal[0]), y=float(goal[1])) if goal is not None else None,
            entrapped=self.mission.entrapped,
            target_arrived=self.mission.target_arrived_at is not None,
            task_velocities=out.task_velocities.tolist(),
            p_velocity=out.p_velocity.tolist(),
            wheel_speeds=out.wheel_speeds.tolist(),
            excluded=[HeldRobot(id=i, reason=r) for i, r in sorted(self._excluded.items())],
        )

    # --- the mission queryable --------------------------------------------------------------

    def _on_mission(self, command: MissionCommand) -> MissionState:
        accepted, detail = self._apply(command)
        return self._state(accepted, detail)

    def _apply(self, command: MissionCommand) -> tuple[bool, str]:
        with self._lock:
            mission = self.mission
            if command.action == "state":
                return True, ""
            before = (mission.state, mission.paused)
            if command.action == "start":
                mission.start()
            elif command.action == "pause":
                mission.pause()
            elif command.action == "resume":
                mission.resume()
            elif command.action == "move_target":
                mission.request_move([(command.target.x, command.target.y)])
                return True, ""
            changed = (mission.state, mission.paused) != before
            event(
                log,
                "mission command",
                action=command.action,
                by=command.by,
                state=mission.state.value,
                paused=mission.paused,
            )
            return (
                changed,
                "" if changed else f"{command.action} has no effect in {before[0].value}",
            )

    def phase(self) -> str:
        """The mission state as the bus reports it: ``paused`` while paused."""
        return "paused" if self.mission.paused else self.mission.state.value

    def _state(self, accepted: bool, detail: str) -> MissionState:
        mission = self.mission
        goal = mission.waypoints[-1] if mission.waypoints else None
        elapsed = (
            0.0
            if mission.started_at is None or mission.t is None
            else (mission.t - mission.started_at)
        )
        return MissionState(
            state=self.phase(),
            stamp=time.time(),
            elapsed_s=max(elapsed, 0.0),
            goal=Point2(x=float(goal[0]), y=float(goal[1])) if goal is not None else None,
            accepted=accepted,
            detail=detail[:200],
        )
