"""A mission as data: a state machine over the lab's phases, shared by the offline simulation
and the live node.

States::

    waiting ──start()──▶ phase 1 ──until──▶ phase 2 ──until──▶ … ──▶ last phase
       ▲                      │                                          │
       └──── stop() from any state goes to ``stopped``; start() from there begins anew ─┘

The phases are ``lab.mission.phase_list()`` (config/schema.py): each names its task hierarchy,
the target's motion (still, the route, a route of its own, free) and the condition ``until``
(config/mission.py) that ends it, and ``then`` where to go. The paper's escort is the three
phases entrapping (until ``entrapped``, the start rule), escorting (the route, until arrived and
entrapped) and done. ``pause()``/``resume()`` freeze the machine without leaving its phase:
while paused the robots are held still (``drive`` is False) and the target is not told to move.

**Entrapment** is measured on the control points P (the points the controller steers, Δ_P ahead
of the axle centre C along the heading), never on C, so the criterion and the tasks agree. With
l robots, target c, circle radius r = ``controller.radius_m`` and tolerance
ε = ``mission.entrapment_tolerance_m`` (1 cm), the team is entrapped when

* every robot is near the circle:        | ‖P_i − c‖ − r | ≤ ε  for every i,
* the centroid is on the target:         ‖(1/l) Σ P_i − c‖ ≤ ε,
* every polygon edge has its length:     | ‖P_{j+1} − P_j‖ − 2 r sin(π/l) | ≤ ε,

the edges joining robots consecutive in polar angle around c (as the polygon task orders them).

**Phase clock**: a phase entered by ``start()`` or a move request starts its clock at the next
``update``; one entered because the previous phase's condition held starts it then. Within one
update the machine enters phases for as long as their conditions hold (at most once each), so
the escort goes entrapping → escorting → done in the update where all three hold.

**Arrival**: in a phase whose target moves, the target has *arrived* when it has come within
``mission.arrival_tolerance_m`` of each waypoint in turn (so a route that returns to its start
is not over at the start; a target moving at 2 cm/s spends ~14 samples of 70 ms inside a 1 cm
tolerance); the time of that is ``target_arrived_at`` (the summary's
``destination_reached_time_s``). ``target_started_at`` is the first entry into a moving phase and
``done_at`` the entry into the last phase.

**Snapshot**: ``snapshot()`` is the machine as a JSON-able dict (state, pause, route, the next
waypoint's index, the event times, the phase clock, what the conditions have held since, and a
fingerprint of the mission, all on the mission clock); ``restore(data)`` takes one back, or
raises ValueError naming what makes it impossible (an unknown state, a waypoint index past the
route, an event time after ``t``, another mission's snapshot, …) and leaves the mission
unchanged. A snapshot without the phase fields (older nodes) takes the phase from its state.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, model_validator

from nsblab.config.mission import Condition
from nsblab.config.schema import Lab, Phase, PhaseRoute
from nsblab.khepera.kinematics import control_points


class MachineState(str, Enum):
    """The escort's states: the machine's own (waiting, stopped) and the paper escort's phases
    (equal to the phase names as strings; the bus reports them, plus paused and e-stop)."""

    WAITING = "waiting"
    ENTRAPPING = "entrapping"
    ESCORTING = "escorting"
    DONE = "done"
    STOPPED = "stopped"


#: Integer codes of the escort's states, for traces (index into this tuple); a mission's own
#: are ``Mission.state_names``.
STATE_NAMES: tuple[str, ...] = tuple(s.value for s in MachineState)


def mission_state_names(lab: Lab) -> tuple[str, ...]:
    """A trace's state codes for the lab's mission: waiting, its phases, stopped."""
    phases = [p.name for p in lab.mission.phase_list()]
    return (MachineState.WAITING.value, *phases, MachineState.STOPPED.value)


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
    """The mission of one lab: call ``start()``, then ``update`` at every pose sample.

    ``update(t, poses, target_position, robot_ids, errors)`` takes the mission clock t (s), the
    measured axle-centre poses (l, 3), the measured target position (2,) and the task errors of
    the last control cycle (by label), and returns the new state: ``waiting``, a phase name or
    ``stopped``. ``drive`` says whether the controller should drive the robots;
    ``target_should_move`` whether the target should be travelling along ``waypoints``.
    """

    lab: Lab
    state: str = MachineState.WAITING.value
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
    phase_index: int | None = None  # into ``phases``; None while waiting or stopped
    phase_t0: float | None = None  # the phase clock's start (s)
    held_since: dict[str, float] = field(default_factory=dict)  # condition path → since (s)
    next_requested: bool = False  # an operator's ``next`` in this phase
    route_version: int = 0  # counts route changes, so a simulated target can follow them
    _leg_pending: bool = False  # the phase clock starts at the next update
    _next_waypoint: int = 0
    _errors: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.phases = self.lab.mission.phase_list()
        self.names = [p.name for p in self.phases]
        if not self.waypoints:
            self.waypoints = _route(self.lab.mission.waypoints)
        self._delta_p = {r.id: r.delta_p_m for r in self.lab.robots}
        self._ids = [r.id for r in self.lab.robots]

    @property
    def state_names(self) -> tuple[str, ...]:
        """Integer codes of the states, for traces: waiting, the phases, stopped."""
        return mission_state_names(self.lab)

    @property
    def phase(self) -> Phase | None:
        return None if self.phase_index is None else self.phases[self.phase_index]

    @property
    def speed_m_s(self) -> float:
        """The target's speed along the current route (m/s)."""
        own = self.phase.target if self.phase is not None else None
        speed = own.speed_m_s if isinstance(own, PhaseRoute) else None
        return speed or self.lab.mission.target_speed_m_s

    # --- commands ---------------------------------------------------------------------------

    def start(self) -> None:
        """Begin the mission (from ``waiting``, or anew from ``stopped``); the phase clock starts
        at the next ``update``."""
        if self.active:
            return
        self._reset_times()
        self.paused = False
        self._enter(0, None)
        self._log("start")

    def pause(self) -> None:
        if self.active and not self.paused:
            self.paused = True
            self._log("pause")

    def resume(self) -> None:
        if self.paused:
            self.paused = False
            self._log("resume")

    def stop(self) -> None:
        """End the mission: robots stopped, target not moved, until ``start()`` again."""
        if self.state != MachineState.STOPPED:
            self.state, self.phase_index = MachineState.STOPPED.value, None
            self.paused = False
            self._log("stop")

    def next_phase(self) -> str:
        """An operator's ``next``: '' if the current phase's condition counts it, else why not.

        The phase ends at the next ``update`` (its condition then holds, ``operator`` in it)."""
        phase = self.phase
        if phase is None:
            return f"no phase to end in {self.state}"
        if not phase.until.uses("operator"):
            return f"phase {phase.name!r} does not end on the operator (until {phase.until.text()})"
        self.next_requested = True
        self._log("next")
        return ""

    def request_move(self, waypoints: Sequence[Sequence[float]]) -> None:
        """Send the target to new waypoints (m). In a phase it re-routes; in the last phase of a
        mission with ``on_move`` (the escort: entrapping) a new leg begins there."""
        route = [np.asarray(w, dtype=float).reshape(2) for w in waypoints]
        if not route or not all(np.all(np.isfinite(w)) for w in route):
            raise ValueError("a move request needs at least one finite (x, y) waypoint")
        self.waypoints = route
        self._next_waypoint = 0
        self.route_version += 1
        self.target_arrived_at = None
        self.done_at = None
        again = self.lab.mission.move_phase()
        if self.phase_index == len(self.phases) - 1 and again is not None:
            self._enter(self.names.index(again), None)
            self.target_started_at = None
        self._log(f"move to {[tuple(np.round(w, 3)) for w in route]}")

    # --- the machine ------------------------------------------------------------------------

    @property
    def drive(self) -> bool:
        """Whether the controller should drive the robots now (else they are held still)."""
        return self.active and not self.paused

    @property
    def active(self) -> bool:
        """In a phase, paused or not."""
        return self.phase_index is not None

    @property
    def target_should_move(self) -> bool:
        phase = self.phase
        return phase is not None and phase.moves and not self.paused and not self.arrived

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
        errors: Mapping[str, float] | None = None,
    ) -> str:
        """Advance the machine with one pose sample taken at mission time t (s).

        ``robot_ids`` names the robots of ``poses`` (default: all the lab's robots, in order); a
        team that lost robots is judged on the robots it still has. ``errors`` are the task
        errors of the last control cycle, by label (for ``errors_below``).
        """
        self.t = t
        if not self.active:
            return self.state
        if self._leg_pending:
            self.phase_t0, self._leg_pending = t, False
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
        self._errors = dict(errors or {})
        for _ in range(len(self.phases)):
            phase = self.phase
            assert phase is not None and self.phase_index is not None
            if phase.moves:
                self._track_arrival(t, target)
            if not self._holds(phase.until, t):
                break
            then = phase.then
            if then == "stop":
                self.stop()
                break
            following = self.phase_index + 1 if then is None else self.names.index(then)
            if following >= len(self.phases):
                break  # the last phase stays
            self._enter(following, t)
        return self.state

    def _enter(self, index: int, t: float | None) -> None:
        """Enter phase ``index`` at t (None: its clock starts at the next update)."""
        self.phase_index, self.state = index, self.names[index]
        self.phase_t0, self._leg_pending = t, t is None
        self.held_since, self.next_requested, self._errors = {}, False, {}
        phase = self.phases[index]
        if isinstance(phase.target, PhaseRoute):
            self.waypoints = _route(phase.target.waypoints)
            self._next_waypoint, self.target_arrived_at = 0, None
            self.route_version += 1
        if t is None:
            return  # entered by a command, which logs itself
        last = index == len(self.phases) - 1
        if phase.moves and self.target_started_at is None:
            self.target_started_at = t
            self._log("target sets off")
        if last:
            self.done_at = t
            self._log("done")
        if not last and not (phase.moves and self.target_started_at == t):
            self._log(f"phase {phase.name}")

    def _holds(self, condition: Condition, t: float) -> bool:
        """Whether ``condition`` holds now, and has for its ``for_s``."""
        if condition.kind in ("all", "any"):
            parts = [self._holds(p, t) for p in condition.parts]  # every clock kept up
            now = all(parts) if condition.kind == "all" else any(parts)
        else:
            now = self._leaf(condition, t)
        if not condition.for_s:
            return now
        if not now:
            self.held_since.pop(condition.path, None)
            return False
        since = self.held_since.setdefault(condition.path, t)
        return t - since >= condition.for_s

    def _leaf(self, condition: Condition, t: float) -> bool:
        kind = condition.kind
        if kind == "entrapped":
            tolerance = condition.tolerance_m
            if tolerance is None or self.last is None:
                return self.entrapped
            return self.last.worst <= tolerance
        if kind == "arrived":
            return self.arrived
        if kind == "errors_below":
            return all(
                self._errors.get(name, math.inf) < bound for name, bound in condition.thresholds
            )
        if kind == "timeout_s":
            assert condition.timeout_s is not None
            return self.phase_t0 is not None and t - self.phase_t0 >= condition.timeout_s
        if kind == "operator":
            return self.next_requested
        return kind == "always"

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

    # --- for operators ----------------------------------------------------------------------

    def until_text(self) -> str:
        """What ends the current phase, in words ('' outside a phase)."""
        phase = self.phase
        if phase is None:
            return ""
        then = phase.then or (
            self.names[self.phase_index + 1]
            if self.phase_index is not None and self.phase_index + 1 < len(self.names)
            else ""
        )
        return f"until {phase.until.text()}" + (f", then {then}" if then else "")

    def progress_text(self) -> str:
        """How far the current phase's condition is: ``arrived ✓, entrapped ✗ (0.018 m)``."""
        phase = self.phase
        if phase is None:
            return ""
        parts = []
        for node in phase.until.nodes():
            if node.kind in ("all", "any", "never", "always"):
                continue
            ok = self._leaf(node, self.t if self.t is not None else 0.0)
            parts.append(f"{node.kind.removesuffix('_s')} {'✓' if ok else '✗'}{self._how(node)}")
        return ", ".join(parts)

    def _how(self, node: Condition) -> str:
        if node.kind == "entrapped" and self.last is not None:
            return f" ({self.last.worst:.3f} m)"
        if node.kind == "errors_below":
            return (
                " ("
                + ", ".join(f"{n} {self._errors.get(n, math.nan):.3g}" for n, _ in node.thresholds)
                + ")"
            )
        if node.kind == "timeout_s" and self.phase_t0 is not None and self.t is not None:
            return f" ({self.t - self.phase_t0:.1f} s)"
        return ""

    # --- snapshot ---------------------------------------------------------------------------

    @property
    def next_waypoint(self) -> int:
        """Index in ``waypoints`` of the next one the target has to reach."""
        return self._next_waypoint

    @property
    def fingerprint(self) -> str:
        """A hash of the phases and route settings: a snapshot belongs to this mission."""
        spec = self.lab.mission.model_dump(mode="json", exclude={"duration_s"})
        spec["phases"] = [p.model_dump(mode="json") for p in self.phases]
        return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()

    def snapshot(self) -> dict[str, Any]:
        """The machine's state, JSON-able; ``restore`` takes it back."""
        return {
            "state": self.state,
            "paused": self.paused,
            "waypoints": [[float(x), float(y)] for x, y in self.waypoints],
            "next_waypoint": self._next_waypoint,
            "t": self.t,
            **{name: getattr(self, name) for name in _EVENT_TIMES},
            "leg_t": self.phase_t0,
            "leg_pending": self._leg_pending,
            "phase": self.phase_index,
            "held_since": dict(self.held_since),
            "next_requested": self.next_requested,
            "fingerprint": self.fingerprint,
        }

    def restore(self, data: Mapping[str, Any]) -> None:
        """Take back a ``snapshot()``; ValueError (the mission unchanged) if it is impossible."""
        try:
            snap = _Snapshot.model_validate(dict(data), context={"mission": self})
        except ValidationError as exc:
            err = exc.errors(include_url=False, include_input=False)[0]
            where = ".".join(map(str, err["loc"])) or "snapshot"
            raise ValueError(f"{where}: {str(err['msg']).removeprefix('Value error, ')}") from None
        self.state = snap.state
        self.phase_index = self.names.index(snap.state) if snap.state in self.names else None
        self.paused = snap.paused
        self.waypoints = [np.array(w, dtype=float) for w in snap.waypoints]
        self._next_waypoint = snap.next_waypoint
        self.t = snap.t
        for name in _EVENT_TIMES:
            setattr(self, name, getattr(snap, name))
        self.phase_t0, self._leg_pending = snap.leg_t, snap.leg_pending
        self.held_since = dict(snap.held_since)
        self.next_requested = snap.next_requested
        self.entrapped, self.last = False, None  # judged anew at the next update
        self.route_version += 1
        self._log("restored")


