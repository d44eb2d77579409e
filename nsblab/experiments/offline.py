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

With ``delay_periods=1`` the speeds computed from the poses of t_k are applied only over
[t_{k+1}, t_{k+2}] (zero before), like the live loop where capture, fusion, the controller and
the Bluetooth link take about one camera period before a command reaches the wheels.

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
from nsblab.errors import UserError
from nsblab.experiments.metrics import summarize
from nsblab.experiments.trace import Trace, save_trace, trace_constants
from nsblab.khepera.kinematics import control_points, to_wheels
from nsblab.sim_backend.world import World, overlapping_robots, random_start_poses, start_poses

SCENARIOS = ("paper-escort",)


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
    delay_periods: int = 0
    config_source: str = "paper"

    def with_saturation(self, method: str, space: str) -> SimSetup:
        return dataclasses.replace(self, method=method, space=space)

    def describe(self) -> dict[str, Any]:
        """The configuration used, as written into ``summary.json``."""
        return {
            "scenario": self.scenario,
            "config": self.config_source,
            "lab": self.lab.lab,
            "method": self.method,
            "space": self.space,
            "projection": self.projection,
            "robots": len(self.lab.robots),
            "robot_ids": [r.id for r in self.lab.robots],
            "v_max_m_s": max(r.v_max_m_s for r in self.lab.robots),
            "wheel_speed_max_m_s": max(
                max(-r.wheel_speed_min_m_s, r.wheel_speed_max_m_s) for r in self.lab.robots
            ),
            "wheel_speed_physical_max_m_s": max(
                r.wheel_speed_physical_max_m_s for r in self.lab.robots
            ),
            "physical_max_units": max(r.physical_max_units for r in self.lab.robots),
            "seed": self.seed,
            "duration_s": self.duration_s,
            "period_s": self.lab.period_s,
            "delay_periods": self.delay_periods,
            "start_poses": np.round(self.poses, 6).tolist(),
        }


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
    delay_periods: int = 0,
    config_source: str = "paper",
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
    if delay_periods not in (0, 1):
        raise UserError(f"delay must be 0 or 1 period, got {delay_periods}")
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
        delay_periods,
        config_source,
    )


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
    period = lab.period_s
    steps = max(1, math.ceil(setup.duration_s / period - 1e-9))
    recorder = _Recorder(lab, mission.state_names, controller.task_names)
    pending = np.zeros((len(lab.robots), 2))
    mission.start()
    route, errors = mission.route_version, {}
    wall = time.perf_counter()
    for k in range(steps):
        t = k * period  # not the world's running sum, so times print as 8.26, not 8.2600…014
        measured = world.poses.copy()
        target = world.target.position.copy()
        mission.update(t, measured, target, errors=errors)
        if mission.route_version != route:  # a phase with its own route, or a move request
            route = mission.route_version
            world.target.waypoints = [w.copy() for w in mission.waypoints[mission.next_waypoint :]]
            world.target.speed_m_s = mission.speed_m_s
        if mission.target_should_move:
            world.target.moving = True
        elif not mission.drive or _interrupted(mission):
            world.target.moving = False
        started = time.perf_counter_ns()
        out = controller.step(
            measured,
            target,
            target_velocity=world.target.velocity.copy(),
            phase=mission.phase_index,
        )
        errors = out.errors
        step_us = (time.perf_counter_ns() - started) / 1e3
        command = out.wheel_speeds if mission.drive else np.zeros_like(out.wheel_speeds)
        applied, pending = (command, command) if setup.delay_periods == 0 else (pending, command)
        for i, (left, right) in enumerate(applied):
            world.set_wheel_speeds(i, float(left), float(right))
        recorder.add(t, measured, target, world, out, command, mission, step_us)
        world.advance_to((k + 1) * period)
        if stop_when_done is not None and _done_for(mission, t, stop_when_done):
            steps = k + 1
            break
    wall = time.perf_counter() - wall
    trace = recorder.arrays()
    summary = summarize(trace, setup.describe())
    summary["notes"] = formation_notes(lab)
    summary["wall_time_s"] = wall
    summary["real_time_factor"] = steps * period / max(wall, 1e-9)
    return SimResult(setup, trace, summary, list(mission.events))


def _done_for(mission: Mission, t: float, seconds: float) -> bool:
    """The mission has been in its last phase for ``seconds`` at t (or has stopped)."""
    if mission.state == "stopped":
        return True
    return mission.done_at is not None and t - mission.done_at >= seconds - 1e-9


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
    ) -> None:
        velocities, alpha, errors = _on_union(out, self.task_names)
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
                np.cos(poses[:, 2]),
                np.sin(poses[:, 2]),
                self.ratio,
            ),
            "wheel_cmd": np.asarray(command, dtype=float),
            "wheel_applied": world.wheel_speeds.copy(),
            "p_speed": world.control_point_speeds(),
            "errors": errors,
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


def _on_union(out: Any, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(task velocities, α, errors) of one step on the trace's task list."""
    velocities = np.asarray(out.task_velocities, dtype=float)
    alpha = np.asarray(out.alpha, dtype=float)
    errors = np.array([out.errors[name] for name in out.task_names], dtype=float)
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
    summary = {
        **result.summary,
        "mission_events": [{"t": t, "event": what} for t, what in result.mission_events],
    }
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", "utf-8")
    save_trace(result.trace, trace_path)
    return [summary_path, trace_path]
