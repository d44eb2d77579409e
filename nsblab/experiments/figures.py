"""The paper's figures, drawn from a run's trace (offline simulation or a recorded live run).

Every function takes the trace as a mapping of arrays (the keys ``simulation.simulate`` writes
into ``trace.npz``) and returns a matplotlib ``Figure`` built without pyplot (Agg canvas, no
global state, safe in tests and threads). Keys used, with T steps, l robots and n tasks:

``t`` (T,) s · ``poses`` (T, l, 3) axle centres · ``p`` (T, l, 2) control points ·
``target`` (T, 2) · ``task_names`` (n,) · ``task_velocities`` (T, n, l, 2) v̄_k per robot before
scaling · ``alpha`` (T, n) ᾱ_k · ``p_velocity`` (T, l, 2) commanded v_d · ``p_speed`` (T, l)
‖v_P‖ measured on the world · ``wheel_applied`` / ``wheel_demand`` (T, l, 2) rim speeds (m/s) ·
``errors`` (T, n) ‖σ_d − σ‖ · ``state`` (T,) index into ``state_names`` · ``robot_ids`` (l,) ·
``v_max`` (l,) · ``wheel_limits`` (l, 2) · ``wheel_radius`` (l,) · ``body_radius`` (l,) ·
``safety_distance`` · ``target_radius`` (scalars).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from nsblab.experiments.compare import clamp_note
from nsblab.experiments.trace import Trace

DEFAULT_ROBOT = 4  # the paper follows robot n. 4 in Figs. 2-4
ERROR_UNITS = {"obstacle_avoidance": "m", "circumference": "m²", "centroid": "m", "polygon": "m"}
TASK_TITLES = {
    "obstacle_avoidance": "obstacle avoidance",
    "circumference": "distribution on a circumference",
    "centroid": "centroid on the target",
    "polygon": "polygon with equal edges",
}
FIGURES = {
    "fig1_snapshots.png": "team snapshots",
    "fig2_task_velocities.png": "task velocity norms of one robot",
    "fig3_speed.png": "commanded speed against v_max",
    "fig4_wheels.png": "wheel speeds",
    "fig7_alpha.png": "scale factors ᾱ_k",
    "fig9_errors.png": "task errors",
}


def robot_index(trace: Trace, robot_id: int | None) -> int:
    """Column of a robot in the trace; None picks robot 4 (the paper's), else the first robot."""
    ids = [int(i) for i in trace["robot_ids"]]
    if robot_id is None:
        return ids.index(DEFAULT_ROBOT) if DEFAULT_ROBOT in ids else 0
    if robot_id not in ids:
        raise KeyError(f"robot {robot_id} is not in this run (robots {ids})")
    return ids.index(robot_id)


def event_times(trace: Trace) -> dict[str, float]:
    """First sample of entrapment, of the target setting off and of its arrival (if any)."""
    t = trace["t"]
    names = [str(n) for n in trace["state_names"]]
    if "escorting" in names and "done" in names:  # the escort: its phases say it
        escorting = np.isin(trace["state"], [names.index("escorting"), names.index("done")])
    else:  # another mission: the target's first motion
        escorting = np.linalg.norm(trace["target_velocity"], axis=-1) > 0
    flags = {
        "entrapped": trace["entrapped"],
        "target sets off": escorting,
        "target arrived": trace["target_arrived"],
    }
    out = {}
    for label, flag in flags.items():
        hits = np.flatnonzero(flag)
        if hits.size:
            out[label] = float(t[hits[0]])
    return out


def _mark_events(ax: Axes, trace: Trace) -> None:
    styles = {"entrapped": "tab:green", "target sets off": "tab:orange", "target arrived": "k"}
    for label, when in event_times(trace).items():
        ax.axvline(when, color=styles[label], lw=0.8, ls="--", alpha=0.6)


def _task_names(trace: Trace) -> list[str]:
    return [str(n) for n in trace["task_names"]]


# --- Fig. 1 ---------------------------------------------------------------------------------


def snapshot_indices(trace: Trace, count: int = 4) -> list[int]:
    """Steps to draw: the start, the entrapment, the middle of the escort and the end."""
    t = trace["t"]
    events = event_times(trace)
    wanted = [0]
    if "entrapped" in events:
        wanted.append(int(np.searchsorted(t, events["entrapped"])))
    if "target sets off" in events:
        end = events.get("target arrived", float(t[-1]))
        wanted.append(int(np.searchsorted(t, 0.5 * (events["target sets off"] + end))))
    wanted.append(len(t) - 1)
    picked = sorted(set(wanted))
    return picked[:count] if len(picked) > count else picked


def fig_snapshots(trace: Trace, indices: Sequence[int] | None = None) -> Figure:
    """Fig. 1: trajectories of the control points, the robots (body circles and headings), the
    target disc and its safety circle of radius d at a few instants."""
    fig = Figure(figsize=(7, 6.5), layout="constrained")
    ax = fig.add_subplot()
    indices = list(indices) if indices is not None else snapshot_indices(trace)
    p, target = trace["p"], trace["target"]
    ids = trace["robot_ids"]
    colours = [f"C{i % 10}" for i in range(len(ids))]
    for i, rid in enumerate(ids):
        ax.plot(p[:, i, 0], p[:, i, 1], color=colours[i], lw=1.0, label=f"robot {rid}")
    ax.plot(target[:, 0], target[:, 1], color="goldenrod", lw=1.5, ls=":", label="target path")
    shades = np.linspace(0.35, 1.0, len(indices))
    for shade, k in zip(shades, indices, strict=True):
        _draw_team(ax, trace, k, colours, float(shade))
    for where, times in _times_by_place(trace, indices):
        ax.annotate(
            f"t = {times} s", where, textcoords="offset points", xytext=(8, -14), fontsize=7
        )
    last = trace["poses"][indices[-1]]
    for i, rid in enumerate(ids):  # robot numbers at the last snapshot, as in the paper
        ax.annotate(
            str(rid),
            last[i, :2],
            textcoords="offset points",
            xytext=(7, 7),
            fontsize=8,
            color=colours[i],
            weight="bold",
        )
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Team snapshots (Fig. 1)")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return fig


def _times_by_place(trace: Trace, indices: Sequence[int]) -> list[tuple[np.ndarray, str]]:
    """The snapshot times grouped by target position (a target at rest has one label)."""
    groups: list[tuple[np.ndarray, list[str]]] = []
    for k in indices:
        where = trace["target"][k]
        for place, times in groups:
            if np.hypot(*(place - where)) < 0.01:
                times.append(f"{trace['t'][k]:.1f}")
                break
        else:
            groups.append((where, [f"{trace['t'][k]:.1f}"]))
    return [(place, ", ".join(times)) for place, times in groups]


def _draw_team(ax: Axes, trace: Trace, k: int, colours: list[str], shade: float) -> None:
    pose = trace["poses"][k]
    body = trace["body_radius"]
    centre = trace["target"][k]
    ax.add_patch(Circle(centre, float(trace["target_radius"]), color="gold", alpha=shade, zorder=3))
    d = float(trace["safety_distance"])
    if np.isfinite(d):
        ax.add_patch(Circle(centre, d, fill=False, ls=":", color="grey", alpha=shade))
    for i in range(len(pose)):
        x, y, theta = pose[i]
        ax.add_patch(
            Circle((x, y), float(body[i]), fill=False, color=colours[i], alpha=shade, zorder=4)
        )
        ax.plot(
            [x, x + body[i] * np.cos(theta)],
            [y, y + body[i] * np.sin(theta)],
            color=colours[i],
            alpha=shade,
            lw=1.2,
            zorder=4,
        )
    ax.update_datalim(
        np.concatenate(
            [pose[:, :2] - body.max(), pose[:, :2] + body.max(), [centre - d, centre + d]]
        )
    )


# --- Figs. 2, 3, 4 --------------------------------------------------------------------------


def task_velocity_norms(trace: Trace, i: int) -> tuple[np.ndarray, np.ndarray]:
    """‖v̄_ik‖ and ‖ᾱ_k v̄_ik‖ of robot column i, each (T, n)."""
    raw = np.linalg.norm(trace["task_velocities"][:, :, i, :], axis=-1)
    return raw, raw * trace["alpha"]


def fig_task_velocities(trace: Trace, robot_id: int | None = None) -> Figure:
    """Fig. 2: per task, ‖v̄_ik‖ before scaling (dotted) and ‖ᾱ_k v̄_ik‖ after (solid)."""
    i = robot_index(trace, robot_id)
    raw, scaled = task_velocity_norms(trace, i)
    names = _task_names(trace)
    t = trace["t"]
    fig = Figure(figsize=(8, 2.0 * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for k, (ax, name) in enumerate(zip(axes, names, strict=True)):
        ax.plot(t, raw[:, k], ":", color="tab:blue", label="‖v̄_k‖ (unscaled)")
        ax.plot(t, scaled[:, k], "-", color="tab:blue", label="‖ᾱ_k v̄_k‖ (scaled)")
        _mark_events(ax, trace)
        ax.set_ylabel("m/s")
        ax.set_title(f"{chr(97 + k)}) {TASK_TITLES.get(name, name)}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"Task velocity commands of robot {int(trace['robot_ids'][i])} (Fig. 2)")
    return fig


def fig_speed(trace: Trace, robot_id: int | None = None) -> Figure:
    """Fig. 3: the robot's commanded ‖v_d‖ against v_max, with the speed of P on the world."""
    i = robot_index(trace, robot_id)
    t = trace["t"]
    fig = Figure(figsize=(8, 3.2), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(
        t,
        np.linalg.norm(trace["p_velocity"][:, i], axis=-1),
        color="tab:blue",
        label="‖v_d‖ commanded",
    )
    ax.plot(t, trace["p_speed"][:, i], color="tab:grey", lw=0.8, label="‖v_P‖ world")
    ax.axhline(float(trace["v_max"][i]), color="tab:red", ls="--", label="v_max")
    _mark_events(ax, trace)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m/s")
    ax.set_title(f"Speed of robot {int(trace['robot_ids'][i])} (Fig. 3)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def fig_wheels(trace: Trace, robot_id: int | None = None) -> Figure:
    """Fig. 4: applied wheel rim speeds (left blue, right red; right axis ω = v / r in rad/s),
    with eq. (12)'s demand before quantisation and clamping dotted, and the limits dashed."""
    i = robot_index(trace, robot_id)
    t = trace["t"]
    radius = float(trace["wheel_radius"][i])
    fig = Figure(figsize=(8, 3.2), layout="constrained")
    ax = fig.add_subplot()
    for w, (side, colour) in enumerate((("left", "tab:blue"), ("right", "tab:red"))):
        ax.plot(t, trace["wheel_applied"][:, i, w], color=colour, label=f"{side} applied")
        ax.plot(
            t, trace["wheel_demand"][:, i, w], ":", color=colour, lw=0.8, label=f"{side} demand"
        )
    for limit in trace["wheel_limits"][i]:
        ax.axhline(float(limit), color="k", ls="--", lw=0.8)
    _mark_events(ax, trace)
    ax.secondary_yaxis("right", functions=(lambda v: v / radius, lambda w: w * radius)).set_ylabel(
        "ω (rad/s)"
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("rim speed (m/s)")
    ax.set_title(f"Wheel speeds of robot {int(trace['robot_ids'][i])} (Fig. 4)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return fig


# --- Figs. 7 and 9 --------------------------------------------------------------------------


def fig_alpha(trace: Trace, robot_id: int | None = None) -> Figure:
    """Fig. 7: per task (rows), the robot's ‖v̄_k‖ (left), ᾱ_k (middle), ‖ᾱ_k v̄_k‖ (right)."""
    i = robot_index(trace, robot_id)
    raw, scaled = task_velocity_norms(trace, i)
    names = _task_names(trace)
    t = trace["t"]
    fig = Figure(figsize=(11, 2.0 * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 3, sharex=True, squeeze=False)
    for k, name in enumerate(names):
        left, middle, right = axes[k]
        left.plot(t, raw[:, k], color="tab:blue")
        middle.plot(t, trace["alpha"][:, k], color="tab:green")
        middle.set_ylim(-0.05, 1.05)
        right.plot(t, scaled[:, k], color="tab:purple")
        left.set_ylabel(f"{chr(97 + k)}) {name}", fontsize=8)
        for ax in axes[k]:
            _mark_events(ax, trace)
            ax.grid(alpha=0.3)
    for ax, title in zip(axes[0], ("‖v̄_k‖ (m/s)", "ᾱ_k", "‖ᾱ_k v̄_k‖ (m/s)"), strict=True):
        ax.set_title(title, fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"Saturation management, robot {int(trace['robot_ids'][i])} (Fig. 7)")
    return fig


def fig_errors(trace: Trace) -> Figure:
    """Fig. 9: the norm of each task's error σ_d − σ over time."""
    names = _task_names(trace)
    t = trace["t"]
    fig = Figure(figsize=(8, 2.0 * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for k, (ax, name) in enumerate(zip(axes, names, strict=True)):
        ax.plot(t, trace["errors"][:, k], color="tab:red")
        _mark_events(ax, trace)
        ax.set_ylabel(ERROR_UNITS.get(name, ""))
        ax.set_title(f"{chr(97 + k)}) {TASK_TITLES.get(name, name)}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Task errors ‖σ_d − σ‖ (Fig. 9)")
    return fig


def write_figures(trace: Trace, out_dir: Path, robot_id: int | None = None) -> list[Path]:
    """Write the six paper figures as PNG into out_dir; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    makers = {
        "fig1_snapshots.png": lambda: fig_snapshots(trace),
        "fig2_task_velocities.png": lambda: fig_task_velocities(trace, robot_id),
        "fig3_speed.png": lambda: fig_speed(trace, robot_id),
        "fig4_wheels.png": lambda: fig_wheels(trace, robot_id),
        "fig7_alpha.png": lambda: fig_alpha(trace, robot_id),
        "fig9_errors.png": lambda: fig_errors(trace),
    }
    paths = []
    for name, make in makers.items():
        path = out_dir / name
        make().savefig(path, dpi=110)
        paths.append(path)
    return paths


# --- --compare ------------------------------------------------------------------------------


def fig_compare(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Figure:
    """Side by side for each (label, summary): entrapment time, max speeds, RMS task errors and
    the fraction of steps each task was scaled (ᾱ_k < 1)."""
    labels = [label for label, _ in runs]
    summaries = [summary for _, summary in runs]
    tasks = list(summaries[0]["rms_errors"]) if summaries else []
    x = np.arange(len(runs))
    fig = Figure(figsize=(13, 8), layout="constrained")
    (a, b), (c, d) = fig.subplots(2, 2)
    times = [s["entrapment_time_s"] for s in summaries]
    a.bar(x, [np.nan if v is None else v for v in times], color="tab:green")
    for xi, v in zip(x, times, strict=True):
        a.annotate(
            "never" if v is None else f"{v:.2f}",
            (xi, 0 if v is None else v),
            ha="center",
            va="bottom",
            fontsize=7,
        )
    a.set_ylabel("s")
    a.set_title("entrapment time")
    _grouped(
        b,
        x,
        {
            "‖v_d‖ commanded": [s["max_command_speed_m_s"] for s in summaries],
            "‖v_P‖ world": [s["max_robot_speed_m_s"] for s in summaries],
            "wheel rim (world)": [s["max_wheel_speed_m_s"] for s in summaries],
        },
    )
    vmax = summaries[0]["config"].get("v_max_m_s") if summaries else None
    if vmax:
        b.axhline(vmax, color="tab:red", ls="--", lw=0.8, label="v_max")
        top = 2.0 * vmax  # an unmanaged command can ask ten times v_max: cut it, print it
        b.set_ylim(0, top)
        for bar in b.patches:
            if bar.get_height() > top:
                b.annotate(
                    f"{bar.get_height():.2f}",
                    (bar.get_x() + bar.get_width() / 2, top),
                    ha="center",
                    va="top",
                    fontsize=7,
                )
    b.set_ylabel("m/s")
    b.set_title("max speed")
    b.legend(fontsize=7)
    _grouped(c, x, {k: [s["rms_errors"][k] for s in summaries] for k in tasks})
    c.set_yscale("log")
    c.set_title("RMS task error (m, circumference m²)")
    c.legend(fontsize=7)
    _grouped(d, x, {k: [s["scaled_fraction"][k] for s in summaries] for k in tasks})
    d.set_ylim(0, 1.05)
    d.set_title("fraction of steps with ᾱ_k < 1")
    d.legend(fontsize=7)
    for ax in (a, b, c, d):
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    title = "Saturation methods compared on the same scenario"
    if summaries and "wheel_speed_physical_max_m_s" in summaries[0]["config"]:
        title += "\n" + clamp_note(summaries[0]["config"])
    fig.suptitle(title, fontsize=10)
    return fig


def _grouped(ax: Axes, x: np.ndarray, series: Mapping[str, Sequence[float]]) -> None:
    width = 0.8 / max(len(series), 1)
    for j, (name, values) in enumerate(series.items()):
        ax.bar(x + (j - (len(series) - 1) / 2) * width, values, width, label=name)
