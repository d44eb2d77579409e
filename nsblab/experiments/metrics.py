"""The summary of one run: its metrics from the trace alone (offline, live or recorded alike),
the phases read off the trace, the mission's events and notes — one schema in every place.

``run_summary`` builds what ``summary.json`` holds for ``nsblab sim``, ``nsblab demo`` and
``nsblab.Experiment(...).run(...)`` (offline, emulated, lab) alike: the keys of ``SUMMARY_KEYS``,
each documented with its unit in docs/summary.md; ``run_config`` its ``config`` section.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from nsblab.config.mission import Condition
from nsblab.config.schema import Lab
from nsblab.experiments.trace import Trace

# What every summary.json holds, in this order (docs/summary.md describes each).
METRIC_KEYS: tuple[str, ...] = (
    "entrapment_time_s",
    "destination_reached_time_s",
    "done_time_s",
    "max_robot_speed_m_s",
    "max_wheel_speed_m_s",
    "max_command_speed_m_s",
    "max_wheel_demand_m_s",
    "saturated_fraction",
    "min_robot_distance_m",
    "min_target_distance_m",
    "final_errors",
    "rms_errors",
    "escort_rms_errors",
    "wheel_sign_changes_per_s",
    "alpha_mean",
    "scaled_fraction",
    "beta_min",
    "controller_step_us",
    "steps",
    "simulated_s",
)
SUMMARY_KEYS: tuple[str, ...] = (
    *METRIC_KEYS,
    "phases",
    "mission_events",
    "notes",
    "wall_time_s",
    "real_time_factor",
    "loop",
    "config",
)
PAPER_MISSION = "paper-escort"

# Two speed units of 8 mm/s: slower, a wheel counts as at rest for the oscillation figure.
SIGN_DEADBAND_M_S = 0.016


def _first_time(t: np.ndarray, flags: np.ndarray) -> float | None:
    hits = np.flatnonzero(flags)
    return float(t[hits[0]]) if hits.size else None


def _finite(value: float) -> float | None:
    """JSON has no infinity: a distance that does not exist (one robot) is null."""
    return value if math.isfinite(value) else None


def _mean(values: np.ndarray) -> float:
    """The mean over the steps a task ran (NaN where a phase did not have it; NaN if never)."""
    ran = values[~np.isnan(values)]
    return (
        float(ran.mean())
        if ran.size == values.size
        else float(np.mean(ran))
        if ran.size
        else math.nan
    )


def _number(value: float) -> float | None:
    """A task's metric, null for a task that did not run (JSON has no NaN)."""
    return None if math.isnan(value) else float(value)


def pair_distances_min(points: np.ndarray) -> np.ndarray:
    """Smallest distance between two of the l points, for each step: (T, l, 2) → (T,)."""
    if points.shape[1] < 2:
        return np.full(points.shape[0], math.inf)
    gaps = np.linalg.norm(points[:, :, None, :] - points[:, None, :, :], axis=-1)
    upper = np.triu_indices(points.shape[1], k=1)
    return gaps[:, upper[0], upper[1]].min(axis=1)


def escort_rms_errors(trace: Trace) -> dict[str, float | None] | None:
    """RMS of each task's error over the samples of the mission's phase named 'escorting' (None
    if it has none or never enters it; a task that phase lacks is null)."""
    phases = [str(n) for n in trace["state_names"]]
    if "escorting" not in phases:
        return None
    escorting = trace["state"] == phases.index("escorting")
    if not escorting.any():
        return None
    errors = trace["errors"][escorting]
    names = [str(n) for n in trace["task_names"]]
    return {n: _number(np.sqrt(_mean(errors[:, k] ** 2))) for k, n in enumerate(names)}


def wheel_sign_changes_per_s(trace: Trace, deadband_m_s: float = SIGN_DEADBAND_M_S) -> float:
    """Oscillation: sign changes of each applied wheel speed per wheel per second, counting only
    samples with |w| ≥ deadband_m_s (±1-unit flicker near rest is not a swing)."""
    wheels = trace["wheel_applied"]  # (T, l, 2) m/s
    fast = np.abs(wheels) >= deadband_m_s - 1e-9
    signs = np.where(fast, np.sign(wheels), 0).reshape(len(wheels), -1)
    changes = 0
    for column in signs.T:
        moving = column[column != 0]
        changes += int(np.count_nonzero(moving[1:] != moving[:-1]))
    return changes / (signs.shape[1] * len(wheels) * float(trace["period"]))


