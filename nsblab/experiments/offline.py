"""Offline simulation: the NSB controller driving the simulated world, faster than real time.

One step of period T = ``lab.period_s`` (70 ms) at time t_k = k T:

1. measure: the exact axle-centre poses C_i and the target position c (and the target velocity
   over the last period, what the vision's finite difference gives) at t_k;
2. the mission machine (``mission.py``) judges entrapment on the control points P and decides
   whether the target should be moving;
3. the controller answers the poses with wheel rim speeds (quantised to 8 mm/s, inside limits);
4. the world applies them through ``World.set_wheel_speeds`` (quantised and clamped to the
   robot's physical limit, ±127 units ≈ ±1 m/s, as the firmware does — not to the controller's
   wheel limits) and integrates exact arcs over [t_k, t_{k+1}]. So ``none``, whose raw sum the
   controller clips only at that physical limit, drives as fast as a real robot would.

With ``delay_s`` = D > 0 the speeds computed from the poses of t_k take effect at t_k + D
(zero before the first), like the live loop's ``controller.actuation_delay_s``: the world runs
to each such instant and switches the wheels there. With ``compensation="predict"`` the
controller steps on the state predicted for t_k + D (``controller.prediction``: the measured
poses advanced on exact arcs by the commands already scheduled, the target by its velocity);
with ``"none"`` on the measured one. The task errors recorded (and fed to the next step's
``errors_below``) are always those of the measured (true) state at t_k, for the phase's tasks.

Every step is recorded in a trace (arrays keyed by name, saved as NPZ) from which ``summarize``
computes the run's metrics; the speeds in it are measured on the world (applied wheel speeds and
the P speed they give), not taken from the controller's output.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from nsblab.config.loader import validate_config
from nsblab.config.schema import PROJECTIONS, SATURATION_METHODS, SATURATION_SPACES, Lab
from nsblab.controller.controller import Controller
from nsblab.controller.mission import Mission
from nsblab.controller.prediction import Predictor, next_waypoint
from nsblab.errors import UserError
from nsblab.experiments.metrics import run_config, run_summary
from nsblab.experiments.trace import Trace, save_trace, trace_constants
from nsblab.khepera.kinematics import control_points, to_wheels
from nsblab.sim_backend.world import World, overlapping_robots, random_start_poses, start_poses

SCENARIOS = ("paper-escort",)
COMPENSATIONS = ("predict", "none")
MAX_DELAY_S = 1.0
_SAME_INSTANT_S = 1e-9  # instants closer than this are one (t_k + D against the grid k T)


@dataclasses.dataclass
class SimSetup:
    """Everything a run depends on; ``prepare`` builds and checks one."""

    lab: Lab
    poses: np.ndarray  # start poses (l, 3) of the axle centres
    method: str
    space: str
    projection: str
    duration_s: float
    scenario: str = "paper-escort"
    seed: int | None = None
    delay_s: float = 0.0
    config_source: str = "paper"
    compensation: str = "predict"
    mission: str | None = None  # the mission's name (a mission file's stem), None: the lab's

    def with_saturation(self, method: str, space: str) -> SimSetup:
        return dataclasses.replace(self, method=method, space=space)

    def with_delay(self, delay_s: float, compensation: str) -> SimSetup:
        return dataclasses.replace(self, delay_s=delay_s, compensation=compensation)

    def describe(self) -> dict[str, Any]:
        """The configuration used, as written into ``summary.json`` (``metrics.run_config``)."""
        return run_config(
            self.lab,
            "offline",
            mission=self.mission,
            duration_s=self.duration_s,
            method=self.method,
            space=self.space,
            projection=self.projection,
            seed=self.seed,
            delay_s=self.delay_s,
            compensation=self.compensation,
            start_poses=self.poses,
            source=self.config_source,
        )


@dataclasses.dataclass
class SimResult:
    setup: SimSetup
    trace: dict[str, np.ndarray]
    summary: dict[str, Any]
    mission_events: list[tuple[float | None, str]] = dataclasses.field(default_factory=list)


# --- set-up and validation ------------------------------------------------------------------


def check_saturation(method: str, space: str, projection: str) -> None:
    """Raise a ``UserError`` naming the valid choices for an unknown method, space or projection."""
    for what, value, valid in (
        ("saturation method", method, SATURATION_METHODS),
        ("saturation space", space, SATURATION_SPACES),
        ("projection", projection, PROJECTIONS),
    ):
        if value not in valid:
            raise UserError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")


def team_of(lab: Lab, n: int) -> Lab:
    """The lab with n robots (ids and marker ids 1..n) built from its ``robot_defaults``."""
    if n < 1:
        raise UserError(f"--robots must be at least 1, got {n}")
    data = lab.model_dump(mode="python")
    data["robot_defaults"] = dict(lab.robot_defaults)
    data["robots"] = [{"id": i, "marker_id": i, "link": "loop://"} for i in range(1, n + 1)]
    return validate_config(data, source=f"{lab.lab} with {n} robots")


def prepare(
    lab: Lab,
    *,
    scenario: str = "paper-escort",
    method: str | None = None,
    space: str | None = None,
    projection: str | None = None,
    robots: int | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
    delay_s: float = 0.0,
    config_source: str = "paper",
    compensation: str = "predict",
    mission: str | None = None,
) -> SimSetup:
    """Check the choices and build the team and its start poses.

    ``robots``/``seed`` give random non-overlapping start poses (``random_start_poses``): with
    ``robots`` equal to the lab's team (or only ``seed``) the configured robots are kept, else the
    team is rebuilt from ``robot_defaults``. Otherwise the configured start poses are used and
    must not overlap. Every bad choice raises ``UserError`` with a one-line reason.
    """
    if scenario not in SCENARIOS:
        raise UserError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
    method = method or lab.controller.saturation.method
    space = space or lab.controller.saturation.space
    projection = projection or lab.controller.projection
    check_saturation(method, space, projection)
    duration = lab.mission.duration_s if duration_s is None else duration_s
    if not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration must be a positive number of seconds, got {duration_s}")
    check_delay(delay_s, compensation)
    if robots is not None and robots != len(lab.robots):
        lab = team_of(lab, robots)
    if robots is not None or seed is not None:
        seed = 0 if seed is None else seed
        try:
            poses = random_start_poses(lab, seed)
        except ValueError as exc:
            raise UserError(str(exc)) from exc
    else:
        poses = start_poses(lab)
    _check_no_overlap(lab, poses)
    return SimSetup(
        lab,
        poses,
        method,
        space,
        projection,
        float(duration),
        scenario,
        seed,
        float(delay_s),
        config_source,
        compensation,
        mission,
    )


def check_delay(delay_s: float, compensation: str, option: str = "--delay") -> None:
    """Raise a ``UserError`` for a delay outside 0..MAX_DELAY_S or an unknown compensation."""
    if not (math.isfinite(delay_s) and 0 <= delay_s <= MAX_DELAY_S):
        raise UserError(f"{option} must be 0..{MAX_DELAY_S:g} s, got {delay_s:g}")
    if compensation not in COMPENSATIONS:
        raise UserError(f"unknown compensation {compensation!r}; valid: {', '.join(COMPENSATIONS)}")


def _check_no_overlap(lab: Lab, poses: np.ndarray) -> None:
    pair = overlapping_robots(lab, poses)
    if pair is None:
        return
    a, b = (lab.robots.index(lab.robot(i)) for i in pair)
    gap = float(np.hypot(*(poses[a, :2] - poses[b, :2])))
    reach = lab.robots[a].body_radius_m + lab.robots[b].body_radius_m
    raise UserError(
        f"robots {pair[0]} and {pair[1]} start overlapping: their centres are {gap:.3f} m apart,"
        f" less than the {reach:.3f} m their bodies need"
    )


def formation_notes(lab: Lab) -> list[str]:
    """Warnings about a mission that cannot succeed as configured (printed, not fatal)."""
    n = len(lab.robots)
    widest = 2 * max(r.body_radius_m for r in lab.robots)
    if n > 1 and lab.polygon_edge_m < widest:
        return [
            f"{n} robots cannot stand on a {lab.controller.radius_m:.2f} m circle without touching:"
            f" its polygon edge {lab.polygon_edge_m:.3f} m is shorter than a body ({widest:.3f} m)"
        ]
    return []


# --- the loop -------------------------------------------------------------------------------


def simulate(setup: SimSetup, stop_when_done: float | None = None) -> SimResult:
    """Run one scenario for ``setup.duration_s`` simulated seconds (or until ``stop_when_done``
    s after the mission's last phase was entered); return trace and summary."""
    lab = setup.lab
    world = World(lab, setup.poses)
    mission = Mission(lab)
    controller = Controller(
        lab, method=setup.method, space=setup.space, projection=setup.projection, mission=mission
    )
    period, delay = lab.period_s, setup.delay_s
    predictor = Predictor(lab)  # its history is also the schedule of the commands to apply
    predict = delay > 0 and setup.compensation == "predict"
    steps = max(1, math.ceil(setup.duration_s / period - 1e-9))
    recorder = _Recorder(lab, mission.state_names, controller.task_names)
    schedule: list[tuple[float, np.ndarray]] = []  # (apply_at, wheels) not yet applied
    mission.start()
    route, errors = mission.route_version, {}
    wall = time.perf_counter()
    for k in range(steps):
        t = k * period  # not the world's running sum, so times print as 8.26, not 8.2600…014
        measured = world.poses.copy()
        target = world.target.position.copy()
        velocity = world.target.velocity.copy()
        mission.update(t, measured, target, errors=errors)
        if mission.route_version != route:  # a phase with its own route, or a move request
            route = mission.route_version
            world.target.waypoints = [w.copy() for w in mission.waypoints[mission.next_waypoint :]]
            world.target.speed_m_s = mission.speed_m_s
        if mission.target_should_move:
            world.target.moving = True
        elif not mission.drive or _interrupted(mission):
            world.target.moving = False
        state, goal = measured, target
        if predict:
            state = predictor.poses_at(measured, world.ids, t, t + delay)
            goal = predictor.target_at(target, velocity, t, t + delay, next_waypoint(mission))
        started = time.perf_counter_ns()
        out = controller.step(state, goal, target_velocity=velocity, phase=mission.phase_index)
        step_us = (time.perf_counter_ns() - started) / 1e3
        command = out.wheel_speeds if mission.drive else np.zeros_like(out.wheel_speeds)
        if delay == 0:
            _set_wheels(world, command)
        else:
            schedule.append((t + delay, command))
            for robot_id, (left, right) in zip(world.ids, command, strict=True):
                predictor.history.record(robot_id, t + delay, float(left), float(right))
        errors = (
            out.errors
            if state is measured
            else controller.task_errors(measured, target, velocity, phase=mission.phase_index)
        )
        recorder.add(t, measured, target, world, out, command, mission, step_us, errors, state)
        _advance(world, schedule, (k + 1) * period)
        if stop_when_done is not None and _done_for(mission, t, stop_when_done):
            break
    wall = time.perf_counter() - wall
    trace = recorder.arrays()
    events = list(mission.events)
    summary = run_summary(
        trace, lab, setup.describe(), events=events, notes=formation_notes(lab), wall_time_s=wall
    )
    return SimResult(setup, trace, summary, events)


def _done_for(mission: Mission, t: float, seconds: float) -> bool:
    """The mission has been in its last phase for ``seconds`` at t (or has stopped)."""
    if mission.state == "stopped":
        return True
    return mission.done_at is not None and t - mission.done_at >= seconds - 1e-9


def _set_wheels(world: World, wheels: np.ndarray) -> None:
    for i, (left, right) in enumerate(wheels):
        world.set_wheel_speeds(i, float(left), float(right))


def _advance(world: World, schedule: list[tuple[float, np.ndarray]], t_end: float) -> None:
    """Run the world to t_end, switching the wheels at each scheduled instant on the way (those
    at t_end too: a command due at a sample is in force at it)."""
    while schedule and schedule[0][0] <= t_end + _SAME_INSTANT_S:
        apply_at, wheels = schedule.pop(0)
        _advance_to(world, apply_at)
        _set_wheels(world, wheels)
    _advance_to(world, t_end)


def _advance_to(world: World, t: float) -> None:
    # A sliver of a step (t_k + D a rounding error off the grid) would make the target's
    # velocity, position change over dt, meaningless.
    if t - world.t > _SAME_INSTANT_S:
        world.advance_to(t)


def _interrupted(mission: Mission) -> bool:
    """A phase that does not move the target entered before the route was done: it stops.

    (After arrival the simulated target runs out its last centimetre, as it always has.)"""
    return mission.phase is not None and not mission.phase.moves and not mission.arrived


class _Recorder:
    """Collects one row per step and stacks them into the trace arrays.

    The trace's tasks are the union of the phases' (``task_names``); a task that is not in a
    step's phase has error and α NaN and task velocity 0 in that row."""

    def __init__(self, lab: Lab, state_names: tuple[str, ...], task_names: list[str]) -> None:
        self.lab = lab
        self.state_names = state_names
        self.task_names = list(task_names)
        self.rows: dict[str, list] = {}
        robots = lab.robots
        self.delta_p = np.array([r.delta_p_m for r in robots])
        self.ratio = np.array([r.half_axle_m / r.delta_p_m for r in robots])  # b / Δ_P

    def add(
        self,
        t: float,
        poses: np.ndarray,
        target: np.ndarray,
        world: World,
        out: Any,
        command: np.ndarray,
        mission: Mission,
        step_us: float,
        errors: dict[str, float],
        stepped: np.ndarray,
    ) -> None:
        """``poses`` as measured; ``stepped`` the state the controller stepped on (predicted or
        measured), whose headings turn its v_P into wheel demands; ``errors`` of the measured,
        for the phase's tasks (on the trace's union of tasks: NaN for the others)."""
        velocities, alpha, errors_row = _on_union(out, self.task_names, errors)
        row = {
            "t": t,
            "poses": poses,
            "p": control_points(poses, self.delta_p),
            "target": target,
            "target_velocity": world.target.velocity.copy(),
            "task_velocities": velocities,
            "alpha": alpha,
            "beta": float(out.beta),
            "p_velocity": np.asarray(out.p_velocity, dtype=float),
            # Eq. (12) of the final v_P before quantisation and clamping: what an unmanaged
            # command asks of the motors.
            "wheel_demand": to_wheels(
                np.asarray(out.p_velocity, dtype=float),
                np.cos(stepped[:, 2]),
                np.sin(stepped[:, 2]),
                self.ratio,
            ),
            "wheel_cmd": np.asarray(command, dtype=float),
            "wheel_applied": world.wheel_speeds.copy(),
            "p_speed": world.control_point_speeds(),
            "errors": errors_row,
            "state": self.state_names.index(mission.state),
            "entrapped": mission.entrapped,
            "entrapment_error": mission.last.worst if mission.last else math.nan,
            "target_arrived": mission.target_arrived_at is not None,
            "step_us": step_us,
        }
        for key, value in row.items():
            self.rows.setdefault(key, []).append(value)

    def arrays(self) -> Trace:
        trace = {key: np.asarray(values) for key, values in self.rows.items()}
        trace.update(trace_constants(self.lab, self.task_names))
        return trace


def _on_union(
    out: Any, names: list[str], step_errors: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(task velocities, α, errors) of one step on the trace's task list; ``step_errors`` by
    the step's task names."""
    velocities = np.asarray(out.task_velocities, dtype=float)
    alpha = np.asarray(out.alpha, dtype=float)
    errors = np.array([step_errors[name] for name in out.task_names], dtype=float)
    if list(out.task_names) == names:
        return velocities, alpha, errors
    rows = [names.index(name) for name in out.task_names]
    full_v = np.zeros((len(names), *velocities.shape[1:]))
    full_a, full_e = np.full(len(names), math.nan), np.full(len(names), math.nan)
    full_v[rows], full_a[rows], full_e[rows] = velocities, alpha, errors
    return full_v, full_a, full_e


# --- files ----------------------------------------------------------------------------------


def write_run(result: SimResult, out_dir: Path) -> list[Path]:
    """Write ``summary.json`` and ``trace.npz`` of one run into out_dir; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary_path, trace_path = out_dir / "summary.json", out_dir / "trace.npz"
    summary_path.write_text(json.dumps(result.summary, indent=2, allow_nan=False) + "\n", "utf-8")
    save_trace(result.trace, trace_path)
    return [summary_path, trace_path]
