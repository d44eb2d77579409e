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
import typing
from pathlib import Path
from typing import Any

import numpy as np

from nsblab.config.loader import validate_config
from nsblab.config.schema import Lab, Projection, SaturationMethod, SaturationSpace
from nsblab.controller.controller import Controller
from nsblab.controller.mission import STATE_NAMES, Mission, MissionState
from nsblab.errors import UserError
from nsblab.khepera.kinematics import control_points, to_wheels
from nsblab.sim_backend.world import World, overlapping_robots, random_start_poses, start_poses

SCENARIOS = ("paper-escort",)
METHODS: tuple[str, ...] = typing.get_args(SaturationMethod)
SPACES: tuple[str, ...] = typing.get_args(SaturationSpace)
PROJECTIONS: tuple[str, ...] = typing.get_args(Projection)

#: The runs of ``--compare``: every method, in both spaces where the space changes anything
#: (``none`` ignores it: the raw sum is sent and the wheels clamp; ``sequential_norm`` is the
#: Euclidean bound on ‖v_P‖, an operational-space rule).
COMPARE_RUNS: tuple[tuple[str, str], ...] = (
    ("none", "operational"),
    ("uniform", "operational"),
    ("uniform", "actuator"),
    ("worst_case", "operational"),
    ("worst_case", "actuator"),
    ("sequential", "operational"),
    ("sequential", "actuator"),
    ("sequential_norm", "operational"),
)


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
        ("saturation method", method, METHODS),
        ("saturation space", space, SPACES),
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


def simulate(setup: SimSetup) -> SimResult:
    """Run one scenario for ``setup.duration_s`` simulated seconds; return trace and summary."""
    lab = setup.lab
    world = World(lab, setup.poses)
    mission = Mission(lab)
    controller = Controller(
        lab, method=setup.method, space=setup.space, projection=setup.projection
    )
    period = lab.period_s
    steps = max(1, math.ceil(setup.duration_s / period - 1e-9))
    recorder = _Recorder(lab)
    pending = np.zeros((len(lab.robots), 2))
    mission.start()
    wall = time.perf_counter()
    for k in range(steps):
        t = k * period  # not the world's running sum, so times print as 8.26, not 8.2600…014
        measured = world.poses.copy()
        target = world.target.position.copy()
        mission.update(t, measured, target)
        if mission.target_should_move:
            world.target.moving = True
        elif not mission.drive:
            world.target.moving = False
        started = time.perf_counter_ns()
        out = controller.step(measured, target, target_velocity=world.target.velocity.copy())
        step_us = (time.perf_counter_ns() - started) / 1e3
        command = out.wheel_speeds if mission.drive else np.zeros_like(out.wheel_speeds)
        applied, pending = (command, command) if setup.delay_periods == 0 else (pending, command)
        for i, (left, right) in enumerate(applied):
            world.set_wheel_speeds(i, float(left), float(right))
        recorder.add(t, measured, target, world, out, command, mission, step_us)
        world.advance_to((k + 1) * period)
    wall = time.perf_counter() - wall
    trace = recorder.arrays(out.task_names)
    summary = summarize(trace, setup.describe())
    summary["notes"] = formation_notes(lab)
    summary["wall_time_s"] = wall
    summary["real_time_factor"] = steps * period / max(wall, 1e-9)
    return SimResult(setup, trace, summary, list(mission.events))


