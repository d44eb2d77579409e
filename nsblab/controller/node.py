"""The controller node: answers every pose set with wheel commands and a telemetry message.

It holds the lab's mission (waiting, its phases — the escort's entrapping, escorting, done —
stopped), runs each phase's task hierarchy, and serves the mission on the ``controller/mission``
queryable, so an operator can start, pause, resume, stop, end a phase (``next``) or move the
target. Robots the cameras lost, that left the arena or whose link is down get a zero command at
once and the team carries on without them; with no target in view every robot is held still.
For a pose set that arrives stale every robot gets zeros. While an e-stop is latched every robot
gets zeros too, the mission is frozen (the target is not sent on) and reads ``stopped (e-stop)``,
and the telemetry goes on (the tasks' errors, zero commands); the reset returns to the phase.

Each command answering a pose set takes effect at its capture stamp + L
(``controller.actuation_delay_s``; ``apply_at``, omitted when L = 0); with ``compensation:
predict`` the step runs on the state predicted for that instant (``prediction.py``) from the
commands already sent, while telemetry reports the errors of the state measured. Zeros for a stale
pose set or a latched e-stop act at once: a stop never waits.

With a mission state file the mission survives a restart: the node writes its snapshot there
(atomically: a temporary file renamed over it) whenever it changes and each second while
active, and a new node resumes from it. The mission clock is ``time.monotonic()`` less an
origin; the file keeps the origin, so times run on across the restart (the monotonic clock is
the machine's, not the process's; after a reboot the clock is re-based on the file's wall-clock
stamp). A file that cannot be used holds the mission ``paused`` (entrapping anew on resume) with
the reason in every mission reply.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from nsblab.bus.messages import (
    ESTOP_PHASE,
    EStop,
    HeldRobot,
    MessageError,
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
from nsblab.controller.prediction import Predictor, next_waypoint
from nsblab.controller.tasks.base import TaskShapeError
from nsblab.logs import event

log = logging.getLogger("nsblab.controller")

# A pose set this old on arrival (capture stamp to now, s) is answered with zeros: ~7 periods,
# far beyond the loop's latency, so only a stalled vision node or a broken clock trips it
# (the machines of a lab keep their clocks in step with NTP/chrony).
STALE_POSES_S = 0.5
SAVE_EVERY_S = 1.0  # the mission state file is rewritten at least this often while active
BOOT_ID = Path("/proc/sys/kernel/random/boot_id")  # tells whether time.monotonic() ran on


class ControllerNode:
    def __init__(
        self,
        lab: Lab,
        bus: Bus,
        autostart: bool = False,
        mission_state: Path | None = None,
    ) -> None:
        self.lab = lab
        self.bus = bus
        self.mission = Mission(lab)
        self.controller = Controller(lab, mission=self.mission)  # a hierarchy per phase
        check_tasks_at_start(self.controller, lab)  # a task of the wrong shapes: no start
        self._errors: dict[str, float] = {}  # the last cycle's task errors, for errors_below
        self._delay = lab.controller.actuation_delay_s
        self._predict = self._delay > 0 and lab.controller.compensation == "predict"
        self.predictor = Predictor(lab)  # its history: every command sent, for the prediction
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
        self.held = ""  # why the mission is held paused after a restart, '' if it is not
        self._state_file = mission_state
        self._saved: tuple[dict, float] | None = None  # last snapshot written, and when
        self._save_failing = False
        if mission_state is not None and mission_state.exists():
            self._resume(mission_state)
        elif autostart:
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
        so the controller holds every robot at zero until the reset. It is kept in the mission
        state file too, so a controller restarted during an e-stop still holds them."""
        if estop.engaged == self.estop:
            return
        event(log, "e-stop engaged: holding every robot" if estop.engaged else "e-stop reset")
        with self._lock:
            self.estop = estop.engaged
            self._save_if_due()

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

    def _too_many_robots(self, poses: PoseSet, key: str) -> bool:
        """A pose set listing more robots than the lab has is not of this lab: dropped."""
        if len(poses.robots) <= len(self._ids):
            return False
        problem = f"{len(poses.robots)} entries for a lab of {len(self._ids)} robots"
        self.bus.stats.count_dropped(
            PoseSet.KIND, key, MessageError(PoseSet.KIND, "robots", problem)
        )
        return True

    def _on_poses(self, poses: PoseSet, key: str) -> None:
        started = time.perf_counter()
        if self._too_many_robots(poses, key):
            return
        if self._stale(poses):
            self._send_zeros(poses)
            return
        with self._lock:
            estop = self.estop  # one value for the whole cycle
            present, matrix = self._usable(poses)
            t = time.monotonic() - self._t0
            out = None
            apply_at = poses.stamp + self._delay if self._delay > 0 and not estop else None
            if present and poses.target is not None:
                target = np.array([poses.target.x, poses.target.y])
                velocity = np.array([poses.target.vx, poses.target.vy])
                if not estop:  # the machine is frozen while the e-stop is latched
                    self.mission.update(t, matrix, target, present, errors=self._errors)
                try:
                    out = self._step(poses, matrix, target, velocity, present, apply_at)
                    self._errors = out.errors  # of the measured state, predicted or not
                except TaskShapeError as exc:  # at a formation the start check did not see
                    self._task_failed(exc)
            drive = out is not None and self.mission.drive and not estop
            speeds = dict(zip(present, out.wheel_speeds, strict=True)) if drive else {}
            self._command_every_robot(poses, speeds, apply_at)
            self.cycles += 1
            if out is not None:
                cycle_s = time.perf_counter() - started
                self._telemetry.put(self._telemetry_of(poses, out, cycle_s, drive))
            self._save_if_due()

    def _step(
        self,
        poses: PoseSet,
        measured: np.ndarray,
        target: np.ndarray,
        velocity: np.ndarray,
        present: list[int],
        apply_at: float | None,
    ) -> ControlOutput:
        """The NSB step of the mission's phase for the state at ``apply_at`` (predicted) or as
        measured; its errors are always those of the measured state."""
        phase = self.mission.phase_index
        if not self._predict or apply_at is None:
            return self.controller.step(measured, target, velocity, present, phase=phase)
        predictor = self.predictor
        state = predictor.poses_at(measured, present, poses.stamp, apply_at)
        goal = predictor.target_at(
            target, velocity, poses.stamp, apply_at, next_waypoint(self.mission)
        )
        out = self.controller.step(state, goal, velocity, present, phase=phase)
        errors = self.controller.task_errors(measured, target, velocity, present, phase=phase)
        return dataclasses.replace(out, errors=errors)

    def _send_zeros(self, poses: PoseSet) -> None:
        with self._lock:
            self._command_every_robot(poses, {}, None)

    def _command_every_robot(self, poses: PoseSet, speeds: dict, apply_at: float | None) -> None:
        """One command per robot answering ``poses``: its speeds, or zero if it has none, taking
        effect at ``apply_at`` (None: at once). Each is kept for the prediction."""
        for robot_id in self._ids:
            left, right = (float(v) for v in speeds.get(robot_id, (0.0, 0.0)))
            stamp = time.time()
            self._commands[robot_id].put(
                WheelCommand(
                    robot=robot_id,
                    seq=poses.seq,
                    stamp=stamp,
                    capture_stamp=poses.stamp,
                    left=left,
                    right=right,
                    apply_at=apply_at,
                )
            )
            self.predictor.history.record(
                robot_id, stamp if apply_at is None else apply_at, left, right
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

    def _telemetry_of(
        self, poses: PoseSet, out: ControlOutput, cycle_s: float, drive: bool
    ) -> Telemetry:
        """The cycle as computed; ``p_velocity`` and ``wheel_speeds`` as commanded (zero unless
        the robots were driven)."""
        scaled = out.alpha[:, None] * np.linalg.norm(out.task_velocities, axis=-1)
        p_velocity = out.p_velocity if drive else np.zeros_like(out.p_velocity)
        wheel_speeds = out.wheel_speeds if drive else np.zeros_like(out.wheel_speeds)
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
            target_moving=self._target_moving(),
            entrapment_error=None if self.mission.last is None else self.mission.last.worst,
            task_velocities=out.task_velocities.tolist(),
            p_velocity=p_velocity.tolist(),
            wheel_speeds=wheel_speeds.tolist(),
            excluded=[HeldRobot(id=i, reason=r) for i, r in sorted(self._excluded.items())],
        )

    def _target_moving(self) -> bool:
        """The phase moves the target, and the mission is neither paused nor under an e-stop
        (as 'escorting' said before phases: the target runs out its route's last centimetre)."""
        phase = self.mission.phase
        return phase is not None and phase.moves and self.phase() == self.mission.state

    # --- the mission queryable --------------------------------------------------------------

    def _on_mission(self, command: MissionCommand) -> MissionState:
        accepted, detail = self._apply(command)
        return self._state(accepted, detail)

    def _apply(self, command: MissionCommand) -> tuple[bool, str]:
        with self._lock:
            refusal = self._refusal(command)
            if refusal:
                return False, refusal
            mission = self.mission
            if command.action == "state":
                return True, ""
            if command.action == "next":
                refused = mission.next_phase()
                self._save_if_due()
                return not refused, refused
            before = (mission.state, mission.paused)
            if command.action == "start":
                mission.start()
            elif command.action == "pause":
                mission.pause()
            elif command.action == "resume":
                mission.resume()
            elif command.action == "stop":
                mission.stop()
            elif command.action == "move_target":
                mission.request_move([(command.target.x, command.target.y)])
                self._save_if_due()
                return True, ""
            changed = (mission.state, mission.paused) != before
            if changed:
                self.held = ""  # the operator has taken the held mission on
                self._save_if_due()
            event(
                log,
                "mission command",
                action=command.action,
                by=command.by,
                state=mission.state,
                paused=mission.paused,
            )
            return (
                changed,
                "" if changed else f"{command.action} has no effect in {before[0]}",
            )

    def _refusal(self, command: MissionCommand) -> str:
        """Why ``command`` cannot be carried out now, '' if it can."""
        if command.action in ("start", "resume") and self.estop:
            return "e-stop latched"
        if command.action == "move_target":
            arena, target = self.lab.arena, command.target
            if not (0 <= target.x <= arena.width_m and 0 <= target.y <= arena.height_m):
                return (
                    f"target ({target.x:g}, {target.y:g}) m is outside the arena "
                    f"0..{arena.width_m:g} x 0..{arena.height_m:g} m"
                )
        return ""

    def phase(self) -> str:
        """The mission state as the bus reports it: ``stopped (e-stop)`` while the e-stop is
        latched, ``paused`` while paused."""
        if self.estop:
            return ESTOP_PHASE
        return "paused" if self.mission.paused else self.mission.state

    def _state(self, accepted: bool, detail: str) -> MissionState:
        mission = self.mission
        goal = mission.waypoints[-1] if mission.waypoints else None
        # On the mission clock now, not at the last pose set: a restarted controller that has
        # not seen one yet still reports the time the mission has been running.
        now = time.monotonic() - self._t0
        elapsed = 0.0 if mission.started_at is None else now - mission.started_at
        return MissionState(
            state=self.phase(),
            stamp=time.time(),
            elapsed_s=max(elapsed, 0.0),
            goal=Point2(x=float(goal[0]), y=float(goal[1])) if goal is not None else None,
            accepted=accepted,
            detail=(detail or self.held)[:200],
            phase_index=mission.phase_index,
            phases=mission.names,
            until=mission.until_text()[:200],
            progress=mission.progress_text()[:200],
        )

    # --- the mission state file -------------------------------------------------------------

    def stats(self) -> dict[str, int]:
        return {"cycles": self.cycles, "stale_pose_sets": self.stale}

    def stop(self) -> None:
        """Leave the mission state file as the mission is now."""
        with self._lock:
            self._save_if_due()

    def run(self, stop: threading.Event) -> None:
        """Until ``stop``: keep the mission state file fresh even when no pose set arrives."""
        while not stop.wait(SAVE_EVERY_S / 2):
            with self._lock:
                self._save_if_due()

    def _save_if_due(self) -> None:
        """Write the snapshot if the mission changed, or if active and the last one is a second
        old (callers hold the lock)."""
        if self._state_file is None:
            return
        snapshot = self.mission.snapshot()
        moved = {**{k: v for k, v in snapshot.items() if k != "t"}, "estop": self.estop}
        now = time.monotonic()
        if self._saved is not None and self._saved[0] == moved:
            written_at = self._saved[1]
            if not self.mission.active or now - written_at < SAVE_EVERY_S:
                return
        record = {
            "lab": self.lab.lab,
            "stamp": time.time(),
            "clock_origin": self._t0,
            "boot": _boot_id(),
            "estop": self.estop,
            "mission": snapshot,
        }
        try:
            _write_atomically(self._state_file, json.dumps(record))
        except OSError as exc:
            if not self._save_failing:  # once per failing streak
                event(
                    log,
                    "mission state not saved",
                    logging.ERROR,
                    file=str(self._state_file),
                    reason=str(exc),
                )
            self._save_failing = True
            return
        self._saved, self._save_failing = (moved, now), False

    def _resume(self, path: Path) -> None:
        """Take the mission back from ``path``; hold it paused, saying why, if it cannot be."""
        try:
            record = json.loads(path.read_text())
            origin = self._clock_origin(record)
            self.mission.restore(record["mission"])
        except (OSError, ValueError) as exc:
            self._hold(f"mission state {path} unusable: {exc}")
            return
        self._t0 = origin
        self.estop = record.get("estop") is True
        mission = self.mission
        goal = mission.waypoints[-1] if mission.waypoints else None
        event(
            log,
            "mission resumed after restart",
            state=mission.state,
            paused=mission.paused,
            target=None if goal is None else [float(goal[0]), float(goal[1])],
            waypoints_done=mission.next_waypoint,
            waypoints=len(mission.waypoints),
            estop=self.estop,
            saved_s_ago=round(time.time() - record["stamp"], 3),
        )

    def _clock_origin(self, record: Any) -> float:
        """The mission clock's origin (time.monotonic() s) that continues ``record``'s times;
        ValueError naming what is wrong with the record."""
        if not isinstance(record, dict):
            raise ValueError("not a JSON object")
        if record.get("lab") != self.lab.lab:
            raise ValueError(f"of lab {record.get('lab')!r}, not {self.lab.lab!r}")
        for name in ("stamp", "clock_origin"):
            if not isinstance(record.get(name), (int, float)):
                raise ValueError(f"{name}: not a number")
        if not isinstance(record.get("mission"), dict):
            raise ValueError("mission: not a JSON object")
        if record.get("boot") == _boot_id():
            return float(record["clock_origin"])
        # Another boot: the monotonic clock began anew; count the time away on the wall clock.
        t = record["mission"].get("t")
        t = float(t) if isinstance(t, (int, float)) else 0.0
        return time.monotonic() - t - max(0.0, time.time() - float(record["stamp"]))

    def _task_failed(self, exc: TaskShapeError) -> None:
        """A task that cannot be evaluated: the mission stops (every robot gets zeros, as with
        no output), and the reason is logged and given in every mission reply."""
        if self.mission.active or not self.held:
            event(log, "task failed: mission stopped", logging.ERROR, reason=str(exc))
        self.mission.stop()
        self.held = str(exc)[:200]

    def _hold(self, reason: str) -> None:
        """A mission the node cannot know: entrapping and paused, so ``resume`` continues."""
        self.mission.start()  # restore() failed, so the mission is still the fresh one
        self.mission.pause()
        self.held = reason[:200]
        event(log, "mission held paused", logging.WARNING, reason=reason)


def check_tasks_at_start(controller: Controller, lab: Lab) -> None:
    """Evaluate every phase's tasks once at the lab's start poses (robots without one spread
    along the arena's middle) and the target's start: a task returning arrays of the wrong shape
    is a TaskShapeError (one line naming it) before the node serves anything."""
    ids = [r.id for r in lab.robots]
    width, height = lab.arena.width_m, lab.arena.height_m
    poses = np.array(
        [
            (r.start.x, r.start.y, r.start.theta)
            if r.start is not None
            else ((k + 1) * width / (len(ids) + 1), height / 2, 0.0)
            for k, r in enumerate(lab.robots)
        ],
        dtype=float,
    )
    target = np.array([lab.mission.target_start.x, lab.mission.target_start.y])
    for phase in range(controller.phase_count) or [None]:
        controller.task_errors(poses, target, None, ids, phase=phase)


def _boot_id() -> str:
    """This boot's id ('' where the system has none): the span of time.monotonic()."""
    try:
        return BOOT_ID.read_text().strip()
    except OSError:
        return ""


def _write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the new one, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
