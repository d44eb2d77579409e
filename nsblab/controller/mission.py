"""The escort mission: a small state machine shared by the offline simulation and the live node.

States::

    waiting ──start()──▶ entrapping ──start rule──▶ escorting ──arrived and entrapped──▶ done
       ▲                      │  ▲                       │                              │
       └──── stop() from any state goes to ``stopped``; start() from there begins anew ─┘

``pause()``/``resume()`` freeze the machine without leaving its state: while paused the robots
are held still (``drive`` is False) and the target is not told to move.

**Entrapment** is measured on the control points P (the points the controller steers, Δ_P ahead
of the axle centre C along the heading), never on C, so the criterion and the tasks agree. With
l robots, target c, circle radius r = ``controller.radius_m`` and tolerance
ε = ``mission.entrapment_tolerance_m`` (1 cm), the team is entrapped when

* every robot is near the circle:        | ‖P_i − c‖ − r | ≤ ε  for every i,
* the centroid is on the target:         ‖(1/l) Σ P_i − c‖ ≤ ε,
* every polygon edge has its length:     | ‖P_{j+1} − P_j‖ − 2 r sin(π/l) | ≤ ε,

the edges joining robots consecutive in polar angle around c (as the polygon task orders them).

**Start rule** (``mission.start_moving``): the target sets off when the team is first entrapped
(``entrapped``), at once (``immediately``) or ``start_after_s`` seconds after start
(``after``, counted on the mission clock, pauses included).

**Arrival**: the target has *arrived* when it has come within ``mission.arrival_tolerance_m`` of
each waypoint in turn (so a route that returns to its start is not over at the start; a target
moving at 2 cm/s spends ~14 samples of 70 ms inside a 1 cm tolerance); the time of that is
``target_arrived_at`` (the summary's ``destination_reached_time_s``). The mission is **done** at
the first instant after arrival at which the team is entrapped around the target again
(``done_at``).

**Snapshot**: ``snapshot()`` is the machine as a JSON-able dict (state, pause, route, the next
waypoint's index, the event times and the clock ``t``, all on the mission clock);
``restore(data)`` takes one back, or raises ValueError naming what makes it impossible (an
unknown state, a waypoint index past the route, an event time after ``t``, …) and leaves the
mission unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from nsblab.config.schema import Lab
from nsblab.khepera.kinematics import control_points


class MachineState(str, Enum):
    """The escort machine's own states (the bus reports them, plus paused and e-stop, as the
    mission phase)."""

    WAITING = "waiting"
    ENTRAPPING = "entrapping"
    ESCORTING = "escorting"
    DONE = "done"
    STOPPED = "stopped"


#: Integer codes of the states, for traces (index into this tuple).
STATE_NAMES: tuple[str, ...] = tuple(s.value for s in MachineState)
_ACTIVE = (MachineState.ENTRAPPING, MachineState.ESCORTING, MachineState.DONE)


def polar_order(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Indices of the points sorted by polar angle atan2(y − c_y, x − c_x) around the centre."""
    offset = np.asarray(points) - np.asarray(centre)
    return np.argsort(np.arctan2(offset[:, 1], offset[:, 0]), kind="stable")


