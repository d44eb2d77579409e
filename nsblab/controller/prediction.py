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


Segment = tuple[float, float, float]  # (duration s, left m/s, right m/s)


class CommandHistory:
    """Per robot the commands sent, in order of their instants, for ``keep_s`` seconds back."""

    def __init__(self, robot_ids: Sequence[int], keep_s: float = 2.0) -> None:
        self.keep_s = keep_s
        self._sent: dict[int, list[Sent]] = {int(i): [] for i in robot_ids}

    def record(self, robot_id: int, apply_at: float, left: float, right: float) -> None:
        """A command for ``robot_id`` taking effect at ``apply_at``; a re-plan (an instant at or
        before a queued one) supersedes the queued ones, as the driver does."""
        sent = self._sent[robot_id]
        while sent and sent[-1].apply_at >= apply_at:
            sent.pop()
        sent.append(Sent(apply_at, left, right))
        # Keep the newest command older than the horizon: it may still be in force.
        cut = bisect.bisect_left([s.apply_at for s in sent], apply_at - self.keep_s)
        del sent[: max(0, cut - 1)]

    def sent(self, robot_id: int) -> list[Sent]:
        return list(self._sent[robot_id])

    def segments(self, robot_id: int, t0: float, t1: float, timeout_s: float) -> list[Segment]:
        """(duration, left, right) covering [t0, t1] in order: the command in force at each s."""
        ends = (at for s in self._sent[robot_id] for at in (s.apply_at, s.apply_at + timeout_s))
        instants = sorted({t0, *(at for at in ends if t0 < at < t1)})
        return [
            (end - start, *self._in_force(robot_id, start, timeout_s))
            for start, end in zip(instants, [*instants[1:], t1], strict=True)
            if end > start
        ]

    def _in_force(self, robot_id: int, s: float, timeout_s: float) -> tuple[float, float]:
        """The speeds at instant s (the newest command with apply_at ≤ s), zero if none or
        timed out."""
        sent = self._sent[robot_id]
        k = bisect.bisect_right([c.apply_at for c in sent], s) - 1
        if k < 0 or s >= sent[k].apply_at + timeout_s:
            return (0.0, 0.0)
        return (sent[k].left, sent[k].right)


class Predictor:
    """The poses and target a command will meet at its instant, from a lab's kinematics."""

    def __init__(self, lab: Lab, history: CommandHistory | None = None) -> None:
        self._half_axle = {r.id: r.half_axle_m for r in lab.robots}
        self.timeout_s = lab.controller.command_timeout_periods * lab.period_s
        self.history = history or CommandHistory(self._half_axle, keep_s=2.0)

    def poses_at(
        self, poses: np.ndarray, ids: Sequence[int], t_measured: float, t_apply: float
    ) -> np.ndarray:
        """Poses (l, 3) of robots ``ids`` at t_apply from those measured at t_measured."""
        out = np.array(poses, dtype=float).reshape(-1, 3)
        for row, robot_id in enumerate(ids):
            half_axle = np.array([self._half_axle[robot_id]])
            pose = out[row : row + 1]
            for duration, left, right in self.history.segments(
                robot_id, t_measured, t_apply, self.timeout_s
            ):
                pose = advance_arcs(pose, np.array([[left, right]]), half_axle, duration)
            out[row] = pose[0]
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
