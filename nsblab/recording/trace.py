"""The offline simulation's trace, built from bus messages (a live run or its recording).

``TraceBuilder(lab, source)`` takes the decoded messages in arrival order; every control cycle
(a Telemetry of the whole team, in priority order, with the mission running) becomes one row in
the format of ``controller.simulation`` (keys in ``controller.figures``), so ``summarize`` and
``write_figures`` serve live runs too. Beside what the controller computed, a row holds what
the robots did, from one of two sources:

- ``"truth"`` (emulated labs): the emulator's ``sim/truth`` at the cycle — of the truths
  received so far, the newest stamped no later than the telemetry — true poses, target,
  applied rim speeds and ‖v_P‖;
- ``"vision"`` (a real lab has no truth): the poses the cycle answered — the pose set whose
  ``seq`` is the telemetry's (else the newest); a robot missing from it keeps its last seen
  pose, and rows wait until every robot and the target have been seen — the drivers' last
  written wheel speeds (``RobotState.last_command``, zero before the first), and
  ‖v_P‖ = √(f² + s²) from them with f = (v_l + v_r)/2, s = (Δ_P/b)(v_r − v_l)/2 (eq. (12)
  inverted).

Pairing by stamp and seq rather than by arrival makes the trace independent of how Zenoh's
threads interleave two streams (truth ~50 Hz beside telemetry ~14 Hz): a live run and its
recording give the same rows.

``t`` is the telemetry stamp less the first row's (s). A paused cycle or one under a latched
e-stop (``paused``, ``stopped (e-stop)``: no trace state, the mission frozen) and a telemetry
without per-robot vectors are skipped and counted in ``skipped``.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict, deque
from typing import Any, Literal

import numpy as np

from nsblab.bus.messages import Message, PoseSet, RobotState, SimTruth, Telemetry
from nsblab.config import Lab
from nsblab.controller.mission import STATE_NAMES
from nsblab.controller.simulation import trace_constants
from nsblab.khepera.kinematics import control_points, point_speed, to_wheels

Source = Literal["truth", "vision"]
HISTORY = 64  # truths / pose sets kept for pairing (≈ 1.3 s of truth, 4.5 s of poses)


class TraceBuilder:
    """Trace rows from messages (not thread-safe: callers serialise ``add``)."""

    def __init__(self, lab: Lab, source: Source = "truth") -> None:
        self.lab = lab
        self.source = source
        self.ids = [r.id for r in lab.robots]
        self._delta_p = np.array([r.delta_p_m for r in lab.robots])
        self._ratio = np.array([r.half_axle_m / r.delta_p_m for r in lab.robots])  # b / Δ_P
        self.rows: list[dict[str, Any]] = []
        self.task_names: list[str] = []
        self.skipped: Counter[str] = Counter()
        self._truths: deque[SimTruth] = deque(maxlen=HISTORY)
        self._poses: dict[int, tuple[float, float, float]] = {}
        self._target: tuple[float, float] | None = None
        # Per pose-set seq: every robot's last seen pose and the target as of that set.
        self._seen: OrderedDict[int, tuple[dict[int, tuple[float, float, float]], Any]] = (
            OrderedDict()
        )
        self._wheels: dict[int, tuple[float, float]] = {}
        self._t0: float | None = None

    def add(self, message: Message) -> dict[str, Any] | None:
        """Take one message; returns the row a telemetry message made, if any."""
        if isinstance(message, Telemetry):
            return self.on_telemetry(message)
        if isinstance(message, SimTruth):
            self._truths.append(message)
        elif isinstance(message, PoseSet):
            self._on_poses(message)
        elif isinstance(message, RobotState) and message.last_command is not None:
            self._wheels[message.robot] = (message.last_command.left, message.last_command.right)
        return None

    def _on_poses(self, poses: PoseSet) -> None:
        for robot in poses.robots:
            self._poses[robot.id] = (robot.x, robot.y, robot.theta)
        if poses.target is not None:
            self._target = (poses.target.x, poses.target.y)
        self._seen[poses.seq] = (dict(self._poses), self._target)
        while len(self._seen) > HISTORY:
            self._seen.popitem(last=False)

    def on_telemetry(self, telemetry: Telemetry) -> dict[str, Any] | None:
        """One row for a running cycle of the whole team, when its world is known."""
        self.task_names = list(telemetry.tasks)
        if telemetry.mission == "waiting" or telemetry.robots != self.ids:
            return None  # not running, or not the whole team in the lab's order
        if telemetry.mission not in STATE_NAMES:
            self.skipped[f"mission {telemetry.mission}"] += 1
            return None
        if not (telemetry.p_velocity and telemetry.wheel_speeds and telemetry.task_velocities):
            self.skipped["telemetry without per-robot vectors"] += 1
            return None
        world = self._world(telemetry)
        if world is None:
            self.skipped[f"no {self.source} yet"] += 1
            return None
        if self._t0 is None:
            self._t0 = telemetry.stamp
        row = self._row(telemetry, *world)
        self.rows.append(row)
        return row

    def _world(
        self, telemetry: Telemetry
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(poses (l, 3), target (2,), applied wheels (l, 2), ‖v_P‖ (l,)) or None if unknown."""
        if self.source == "truth":
            truth = self.truth_at(telemetry.stamp)
            if truth is None or truth.robots != self.ids:
                return None
            return (
                np.array(truth.poses),
                np.array(truth.target),
                np.array(truth.wheel_speeds),
                np.array(truth.p_speeds),
            )
        poses, target = self._seen.get(telemetry.seq, (self._poses, self._target))
        if target is None or any(i not in poses for i in self.ids):
            return None
        wheels = np.array([self._wheels.get(i, (0.0, 0.0)) for i in self.ids])
        return (
            np.array([poses[i] for i in self.ids]),
            np.array(target),
            wheels,
            point_speed(wheels, self._ratio),
        )

    def truth_at(self, stamp: float) -> SimTruth | None:
        """Of the truths kept, the newest stamped no later than ``stamp`` (None if none)."""
        return max(
            (t for t in self._truths if t.stamp <= stamp), key=lambda t: t.stamp, default=None
        )

    def _row(
        self,
        telemetry: Telemetry,
        poses: np.ndarray,
        target: np.ndarray,
        wheels: np.ndarray,
        p_speed: np.ndarray,
    ) -> dict[str, Any]:
        assert self._t0 is not None
        p_velocity = np.array(telemetry.p_velocity)
        return {
            "t": telemetry.stamp - self._t0,
            "poses": poses,
            "p": control_points(poses, self._delta_p),
            "target": target,
            "target_velocity": np.zeros(2),
            "task_velocities": np.array(telemetry.task_velocities),
            "alpha": np.array(telemetry.alpha),
            "beta": telemetry.beta,
            "p_velocity": p_velocity,
            # Eq. (12) of the commanded v_P at the pose used, before quantisation and clamping.
            "wheel_demand": to_wheels(
                p_velocity, np.cos(poses[:, 2]), np.sin(poses[:, 2]), self._ratio
            ),
            "wheel_cmd": np.array(telemetry.wheel_speeds),
            "wheel_applied": wheels,
            "p_speed": p_speed,
            "errors": np.array(telemetry.task_errors),
            "state": STATE_NAMES.index(telemetry.mission),
            "entrapped": telemetry.entrapped,
            "entrapment_error": math.nan,
            "target_arrived": telemetry.target_arrived,
            "step_us": telemetry.cycle_s * 1e6,
        }

    def trace(self) -> dict[str, np.ndarray]:
        """The stacked trace with the lab's constants; ValueError if there is no row."""
        if not self.rows:
            raise ValueError("no control cycle of the whole team with the mission running")
        trace = {key: np.asarray([row[key] for row in self.rows]) for key in self.rows[0]}
        trace.update(trace_constants(self.lab, self.task_names))
        return trace