def summarize(trace: Trace, config: dict[str, Any]) -> dict[str, Any]:
    """The run's metrics from its trace alone (so a recorded live run can be summarised too).

    Times are the first sample at which the condition holds; distances are between axle centres
    at the samples (robots move at most v_max T ≈ 1 cm between samples); speeds are the world's.
    """
    t = trace["t"]
    names = [str(n) for n in trace["task_names"]]
    errors, alpha = trace["errors"], trace["alpha"]
    done = trace["state"] == len(trace["state_names"]) - 2  # the last phase (escort: done)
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
        "final_errors": {n: _number(errors[-1, k]) for k, n in enumerate(names)},
        "rms_errors": {n: _number(np.sqrt(_mean(errors[:, k] ** 2))) for k, n in enumerate(names)},
        "escort_rms_errors": escort_rms_errors(trace),
        "wheel_sign_changes_per_s": wheel_sign_changes_per_s(trace),
        "alpha_mean": {n: _number(_mean(alpha[:, k])) for k, n in enumerate(names)},
        "scaled_fraction": {n: float((alpha[:, k] < 1 - 1e-9).mean()) for k, n in enumerate(names)},
        "beta_min": float(trace["beta"].min()),
        "controller_step_us": {
            "median": float(np.median(step_us)),
            "p99": float(np.percentile(step_us, 99)),
        },
        "steps": len(t),
        "simulated_s": mission_seconds(trace),
        "config": config,
    }


def mission_seconds(trace: Trace) -> float:
    """The mission time the trace covers (s): t_last − t_first + T, the last row's period
    included. Offline T·steps; live the telemetry stamps' span, whatever cycles were lost."""
    t = trace["t"]
    return float(t[-1] - t[0] + trace["period"]) if len(t) else 0.0


# --- one schema for every place --------------------------------------------------------------