def _route(points: Sequence[Any]) -> list[np.ndarray]:
    return [np.array([w.x, w.y], dtype=float) for w in points]


_EVENT_TIMES = ("started_at", "entrapped_at", "target_started_at", "target_arrived_at", "done_at")
_Time = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Snapshot(BaseModel):
    """A mission snapshot as ``restore`` accepts it: every field present and consistent, and
    of this mission (the phase fields may be missing in an older node's snapshot)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    state: str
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
    phase: Annotated[int, Field(ge=0)] | None = None
    held_since: dict[str, _Time] = {}
    next_requested: bool = False
    fingerprint: str | None = None

    @model_validator(mode="after")
    def _possible(self, info: ValidationInfo) -> _Snapshot:
        mission: Mission = info.context["mission"]
        names = mission.names
        if self.fingerprint is not None and self.fingerprint != mission.fingerprint:
            raise ValueError("mission changed since the snapshot")
        if self.state not in (MachineState.WAITING, MachineState.STOPPED, *names):
            raise ValueError(f"unknown state {self.state!r} (phases: {', '.join(names)})")
        active = self.state in names
        if self.phase is not None and (not active or names.index(self.state) != self.phase):
            raise ValueError(f"phase {self.phase} is not the state {self.state!r}")
        phase = mission.phases[names.index(self.state)] if active else None
        if self.next_waypoint > len(self.waypoints):
            raise ValueError(
                f"next waypoint {self.next_waypoint} past a route of {len(self.waypoints)}"
            )
        if phase is not None and phase.moves and not self.waypoints:
            raise ValueError(f"{self.state} without a route")
        if self.paused and not active:
            raise ValueError(f"paused in {self.state}")
        if phase is not None and phase.moves and self.target_started_at is None:
            raise ValueError(f"{self.state} but the target never set off")
        if active and names.index(self.state) == len(names) - 1 and self.done_at is None:
            raise ValueError(f"{self.state} (the last phase) without a time it was entered")
        if active and not self.leg_pending and self.started_at is None:
            raise ValueError(f"{self.state} without a start time")
        times = {name: getattr(self, name) for name in (*_EVENT_TIMES, "leg_t")}
        times.update({f"held_since.{k}": v for k, v in self.held_since.items()})
        late = [
            name
            for name, value in times.items()
            if value is not None and (self.t is None or value > self.t)
        ]
        if late:
            raise ValueError(f"{', '.join(late)} after the mission clock t={self.t}")
        return self
