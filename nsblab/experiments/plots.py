"""``nsblab plot``: the paper's figures and a one-page summary from a recorded live run.

The recording's telemetry, true world (``sim/truth``, emulated labs) or vision poses and robot
states (a real lab) go through ``TraceBuilder`` in log-time order; the resulting trace is the
offline simulation's, so the figures are ``experiments.figures.write_figures``' and the metrics
``simulation.summarize``'s. Written into the output folder: the six ``fig*.png``, ``summary.png``
(one page: metrics, team paths, task errors, ᾱ_k and the chosen robot's speed), ``summary.json``
and ``trace.npz``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from nsblab.bus.messages import MessageError, PoseSet, RobotState, SimTruth, Telemetry, decode
from nsblab.config import Lab, load_config
from nsblab.errors import UserError
from nsblab.experiments.figures import event_times, robot_index, write_figures
from nsblab.experiments.metrics import summarize
from nsblab.experiments.trace import Source, TraceBuilder, save_trace
from nsblab.recording.fileformat import Recording, RecordingError, open_recording

TRACE_KINDS = (Telemetry.KIND, SimTruth.KIND, PoseSet.KIND, RobotState.KIND)


@dataclass
class PlotResult:
    """What ``plot_recording`` made: the trace, its summary and the files written."""

    trace: dict[str, np.ndarray]
    summary: dict[str, Any]
    paths: list[Path]


def recorded_trace(recording: Recording, lab: Lab) -> tuple[dict[str, np.ndarray], TraceBuilder]:
    """The trace of a recording: from the true world if it has one, else from vision."""
    kinds = {c.topic: c.metadata.get("kind", "") for c in recording.channels.values()}
    source: Source = "truth" if SimTruth.KIND in kinds.values() else "vision"
    builder = TraceBuilder(lab, source)
    topics = [topic for topic, kind in kinds.items() if kind in TRACE_KINDS]
    undecodable = 0
    for recorded in recording.messages(topics):
        try:
            builder.add(decode(recorded.data))
        except MessageError:
            undecodable += 1  # written by another version of the schema: counted, skipped
    if undecodable:
        builder.skipped["undecodable messages"] += undecodable
    try:
        return builder.trace(), builder
    except ValueError:
        found = ", ".join(f"{k} {n}" for k, n in _kind_counts(recording).items()) or "none"
        raise RecordingError(
            f"{recording.path}: no control cycle of the whole team with the mission running "
            f"(source {source}; messages: {found})"
        ) from None


def _kind_counts(recording: Recording) -> dict[str, int]:
    written = recording.counts.get("written")
    return dict(written) if isinstance(written, dict) else {}


def plot_recording(
    path: str | Path, out_dir: Path, robot_id: int | None = None, lab: Lab | None = None
) -> PlotResult:
    """Figures, summary page, summary.json and trace.npz of a recording into ``out_dir``."""
    with open_recording(path) as recording:
        lab = lab or recording.lab
        if lab is None:
            raise RecordingError(f"{path}: no lab.json in the recording: give --config")
        trace, builder = recorded_trace(recording, lab)
        config = {"mode": "recording", "lab": lab.lab, "source": builder.source}
        summary = summarize(trace, {**config, "recording": str(path)})
        summary["recording"] = {
            "duration_s": recording.duration_s,
            "messages": recording.message_count,
            **recording.counts,
        }
        summary["trace_skipped"] = dict(builder.skipped)
    try:
        robot_index(trace, robot_id)
    except KeyError as exc:
        raise UserError(f"--robot: {exc.args[0]}") from None
    paths = write_figures(trace, out_dir, robot_id)
    page = out_dir / "summary.png"
    fig_summary(trace, summary, robot_id).savefig(page, dpi=100)
    summary_path, trace_path = out_dir / "summary.json", out_dir / "trace.npz"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    save_trace(trace, trace_path)
    return PlotResult(trace, summary, [*paths, page, summary_path, trace_path])


# --- the summary page -----------------------------------------------------------------------


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The main metrics of ``summarize`` as short text lines."""
    config = summary["config"]

    def t(key: str) -> str:
        value = summary.get(key)
        return "never" if value is None else f"{value:.2f} s"

    def m(value: float | None, unit: str = "m", scale: float = 1.0) -> str:
        return "—" if value is None else f"{value * scale:.3g} {unit}"

    lines = [
        f"lab {config['lab']} · source {config['source']}",
        f"{summary['steps']} control cycles, {summary['recording']['duration_s']:.1f} s recorded",
        "",
        f"entrapped at {t('entrapment_time_s')}",
        f"destination at {t('destination_reached_time_s')}",
        f"done at {t('done_time_s')}",
        "",
        f"max ‖v_P‖ world {m(summary['max_robot_speed_m_s'], 'm/s')}",
        f"max ‖v_d‖ commanded {m(summary['max_command_speed_m_s'], 'm/s')}",
        f"max wheel applied {m(summary['max_wheel_speed_m_s'], 'm/s')}",
        f"max wheel demand {m(summary['max_wheel_demand_m_s'], 'm/s')}",
        f"cycles beyond wheel limits {summary['saturated_fraction']:.1%}",
        f"closest robots {m(summary['min_robot_distance_m'])}",
        f"closest to target {m(summary['min_target_distance_m'])}",
        f"β min {summary['beta_min']:.3f}",
        f"controller step median {summary['controller_step_us']['median'] / 1e3:.2f} ms, "
        f"p99 {summary['controller_step_us']['p99'] / 1e3:.2f} ms",
        "",
        "task: final / RMS error · mean ᾱ · scaled",
    ]
    for name, final in summary["final_errors"].items():
        lines.append(
            f"  {name}: {final:.3g} / {summary['rms_errors'][name]:.3g} · "
            f"{summary['alpha_mean'][name]:.2f} · {summary['scaled_fraction'][name]:.0%}"
        )
    return lines