def run_summary(
    trace: Trace | None,
    lab: Lab,
    config: dict[str, Any],
    *,
    events: Iterable[tuple[float | None, str]] = (),
    notes: Sequence[str] = (),
    wall_time_s: float | None = None,
    loop: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's summary with every key of ``SUMMARY_KEYS``.

    ``trace`` None (a live run that recorded no control cycle): the metrics and phases are
    null and a note says why. ``wall_time_s`` None: a live run, real time by nature — the wall
    time is the mission time and the factor 1. ``loop``: the live loop's figures (None offline).
    """
    if trace is None:
        summary: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
        summary.update(steps=0, simulated_s=0.0, phases=[])
        notes = [*notes, "no control cycle of the whole team with the mission running"]
    else:
        summary = summarize(trace, config)
        summary["phases"] = phase_record(trace, lab)
    simulated = summary["simulated_s"]
    wall = simulated if wall_time_s is None else wall_time_s
    summary.update(
        mission_events=[{"t": t, "event": what} for t, what in events],
        notes=list(notes),
        wall_time_s=wall,
        real_time_factor=simulated / max(wall, 1e-9) if simulated else None,
        loop=loop,
        config=config,
    )
    return {key: summary[key] for key in SUMMARY_KEYS}


def run_config(
    lab: Lab,
    where: str,
    *,
    mission: str | None = None,
    duration_s: float | None = None,
    method: str | None = None,
    space: str | None = None,
    projection: str | None = None,
    seed: int | None = None,
    delay_s: float | None = None,
    compensation: str | None = None,
    start_poses: np.ndarray | None = None,
    source: str | None = None,
) -> dict[str, Any]:
    """The ``config`` section: what ran, where, with which choices (None: the lab file's).

    ``mission``: its name (a mission file's stem); the paper's escort is recognised by its
    content and named ``paper-escort`` whatever the file. ``delay_s``/``compensation`` default
    to the live loop's ``controller.actuation_delay_s``/``compensation``."""
    robots = lab.robots
    saturation = lab.controller.saturation
    paper = is_paper_mission(lab)
    poses = start_poses if start_poses is not None else _configured_starts(lab)
    return {
        "where": where,
        "mission": PAPER_MISSION if paper else (mission or "the lab file's mission"),
        "paper_mission": paper,
        "scenario": PAPER_MISSION if paper else None,
        "phases": [p.name for p in lab.mission.phase_list()],
        "config": source or lab.lab,
        "lab": lab.lab,
        "method": method or saturation.method,
        "space": space or saturation.space,
        "projection": projection or lab.controller.projection,
        "robots": len(robots),
        "robot_ids": [r.id for r in robots],
        "v_max_m_s": max(r.v_max_m_s for r in robots),
        "wheel_speed_max_m_s": max(
            max(-r.wheel_speed_min_m_s, r.wheel_speed_max_m_s) for r in robots
        ),
        "wheel_speed_physical_max_m_s": max(r.wheel_speed_physical_max_m_s for r in robots),
        "physical_max_units": max(r.physical_max_units for r in robots),
        "seed": seed,
        "duration_s": lab.mission.duration_s if duration_s is None else duration_s,
        "period_s": lab.period_s,
        "delay_s": lab.controller.actuation_delay_s if delay_s is None else delay_s,
        "compensation": compensation or lab.controller.compensation,
        "start_poses": None if poses is None else np.round(poses, 6).tolist(),
    }


def _configured_starts(lab: Lab) -> np.ndarray | None:
    starts = [r.start for r in lab.robots]
    if any(s is None for s in starts):
        return None
    return np.array([[s.x, s.y, s.theta] for s in starts])


def is_paper_mission(lab: Lab) -> bool:
    """Whether the lab's mission is the paper's escort (the built-in paper lab's mission, its
    duration aside): only then do the paper's figures (entrapment after 5.65 s) compare."""
    return _mission_key(lab) == _paper_mission_key()


def _mission_key(lab: Lab) -> dict[str, Any]:
    data = lab.mission.model_dump(mode="json")
    data.pop("duration_s", None)
    return data


@functools.cache
def _paper_mission_key() -> dict[str, Any]:
    from nsblab.config.loader import load_config

    return _mission_key(load_config("paper"))


# --- the phases, from the trace ---------------------------------------------------------------


def phase_record(trace: Trace, lab: Lab) -> list[dict[str, Any]]:
    """Each phase entered: its name, when it was entered and left (s, None if not), and which
    parts of its condition held when it was left (``ended_by``), read off the trace rows."""
    phases = lab.mission.phase_list()
    names = [str(n) for n in trace["state_names"]]
    states, t = trace["state"], trace["t"]
    record: list[dict[str, Any]] = []
    for k in range(len(states)):
        if k and states[k] == states[k - 1]:
            continue
        name = names[int(states[k])]
        if record and record[-1]["left_s"] is None:
            record[-1]["left_s"] = float(t[k])
            record[-1]["ended_by"] = _ended_by(trace, k, record[-1], phases)
        if name in (p.name for p in phases):
            record.append({"name": name, "entered_s": float(t[k]), "left_s": None, "ended_by": []})
    return record


def _ended_by(trace: Trace, k: int, entry: dict, phases: list) -> list[str]:
    """The leaves of the phase's ``until`` that held at row k, the first row after it."""
    phase = next(p for p in phases if p.name == entry["name"])
    tasks = [str(n) for n in trace["task_names"]]
    previous = trace["errors"][max(k - 1, 0)]
    held = []
    for leaf in phase.until.nodes():
        if leaf.kind in ("all", "any", "never"):
            continue
        if _leaf_held(leaf, trace, k, entry, tasks, previous):
            held.append(leaf.text())
    return held or ["operator" if phase.until.uses("operator") else "stop"]


def _leaf_held(
    leaf: Condition, trace: Trace, k: int, entry: dict, tasks: list[str], errors: np.ndarray
) -> bool:
    if leaf.kind == "errors_below":
        return all(
            name in tasks and errors[tasks.index(name)] < bound for name, bound in leaf.thresholds
        )
    if leaf.kind == "timeout_s":
        assert leaf.timeout_s is not None
        return float(trace["t"][k]) - entry["entered_s"] >= leaf.timeout_s - 1e-9
    if leaf.kind == "arrived":
        return bool(trace["target_arrived"][k])
    if leaf.kind == "entrapped":
        return bool(trace["entrapped"][k])
    return leaf.kind == "always"


def trace_events(trace: Trace) -> list[tuple[float | None, str]]:
    """The mission's events as the trace shows them (a live run whose mission machine ran in
    another process): each phase entered, entrapment and the target's arrival (s)."""
    names = [str(n) for n in trace["state_names"]]
    t = trace["t"]
    events: list[tuple[float | None, str]] = []
    for k in range(len(t)):
        if k == 0 or trace["state"][k] != trace["state"][k - 1]:
            events.append((float(t[k]), f"phase {names[int(trace['state'][k])]}"))
        for key, what in (("entrapped", "entrapped"), ("target_arrived", "target arrived")):
            if trace[key][k] and (k == 0 or not trace[key][k - 1]):
                events.append((float(t[k]), what))
    return events
