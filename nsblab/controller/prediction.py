"""Delay compensation: the state at the instant a command takes effect.

A command answering the pose set captured at t_m takes effect at t_a = t_m + L (L =
``controller.actuation_delay_s``; the pose stamp is the exposure, so L covers the cameras'
latency too). Over [t_m, t_a] each robot still runs the commands sent before: the one in force
at s is the newest with apply_at ≤ s, zero if there is none or once s passes its apply_at +
timeout (the driver stops a robot whose commands stop coming). With those segments (τ_j, l_j,
r_j) the pose is advanced piecewise on exact arcs (``khepera.kinematics.advance_arcs``, the
emulated world's own kinematics):

    pose ← advance_arcs(pose, (l_j, r_j), b_i, τ_j),   v = (l + r)/2,  ω = (r − l)/(2 b_i).

The commands are quantised to speed units and the world (and the firmware) applies the same
units, so on a noiseless world the prediction is exact. The target is extrapolated with its
velocity estimate, c + v h with h = t_a − t_m, but not past the next waypoint, where it stops.
"""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Sequence

import numpy as np

from nsblab.config.schema import Lab
from nsblab.controller.mission import Mission
from nsblab.khepera.kinematics import advance_arcs


@dataclasses.dataclass(frozen=True)
class Sent:
    """A command as sent: the instant it takes effect (s, the pose stamps' clock), rim speeds
    (m/s)."""

    apply_at: float
    left: float
    right: float


class CommandHistory:
    """Per robot the commands sent, in order of their instants, for ``keep_s`` seconds back."""

    def __init__(self, robot_ids: Sequence[int], keep_s: float = 2.0) -> None:
        self.keep_s = keep_s
        self._sent: dict[int, list[Sent]] = {int(i): [] for i in robot_ids}
        self._instants: dict[int, list[float]] = {int(i): [] for i in robot_ids}  # apply_at

    def record(self, robot_id: int, apply_at: float, left: float, right: float) -> None:
        """A command for ``robot_id`` taking effect at ``apply_at``; a re-plan (an instant at or
        before a queued one) supersedes the queued ones, as the driver does."""
        sent, instants = self._sent[robot_id], self._instants[robot_id]
        while instants and instants[-1] >= apply_at:
            sent.pop()
            instants.pop()
        sent.append(Sent(apply_at, left, right))
        instants.append(apply_at)
        # Keep the newest command older than the horizon: it may still be in force.
        cut = max(0, bisect.bisect_left(instants, apply_at - self.keep_s) - 1)
        del sent[:cut], instants[:cut]

    def sent(self, robot_id: int) -> list[Sent]:
        return list(self._sent[robot_id])

    def changes(self, robot_id: int, t0: float, t1: float, timeout_s: float) -> list[float]:
        """The instants inside (t0, t1) at which the robot's speeds may change: a command taking
        effect, or the newest one timing out."""
        instants = self._instants[robot_id]
        first = max(0, bisect.bisect_right(instants, t0) - 1)  # the one in force at t0 on
        ends = (at for a in instants[first:] for at in (a, a + timeout_s))
        return [at for at in ends if t0 < at < t1]

    def in_force(self, robot_id: int, s: float, timeout_s: float) -> tuple[float, float]:
        """The speeds at instant s (the newest command with apply_at ≤ s), zero if none or
        timed out."""
        k = bisect.bisect_right(self._instants[robot_id], s) - 1
        if k < 0:
            return (0.0, 0.0)
        command = self._sent[robot_id][k]
        if s >= command.apply_at + timeout_s:
            return (0.0, 0.0)
        return (command.left, command.right)


class Predictor:
    """The poses and target a command will meet at its instant, from a lab's kinematics."""

    def __init__(self, lab: Lab, history: CommandHistory | None = None) -> None:
        self._half_axle = {r.id: r.half_axle_m for r in lab.robots}
        self.timeout_s = lab.controller.command_timeout_periods * lab.period_s
        self.history = history or CommandHistory(list(self._half_axle), keep_s=2.0)

    def poses_at(
        self, poses: np.ndarray, ids: Sequence[int], t_measured: float, t_apply: float
    ) -> np.ndarray:
        """Poses (l, 3) of robots ``ids`` at t_apply from those measured at t_measured.

        The team moves together between the instants where any robot's speeds change (they
        share their commands' instants), one vectorised arc per interval."""
        history, timeout = self.history, self.timeout_s
        out = np.array(poses, dtype=float).reshape(-1, 3)
        half_axle = np.array([self._half_axle[i] for i in ids])
        changes = {t_measured}
        for robot_id in ids:
            changes.update(history.changes(robot_id, t_measured, t_apply, timeout))
        instants = sorted(changes)
        for start, end in zip(instants, [*instants[1:], t_apply], strict=True):
            if end > start:
                wheels = np.array([history.in_force(i, start, timeout) for i in ids]).reshape(-1, 2)
                out = advance_arcs(out, wheels, half_axle, end - start)
        return out

    @staticmethod
    def target_at(
        target: np.ndarray,
        velocity: np.ndarray,
        t_measured: float,
        t_apply: float,
        waypoint: np.ndarray | None = None,
    ) -> np.ndarray:
        """c + v h (h = t_apply − t_measured), stopping at ``waypoint`` if it comes first."""
        target = np.asarray(target, dtype=float)
        shift = np.asarray(velocity, dtype=float) * max(0.0, t_apply - t_measured)
        travel = float(np.hypot(*shift))
        if waypoint is not None and travel > 0:
            gap = float(np.hypot(*(np.asarray(waypoint, dtype=float) - target)))
            if gap < travel:
                shift = shift * (gap / travel)
        return target + shift


def next_waypoint(mission: Mission) -> np.ndarray | None:
    """The waypoint the target is heading for, None once it has arrived."""
    if mission.arrived:
        return None
    return mission.waypoints[mission.next_waypoint]