class _Recorder:
    """Collects one row per step and stacks them into the trace arrays."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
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
        row = {
            "t": t,
            "poses": poses,
            "p": control_points(poses, self.delta_p),
            "target": target,
            "target_velocity": world.target.velocity.copy(),
            "task_velocities": np.asarray(out.task_velocities, dtype=float),
            "alpha": np.asarray(out.alpha, dtype=float),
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
            "errors": np.array([out.errors[name] for name in out.task_names], dtype=float),
            "state": STATE_NAMES.index(mission.state.value),
            "entrapped": mission.entrapped,
            "entrapment_error": mission.last.worst if mission.last else math.nan,
            "target_arrived": mission.target_arrived_at is not None,
            "step_us": step_us,
        }
        for key, value in row.items():
            self.rows.setdefault(key, []).append(value)

    def arrays(self, task_names: list[str]) -> dict[str, np.ndarray]:
        trace = {key: np.asarray(values) for key, values in self.rows.items()}
        trace.update(trace_constants(self.lab, task_names))
        return trace


def trace_constants(lab: Lab, task_names: list[str]) -> dict[str, np.ndarray]:
    """The per-run entries of a trace (names, robots' limits, mission geometry), from the lab.

    Shared with the live recorder, so a live run's trace has the offline one's format.
    """
    robots = lab.robots
    tasks = {t.type: t for t in lab.controller.tasks}
    avoidance = tasks.get("obstacle_avoidance")
    return {
        "task_names": np.array(task_names),
        "state_names": np.array(STATE_NAMES),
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


# --- metrics --------------------------------------------------------------------------------


def _first_time(t: np.ndarray, flags: np.ndarray) -> float | None:
    hits = np.flatnonzero(flags)
    return float(t[hits[0]]) if hits.size else None


def _finite(value: float) -> float | None:
    """JSON has no infinity: a distance that does not exist (one robot) is null."""
    return value if math.isfinite(value) else None


def pair_distances_min(points: np.ndarray) -> np.ndarray:
    """Smallest distance between two of the l points, for each step: (T, l, 2) → (T,)."""
    if points.shape[1] < 2:
        return np.full(points.shape[0], math.inf)
    gaps = np.linalg.norm(points[:, :, None, :] - points[:, None, :, :], axis=-1)
    upper = np.triu_indices(points.shape[1], k=1)
    return gaps[:, upper[0], upper[1]].min(axis=1)


def summarize(trace: dict[str, np.ndarray], config: dict[str, Any]) -> dict[str, Any]:
    """The run's metrics from its trace alone (so a recorded live run can be summarised too).

    Times are the first sample at which the condition holds; distances are between axle centres
    at the samples (robots move at most v_max T ≈ 1 cm between samples); speeds are the world's.
    """
    t = trace["t"]
    names = [str(n) for n in trace["task_names"]]
    errors, alpha = trace["errors"], trace["alpha"]
    done = trace["state"] == STATE_NAMES.index(MissionState.DONE.value)
    limits = trace["wheel_limits"]
    demand = trace["wheel_demand"]
    beyond = (demand < limits[None, :, 0:1] - 1e-9) | (demand > limits[None, :, 1:2] + 1e-9)
    step_us = trace["step_us"]
    centres = trace["poses"][:, :, :2]
    to_target = np.linalg.norm(centres - trace["target"][:, None, :], axis=-1)
    return {
        "entrapment_time_s": _first_time(t, trace["entrapped"]),
        "destination_reached_time_s": _first_time(t, trace["target_arrived"]),
        "done_time_s": _first_time(t, done),
        "max_robot_speed_m_s": float(trace["p_speed"].max()),
        "max_wheel_speed_m_s": float(np.abs(trace["wheel_applied"]).max()),
        "max_command_speed_m_s": float(np.linalg.norm(trace["p_velocity"], axis=-1).max()),
        "max_wheel_demand_m_s": float(np.abs(demand).max()),
        "saturated_fraction": float(beyond.any(axis=(1, 2)).mean()),
        "min_robot_distance_m": _finite(float(pair_distances_min(centres).min())),
        "min_target_distance_m": float(to_target.min()),
        "final_errors": {n: float(errors[-1, k]) for k, n in enumerate(names)},
        "rms_errors": {n: float(np.sqrt(np.mean(errors[:, k] ** 2))) for k, n in enumerate(names)},
        "alpha_mean": {n: float(alpha[:, k].mean()) for k, n in enumerate(names)},
        "scaled_fraction": {n: float((alpha[:, k] < 1 - 1e-9).mean()) for k, n in enumerate(names)},
        "beta_min": float(trace["beta"].min()),
        "controller_step_us": {
            "median": float(np.median(step_us)),
            "p99": float(np.percentile(step_us, 99)),
        },
        "steps": len(t),
        "simulated_s": float(len(t) * trace["period"]),
        "config": config,
    }


# --- files ----------------------------------------------------------------------------------


def save_trace(trace: dict[str, np.ndarray], path: Path) -> None:
    np.savez_compressed(path, **trace)


def load_trace(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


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


# --- --compare ------------------------------------------------------------------------------


def run_label(method: str, space: str) -> str:
    """``sequential/actuator``; ``none`` alone, since it ignores the space."""
    return "none" if method == "none" else f"{method}/{space}"


def compare(setup: SimSetup, out_dir: Path) -> list[tuple[str, dict[str, Any]]]:
    """Run the scenario with every method of ``COMPARE_RUNS``; each run's summary and trace go
    to ``out_dir/<method>-<space>/``, the table to ``out_dir/compare.md``."""
    runs = []
    for method, space in COMPARE_RUNS:
        result = simulate(setup.with_saturation(method, space))
        write_run(result, out_dir / run_label(method, space).replace("/", "-"))
        runs.append((run_label(method, space), result.summary))
    (out_dir / "compare.md").write_text(compare_table(runs) + "\n", encoding="utf-8")
    return runs


def _cell(value: float | None, digits: int = 3, missing: str = "never") -> str:
    return missing if value is None else f"{value:.{digits}f}"


def clamp_note(config: dict[str, Any]) -> str:
    """The line saying which limit the world clamps wheels to, and which the controller keeps."""
    return (
        "world clamps wheels to the robot's physical limit"
        f" ±{config['wheel_speed_physical_max_m_s']:.3f} m/s ({config['physical_max_units']}"
        f" units); controller limit ±{config['wheel_speed_max_m_s']:g} m/s"
    )


def compare_table(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """A markdown table: one row per run; times (s), speeds (m/s), RMS errors, scaled fractions."""
    tasks = list(runs[0][1]["rms_errors"])
    head = [
        "method",
        "entrapment (s)",
        "target arrived (s)",
        "done (s)",
        "max ‖v_d‖ cmd",
        "max ‖v_P‖ world",
        "max wheel",
        "saturated steps",
        "min robot dist (m)",
    ]
    head += [f"RMS {k}" for k in tasks] + [f"scaled {k}" for k in tasks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, s in runs:
        cells = [
            label,
            _cell(s["entrapment_time_s"], 2),
            _cell(s["destination_reached_time_s"], 2),
            _cell(s["done_time_s"], 2),
            _cell(s["max_command_speed_m_s"]),
            _cell(s["max_robot_speed_m_s"]),
            _cell(s["max_wheel_speed_m_s"]),
            f"{s['saturated_fraction']:.0%}",
            _cell(s["min_robot_distance_m"], missing="-"),
        ]
        cells += [f"{s['rms_errors'][k]:.4f}" for k in tasks]
        cells += [f"{s['scaled_fraction'][k]:.0%}" for k in tasks]
        lines.append("| " + " | ".join(cells) + " |")
    c = runs[0][1]["config"]
    lines.append("")
    lines.append(
        f"The {clamp_note(c)}, v_max {c['v_max_m_s']:g} m/s. 'none' is unmanaged: only the"
        " physical limit holds its wheels (on a live robot the driver also clamps it to the"
        " controller limit)."
    )
    lines.append("")
    lines.append(
        f"Scenario {c['scenario']}, {c['robots']} robots, {c['projection']} projection, "
        f"{c['duration_s']:g} s; speeds in m/s; 'scaled' is the fraction of steps with "
        "ᾱ_k < 1; 'saturated steps' those where eq. (12) asked a wheel beyond its limit."
    )
    return "\n".join(lines)