def fig_summary(
    trace: dict[str, np.ndarray], summary: dict[str, Any], robot_id: int | None = None
) -> Figure:
    """One page: the metrics, the control points' paths, task errors, ᾱ_k and one robot's
    ‖v_d‖ against v_max (the same series as Figs. 1, 9, 7 and 3), events dashed."""
    i = robot_index(trace, robot_id)
    t = trace["t"]
    names = [str(n) for n in trace["task_names"]]
    fig = Figure(figsize=(8.27, 11.69), layout="constrained")
    grid = fig.add_gridspec(4, 2, height_ratios=[1.6, 1, 1, 1])
    text, paths = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    text.axis("off")
    text.text(0, 1, "\n".join(summary_lines(summary)), va="top", fontsize=8, family="monospace")
    for j, rid in enumerate(trace["robot_ids"]):
        paths.plot(trace["p"][:, j, 0], trace["p"][:, j, 1], lw=0.8, label=f"robot {rid}")
    paths.plot(trace["target"][:, 0], trace["target"][:, 1], ":", color="goldenrod")
    paths.plot(*trace["target"][-1], "o", color="gold", ms=9, label="target (end)")
    paths.set_aspect("equal", adjustable="datalim")
    paths.set_title("control points", fontsize=9)
    paths.legend(fontsize=6)
    errors = fig.add_subplot(grid[1, :])
    for k, name in enumerate(names):
        errors.plot(t, trace["errors"][:, k], label=name)
    errors.set_yscale("symlog", linthresh=1e-3)
    errors.set_title("task errors ‖σ_d − σ‖", fontsize=9)
    alpha = fig.add_subplot(grid[2, :], sharex=errors)
    for k, name in enumerate(names):
        alpha.plot(t, trace["alpha"][:, k], label=name)
    alpha.set_ylim(-0.05, 1.05)
    alpha.set_title("scale factors ᾱ_k", fontsize=9)
    speed = fig.add_subplot(grid[3, :], sharex=errors)
    speed.plot(t, np.linalg.norm(trace["p_velocity"][:, i], axis=-1), label="‖v_d‖ commanded")
    speed.plot(t, trace["p_speed"][:, i], lw=0.8, label="‖v_P‖")
    speed.axhline(float(trace["v_max"][i]), color="tab:red", ls="--", label="v_max")
    speed.set_title(f"speed of robot {int(trace['robot_ids'][i])} (m/s)", fontsize=9)
    speed.set_xlabel("t (s)")
    events = event_times(trace)  # entrapped, target sets off, target arrived
    for ax in (errors, alpha, speed):
        for when in events.values():
            ax.axvline(when, color="grey", ls="--", lw=0.8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Recorded run: {summary['config']['recording']}", fontsize=10)
    return fig


def plot_command(args: argparse.Namespace) -> int:
    """``nsblab plot``: print where the figures went and the headline metrics."""
    lab = load_config(args.config) if args.config else None
    result = plot_recording(args.recording, args.out, args.robot, lab)
    print(f"{len(result.paths)} files in {args.out}: " + ", ".join(p.name for p in result.paths))
    print("\n".join(summary_lines(result.summary)))
    return 0
