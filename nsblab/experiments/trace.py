"""A run's trace: one typed set of arrays for offline, live and recorded runs alike.

``Trace`` names every key with its shape and unit (T steps, l robots, n tasks); the offline
simulation stacks its rows into one, ``TraceBuilder`` builds the same rows from bus messages
(a live run or its recording), ``trace_constants`` adds the per-run entries from the lab, and
``save_trace``/``load_trace`` keep it as ``trace.npz``.

``TraceBuilder(lab, source)`` takes the decoded messages in arrival order; every control cycle
(a Telemetry of the whole team, in priority order, with the mission running) becomes one row in
the format of ``Trace``, so ``summarize`` and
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
recording give the same rows. So a cycle's row waits until its world is final: until a truth
stamped after the telemetry has arrived (truths come in stamp order from one publisher), or
the pose set of its ``seq``. ``trace()`` pairs the cycles still waiting with what is known and
counts them in ``unsettled`` (a recording cut off between a cycle and the next truth).

``t`` is the telemetry stamp less the first row's (s). A paused cycle or one under a latched
e-stop (``paused``, ``stopped (e-stop)``: no trace state, the mission frozen) and a telemetry
without per-robot vectors are skipped and counted in ``skipped``.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict, deque
from pathlib import Path
from typing import Any, Literal, TypedDict

import numpy as np

from nsblab.bus.messages import Message, PoseSet, RobotState, SimTruth, Telemetry
from nsblab.config import Lab
from nsblab.controller.controller import Controller
from nsblab.controller.mission import mission_state_names
from nsblab.khepera.kinematics import control_points, point_speed, to_wheels

Source = Literal["truth", "vision"]
HISTORY = 64  # truths / pose sets kept for pairing (≈ 1.3 s of truth, 4.5 s of poses)


class Trace(TypedDict):
    """The arrays of one run (``trace.npz``); T steps, l robots, n tasks."""

    t: np.ndarray  # (T,) s since the first step
    poses: np.ndarray  # (T, l, 3) axle centres C and headings (m, rad)
    p: np.ndarray  # (T, l, 2) control points P (m)
    target: np.ndarray  # (T, 2) target position (m)
    target_velocity: np.ndarray  # (T, 2) m/s
    task_velocities: np.ndarray  # (T, n, l, 2) v̄_k per robot before scaling (m/s)
    alpha: np.ndarray  # (T, n) ᾱ_k
    beta: np.ndarray  # (T,) β of eq. (11)
    p_velocity: np.ndarray  # (T, l, 2) commanded v_d (m/s)
    wheel_demand: np.ndarray  # (T, l, 2) eq. (12) of v_d before quantisation (m/s)
    wheel_cmd: np.ndarray  # (T, l, 2) commanded rim speeds (m/s)
    wheel_applied: np.ndarray  # (T, l, 2) rim speeds the robots ran (m/s)
    p_speed: np.ndarray  # (T, l) ‖v_P‖ the robots ran (m/s)
    errors: np.ndarray  # (T, n) ‖σ_d − σ‖ per task (task units)
    state: np.ndarray  # (T,) index into state_names
    entrapped: np.ndarray  # (T,) bool
    entrapment_error: np.ndarray  # (T,) worst entrapment error (m)
    target_arrived: np.ndarray  # (T,) bool
    step_us: np.ndarray  # (T,) controller step time (µs)
    task_names: np.ndarray  # (n,)
    state_names: np.ndarray  # mission states, indexed by ``state``
    robot_ids: np.ndarray  # (l,)
    v_max: np.ndarray  # (l,) m/s
    wheel_limits: np.ndarray  # (l, 2) controller rim-speed limits (m/s)
    wheel_radius: np.ndarray  # (l,) m
    body_radius: np.ndarray  # (l,) m
    radius: np.ndarray  # () circle radius of the formation (m)
    safety_distance: np.ndarray  # () obstacle-avoidance distance d (m), NaN without it
    target_radius: np.ndarray  # () m
    period: np.ndarray  # () s


TRACE_KEYS: tuple[str, ...] = tuple(Trace.__annotations__)


def trace_constants(lab: Lab, task_names: list[str]) -> dict[str, np.ndarray]:
    """The per-run entries of a trace (names, robots' limits, mission geometry), from the lab.

    Shared with the live recorder, so a live run's trace has the offline one's format.
    """
    robots = lab.robots
    tasks = {t.type: t for t in lab.controller.tasks}
    avoidance = tasks.get("obstacle_avoidance")
    return {
        "task_names": np.array(task_names),
        "state_names": np.array(mission_state_names(lab)),
        "robot_ids": np.array([r.id for r in robots]),
        "v_max": np.array([r.v_max_m_s for r in robots]),
        "wheel_limits": np.array([[r.wheel_speed_min_m_s, r.wheel_speed_max_m_s] for r in robots]),
        "wheel_radius": np.array([r.wheel_radius_m for r in robots]),
        "body_radius": np.array([r.body_radius_m for r in robots]),
        "radius": np.array(lab.controller.radius_m),
        "safety_distance": np.array(avoidance.safety_distance_m if avoidance else math.nan),
        "target_radius": np.array(lab.target.radius_m),
        "period": np.array(lab.period_s),
    }


def save_trace(trace: Trace, path: Path) -> None:
    np.savez_compressed(path, **trace)


def load_trace(path: Path) -> Trace:
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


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
        self.state_names = mission_state_names(lab)
        # The union of the phases' tasks, in the controller's order, as offline traces have it.
        self.union = Controller(lab).task_names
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
        self._waiting: deque[Telemetry] = deque()  # cycles whose world is not final yet
        self._newest_truth = -math.inf  # stamp
        self._newest_seq = -1  # of the pose sets
        self.unsettled = 0  # rows ``trace()`` paired before their world was final

    def add(self, message: Message) -> list[dict[str, Any]]:
        """Take one message; returns the rows of the cycles whose world it made final."""
        if isinstance(message, Telemetry):
            return self.on_telemetry(message)
        if isinstance(message, SimTruth):
            self._truths.append(message)
            self._newest_truth = max(self._newest_truth, message.stamp)
        elif isinstance(message, PoseSet):
            self._on_poses(message)
        elif isinstance(message, RobotState) and message.last_command is not None:
            self._wheels[message.robot] = (message.last_command.left, message.last_command.right)
        return self._settle()

    def _on_poses(self, poses: PoseSet) -> None:
        for robot in poses.robots:
            self._poses[robot.id] = (robot.x, robot.y, robot.theta)
        if poses.target is not None:
            self._target = (poses.target.x, poses.target.y)
        self._seen[poses.seq] = (dict(self._poses), self._target)
        self._newest_seq = max(self._newest_seq, poses.seq)
        while len(self._seen) > HISTORY:
            self._seen.popitem(last=False)

    def on_telemetry(self, telemetry: Telemetry) -> list[dict[str, Any]]:
        """Take a control cycle: a running cycle of the whole team waits for its world to be
        final; returns the rows settled by now."""
        self.task_names = self.union
        if telemetry.mission == "waiting" or telemetry.robots != self.ids:
            return []  # not running, or not the whole team in the lab's order
        if telemetry.mission not in self.state_names:
            self.skipped[f"mission {telemetry.mission}"] += 1
            return []
        if not set(telemetry.tasks) <= set(self.union):
            self.skipped["tasks not of this lab's mission"] += 1
            return []
        if not (telemetry.p_velocity and telemetry.wheel_speeds and telemetry.task_velocities):
            self.skipped["telemetry without per-robot vectors"] += 1
            return []
        self._waiting.append(telemetry)
        return self._settle()

    def _settle(self, final: bool = False) -> list[dict[str, Any]]:
        """Rows of the waiting cycles whose world is final (all of them if ``final``)."""
        rows = []
        while self._waiting and (final or self._is_final(self._waiting[0])):
            row = self._row_of(self._waiting.popleft())
            if row is not None:
                rows.append(row)
        return rows

    def _is_final(self, telemetry: Telemetry) -> bool:
        if self.source == "truth":
            return self._newest_truth > telemetry.stamp
        return self._newest_seq >= telemetry.seq

    def _row_of(self, telemetry: Telemetry) -> dict[str, Any] | None:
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
        velocities, alpha, errors = self._on_union(telemetry)
        return {
            "t": telemetry.stamp - self._t0,
            "poses": poses,
            "p": control_points(poses, self._delta_p),
            "target": target,
            "target_velocity": np.zeros(2),
            "task_velocities": velocities,
            "alpha": alpha,
            "beta": telemetry.beta,
            "p_velocity": p_velocity,
            # Eq. (12) of the commanded v_P at the pose used, before quantisation and clamping.
            "wheel_demand": to_wheels(
                p_velocity, np.cos(poses[:, 2]), np.sin(poses[:, 2]), self._ratio
            ),
            "wheel_cmd": np.array(telemetry.wheel_speeds),
            "wheel_applied": wheels,
            "p_speed": p_speed,
            "errors": errors,
            "state": self.state_names.index(telemetry.mission),
            "entrapped": telemetry.entrapped,
            "entrapment_error": (
                math.nan if telemetry.entrapment_error is None else telemetry.entrapment_error
            ),
            "target_arrived": telemetry.target_arrived,
            "step_us": telemetry.cycle_s * 1e6,
        }

    def _on_union(self, telemetry: Telemetry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(task velocities, α, errors) on the union of tasks: NaN α and error, zero velocity
        for a task the cycle's phase does not have."""
        velocities = np.array(telemetry.task_velocities, dtype=float)
        alpha, errors = np.array(telemetry.alpha), np.array(telemetry.task_errors)
        if list(telemetry.tasks) == self.union:
            return velocities, alpha, errors
        rows = [self.union.index(name) for name in telemetry.tasks]
        full_v = np.zeros((len(self.union), *velocities.shape[1:]))
        full_a = np.full(len(self.union), math.nan)
        full_e = np.full(len(self.union), math.nan)
        full_v[rows], full_a[rows], full_e[rows] = velocities, alpha, errors
        return full_v, full_a, full_e

    def trace(self) -> dict[str, np.ndarray]:
        """The stacked trace with the lab's constants; ValueError if there is no row. Cycles
        still waiting for their world are paired with what is known (see ``unsettled``)."""
        self.unsettled += len(self._settle(final=True))
        if not self.rows:
            raise ValueError("no control cycle of the whole team with the mission running")
        trace = {key: np.asarray([row[key] for row in self.rows]) for key in self.rows[0]}
        trace.update(trace_constants(self.lab, self.task_names))
        return trace