def polygon_edges(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Lengths (m) of the l edges joining robots consecutive in polar angle, closing the loop."""
    ordered = np.asarray(points)[polar_order(points, centre)]
    if len(ordered) < 2:
        return np.zeros(0)
    return np.hypot(*(np.roll(ordered, -1, axis=0) - ordered).T)


@dataclass(frozen=True)
class Entrapment:
    """How far a formation is from entrapping the target; every error is in metres."""

    radial_errors: np.ndarray  # | ‖P_i − c‖ − r |, per robot in input order
    centroid_error: float  # ‖mean P − c‖
    edge_errors: np.ndarray  # | edge_j − 2 r sin(π/l) |, in polar order
    tolerance: float

    @property
    def worst(self) -> float:
        """The largest of all the errors (m)."""
        parts = [self.radial_errors, self.edge_errors, np.array([self.centroid_error])]
        return float(np.concatenate(parts).max())

    @property
    def ok(self) -> bool:
        return self.worst <= self.tolerance


def entrapment(
    points: np.ndarray, target: np.ndarray, radius_m: float, tolerance_m: float
) -> Entrapment:
    """Evaluate the entrapment criterion on control points (l, 2) around the target (2,)."""
    points = np.asarray(points, dtype=float)
    target = np.asarray(target, dtype=float)
    n = len(points)
    radial = np.abs(np.hypot(*(points - target).T) - radius_m)
    centroid = float(np.hypot(*(points.mean(axis=0) - target)))
    edge = 2.0 * radius_m * math.sin(math.pi / n)
    edges = np.abs(polygon_edges(points, target) - edge) if n > 1 else np.zeros(0)
    return Entrapment(radial, centroid, edges, tolerance_m)


@dataclass
class Mission:
    """The escort mission of one lab: call ``start()``, then ``update`` at every pose sample.

    ``update(t, poses, target_position)`` takes the mission clock t (s), the measured axle-centre
    poses (l, 3) and the measured target position (2,), and returns the new state. ``drive`` says
    whether the controller should drive the robots; ``target_should_move`` whether the target
    should be travelling along ``waypoints``.
    """

    lab: Lab
    state: MachineState = MachineState.WAITING
    paused: bool = False
    waypoints: list[np.ndarray] = field(default_factory=list)
    started_at: float | None = None
    entrapped_at: float | None = None  # first time the criterion held, any leg
    target_started_at: float | None = None
    target_arrived_at: float | None = None
    done_at: float | None = None
    entrapped: bool = False  # the criterion at the last update
    last: Entrapment | None = None
    t: float | None = None  # mission clock at the last update (s)
    events: list[tuple[float | None, str]] = field(default_factory=list)  # (t or None, what)
    _leg_t: float | None = None  # start of the current leg (start() or a move request)
    _leg_pending: bool = False
    _next_waypoint: int = 0

    def __post_init__(self) -> None:
        if not self.waypoints:
            self.waypoints = [np.array([w.x, w.y], dtype=float) for w in self.lab.mission.waypoints]
        self._delta_p = {r.id: r.delta_p_m for r in self.lab.robots}
        self._ids = [r.id for r in self.lab.robots]

    # --- commands ---------------------------------------------------------------------------

    def start(self) -> None:
        """Begin the mission (from ``waiting``, or anew from ``stopped``); the leg clock starts at
        the next ``update``."""
        if self.state not in (MachineState.WAITING, MachineState.STOPPED):
            return
        self._reset_times()
        self.state = MachineState.ENTRAPPING
        self.paused = False
        self._leg_pending = True
        self._log("start")

    def pause(self) -> None:
        if self.state in _ACTIVE and not self.paused:
            self.paused = True
            self._log("pause")

    def resume(self) -> None:
        if self.paused:
            self.paused = False
            self._log("resume")

    def stop(self) -> None:
        """End the mission: robots stopped, target not moved, until ``start()`` again."""
        if self.state is not MachineState.STOPPED:
            self.state = MachineState.STOPPED
            self.paused = False
            self._log("stop")

    def request_move(self, waypoints: Sequence[Sequence[float]]) -> None:
        """Send the target to new waypoints (m). While escorting it just re-routes; after
        ``done`` a new leg begins: the team entraps again and the start rule applies anew."""
        route = [np.asarray(w, dtype=float).reshape(2) for w in waypoints]
        if not route or not all(np.all(np.isfinite(w)) for w in route):
            raise ValueError("a move request needs at least one finite (x, y) waypoint")
        self.waypoints = route
        self._next_waypoint = 0
        self.target_arrived_at = None
        self.done_at = None
        if self.state is MachineState.DONE:
            self.state = MachineState.ENTRAPPING
            self.target_started_at = None
            self._leg_pending = True
        self._log(f"move to {[tuple(np.round(w, 3)) for w in route]}")

    # --- the machine ------------------------------------------------------------------------

    @property
    def drive(self) -> bool:
        """Whether the controller should drive the robots now (else they are held still)."""
        return self.state in _ACTIVE and not self.paused

    @property
    def active(self) -> bool:
        """Entrapping, escorting or done, paused or not."""
        return self.state in _ACTIVE

    @property
    def target_should_move(self) -> bool:
        return self.state is MachineState.ESCORTING and not self.paused and not self.arrived

    @property
    def arrived(self) -> bool:
        """The target has passed every waypoint of the current route."""
        return self._next_waypoint >= len(self.waypoints)

    def update(
        self,
        t: float,
        poses: np.ndarray,
        target_position: np.ndarray,
        robot_ids: Sequence[int] | None = None,
    ) -> MachineState:
        """Advance the machine with one pose sample taken at mission time t (s).

        ``robot_ids`` names the robots of ``poses`` (default: all the lab's robots, in order); a
        team that lost robots is judged on the robots it still has.
        """
        self.t = t
        if self.state not in _ACTIVE:
            return self.state
        if self._leg_pending:
            self._leg_t, self._leg_pending = t, False
            if self.started_at is None:
                self.started_at = t
        ids = self._ids if robot_ids is None else list(robot_ids)
        target = np.asarray(target_position, dtype=float)
        points = control_points(
            np.asarray(poses, dtype=float), np.array([self._delta_p[i] for i in ids])
        )
        self.last = entrapment(
            points, target, self.lab.controller.radius_m, self.lab.mission.entrapment_tolerance_m
        )
        self.entrapped = self.last.ok
        if self.entrapped and self.entrapped_at is None:
            self.entrapped_at = t
            self._log("entrapped")
        if self.paused:
            return self.state
        if self.state is MachineState.ENTRAPPING and self._start_rule(t):
            self.state = MachineState.ESCORTING
            self.target_started_at = t
            self._log("target sets off")
        if self.state is MachineState.ESCORTING:
            self._track_arrival(t, target)
            if self.arrived and self.entrapped:
                self.state = MachineState.DONE
                self.done_at = t
                self._log("done")
        return self.state

    def _start_rule(self, t: float) -> bool:
        rule = self.lab.mission.start_moving
        if rule == "immediately":
            return True
        if rule == "after":
            return self._leg_t is not None and t - self._leg_t >= self.lab.mission.start_after_s
        return self.entrapped

    def _track_arrival(self, t: float, target: np.ndarray) -> None:
        tolerance = self.lab.mission.arrival_tolerance_m
        while not self.arrived and (
            np.hypot(*(target - self.waypoints[self._next_waypoint])) <= tolerance
        ):
            self._next_waypoint += 1
        if self.arrived and self.target_arrived_at is None:
            self.target_arrived_at = t
            self._log("target arrived")

    def _reset_times(self) -> None:
        self.started_at = self.entrapped_at = self.target_started_at = None
        self.target_arrived_at = self.done_at = None
        self.entrapped, self.last, self._next_waypoint = False, None, 0

    def _log(self, what: str) -> None:
        self.events.append((self.t, what))

    # --- snapshot ---------------------------------------------------------------------------

    @property
    def next_waypoint(self) -> int:
        """Index in ``waypoints`` of the next one the target has to reach."""
        return self._next_waypoint

    def snapshot(self) -> dict[str, Any]:
        """The machine's state, JSON-able; ``restore`` takes it back."""
        return {
            "state": self.state.value,
            "paused": self.paused,
            "waypoints": [[float(x), float(y)] for x, y in self.waypoints],
            "next_waypoint": self._next_waypoint,
            "t": self.t,
            **{name: getattr(self, name) for name in _EVENT_TIMES},
            "leg_t": self._leg_t,
            "leg_pending": self._leg_pending,
        }

    def restore(self, data: Mapping[str, Any]) -> None:
        """Take back a ``snapshot()``; ValueError (the mission unchanged) if it is impossible."""
        try:
            snap = _Snapshot.model_validate(dict(data))
        except ValidationError as exc:
            err = exc.errors(include_url=False, include_input=False)[0]
            where = ".".join(map(str, err["loc"])) or "snapshot"
            raise ValueError(f"{where}: {str(err['msg']).removeprefix('Value error, ')}") from None
        self.state = MachineState(snap.state)
        self.paused = snap.paused
        self.waypoints = [np.array(w, dtype=float) for w in snap.waypoints]
        self._next_waypoint = snap.next_waypoint
        self.t = snap.t
        for name in _EVENT_TIMES:
            setattr(self, name, getattr(snap, name))
        self._leg_t, self._leg_pending = snap.leg_t, snap.leg_pending
        self.entrapped, self.last = False, None  # judged anew at the next update
        self._log("restored")


_EVENT_TIMES = ("started_at", "entrapped_at", "target_started_at", "target_arrived_at", "done_at")
_Time = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Snapshot(BaseModel):
    """A mission snapshot as ``restore`` accepts it: every field present and consistent."""

    model_config = ConfigDict(extra="forbid", strict=True)

    state: MachineState = Field(strict=False)  # its value, as the JSON file holds it
    paused: bool
    waypoints: list[
        Annotated[
            list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)
        ]
    ]
    next_waypoint: Annotated[int, Field(ge=0)]
    t: _Time | None
    started_at: _Time | None
    entrapped_at: _Time | None
    target_started_at: _Time | None
    target_arrived_at: _Time | None
    done_at: _Time | None
    leg_t: _Time | None
    leg_pending: bool

    @model_validator(mode="after")
    def _possible(self) -> _Snapshot:
        active = self.state in _ACTIVE
        if self.next_waypoint > len(self.waypoints):
            raise ValueError(
                f"next waypoint {self.next_waypoint} past a route of {len(self.waypoints)}"
            )
        if active and not self.waypoints:
            raise ValueError(f"{self.state.value} without a route")
        if self.paused and not active:
            raise ValueError(f"paused in {self.state.value}")
        if self.state in (MachineState.ESCORTING, MachineState.DONE) and (
            self.target_started_at is None
        ):
            raise ValueError(f"{self.state.value} but the target never set off")
        if self.state is MachineState.DONE and (
            self.done_at is None or self.next_waypoint < len(self.waypoints)
        ):
            raise ValueError("done before the target arrived")
        if active and not self.leg_pending and self.started_at is None:
            raise ValueError(f"{self.state.value} without a start time")
        times = {name: getattr(self, name) for name in (*_EVENT_TIMES, "leg_t")}
        late = [
            name
            for name, value in times.items()
            if value is not None and (self.t is None or value > self.t)
        ]
        if late:
            raise ValueError(f"{', '.join(late)} after the mission clock t={self.t}")
        return self
