"""``nsblab sim`` (the paper's escort case offline, faster than real time, with its figures) and
``nsblab plot`` (the same figures and metrics from a recorded run)."""

from __future__ import annotations

import argparse
import math
from datetime import datetime
from pathlib import Path
from typing import Any

from nsblab.config.loader import load_config, parse_set_options
from nsblab.errors import UserError

DEFAULT_SCENARIO = "paper-escort"
PAPER_ENTRAPMENT_S = 5.65  # §IV-C: "After 5.65 seconds the six robots have entrapped the target"
ONE_PERIOD = "one period"  # what a bare --delay means
DEFAULT_DELAYS = "0,0.07,0.14,0.21,0.28,0.35"  # --compare-delays: `none` degrades from ~0.21 s


def seconds(text: str) -> float | str:
    """--delay's value: a number of seconds, or ONE_PERIOD for a bare --delay (argparse passes
    the const through the type too)."""
    return text if text == ONE_PERIOD else float(text)


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser(
        "sim",
        help="run the escort mission offline (simulated world), write summary, trace and figures",
        description="Run the NSB escort mission (or the mission of --mission FILE) on the "
        "simulated world, faster than real time, and write summary.json, trace.npz and the "
        "paper's figures to --out.",
    )
    sim.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario (paper-escort)")
    sim.add_argument("--config", default="paper", help="lab file: a path or a built-in name")
    sim.add_argument(
        "--mission",
        type=Path,
        metavar="FILE",
        help="a mission file (its phases: tasks, target motion, end conditions) instead of the "
        "lab file's mission; see examples/",
    )
    sim.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change one field of the lab file, as Experiment(overrides=...) does: a dotted "
        "field and a YAML value (--set controller.radius_m=0.35); repeatable",
    )
    sim.add_argument(
        "--saturation",
        metavar="METHOD",
        help="none, uniform, worst_case, sequential or sequential_norm (default: the config's)",
    )
    sim.add_argument("--space", help="operational or actuator (default: the config's)")
    sim.add_argument("--projection", help="nested or augmented (default: the config's)")
    sim.add_argument(
        "--robots", type=int, metavar="N", help="N robots at random non-overlapping start poses"
    )
    sim.add_argument("--seed", type=int, metavar="S", help="seed of the random start poses")
    sim.add_argument(
        "--duration",
        type=float,
        metavar="SECONDS",
        help="simulated time (default: mission.duration_s)",
    )
    sim.add_argument(
        "--delay",
        nargs="?",
        type=seconds,
        const=ONE_PERIOD,
        default=0.0,
        metavar="SECONDS",
        help="each command takes effect SECONDS (0..1) after the capture of its poses, like the"
        " live loop's controller.actuation_delay_s; bare --delay: one period (default 0)",
    )
    sim.add_argument(
        "--compensation",
        choices=("predict", "none"),
        default="predict",
        help="with a delay, step on the state predicted for the instant the command takes"
        " effect (predict, default) or on the measured one (none)",
    )
    sim.add_argument(
        "--compare-delays",
        nargs="?",
        const=DEFAULT_DELAYS,
        metavar="LIST",
        help="run the scenario at each delay (comma-separated seconds, default"
        f" {DEFAULT_DELAYS}) with compensation none and predict and compare them",
    )
    sim.add_argument(
        "--robot",
        type=int,
        metavar="ID",
        help="robot of Figs. 2-4 and 7 (default 4, as in the paper)",
    )
    sim.add_argument(
        "--out", type=Path, metavar="DIR", help="output folder (default runs/sim-<timestamp>)"
    )
    sim.add_argument(
        "--compare",
        action="store_true",
        help="run every saturation method on the same scenario and compare them",
    )
    sim.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    sim.set_defaults(func=run_sim)

    plot = subparsers.add_parser(
        "plot",
        help="the paper's figures and a summary page from a recorded run",
        description="Build the run's trace from the recorded telemetry and the emulator's true "
        "world (or, without it, the vision poses and the drivers' last wheel commands) and draw "
        "the paper's figures, summary.png, summary.json and trace.npz into --out.",
    )
    plot.add_argument("recording", type=Path, help="the MCAP file")
    plot.add_argument("--out", required=True, type=Path, help="folder for the figures")
    plot.add_argument("--robot", type=int, help="robot of the per-robot figures (default 4)")
    plot.add_argument("--config", help="lab file (default: the lab in the recording)")
    plot.set_defaults(func=_plot)


def run_sim(args: argparse.Namespace) -> int:
    # Imported here so that `nsblab --help` does not pay for matplotlib and the controller.
    from nsblab.experiments import compare, figures, offline

    overrides = parse_set_options(args.set)
    lab = load_config(args.config, overrides, mission=args.mission, overrides_source="--set")
    if args.compare and args.compare_delays is not None:
        raise UserError("use --compare or --compare-delays, not both")
    delays = None if args.compare_delays is None else parse_delays(args.compare_delays)
    if delays is not None and args.delay:
        raise UserError("--compare-delays runs its own delays: leave out --delay")
    setup = offline.prepare(
        lab,
        scenario=args.scenario,
        method=args.saturation,
        space=args.space,
        projection=args.projection,
        robots=args.robots,
        seed=args.seed,
        duration_s=args.duration,
        delay_s=lab.period_s if args.delay == ONE_PERIOD else args.delay,
        config_source=str(args.config),
        compensation=args.compensation,
        mission=None if args.mission is None else args.mission.stem,
    )
    if args.robot is not None and args.robot not in [r.id for r in setup.lab.robots]:
        ids = [r.id for r in setup.lab.robots]
        raise UserError(f"--robot {args.robot}: no such robot in the team (robots {ids})")
    out = args.out or Path("runs") / f"sim-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from exc
    if delays is not None:
        rows = compare.compare_delays(setup, delays, out)
        print(compare.delay_table(rows))
        print(f"wrote {out}/compare-delays.md and one folder per run")
        return 0
    if args.compare:
        runs = compare.compare(setup, out)
        print(compare.compare_table(runs))
        figures.fig_compare(runs).savefig(out / "compare.png", dpi=110)
        print(f"wrote {out}/compare.md, compare.png and one folder per run")
        return 0
    result = offline.simulate(setup)
    written = offline.write_run(result, out)
    if not args.no_figures:
        written += figures.write_figures(result.trace, out, args.robot)
    print(human_summary(result.summary, out, len(written)))
    return 0


def parse_delays(text: str) -> list[float]:
    """``0,0.07,0.14`` → [0.0, 0.07, 0.14] (s); UserError naming a bad entry."""
    from nsblab.experiments.offline import check_delay

    delays = []
    for item in text.split(","):
        try:
            delay = float(item)
        except ValueError:
            raise UserError(
                f"--compare-delays: {item.strip()!r} is not a number of seconds"
            ) from None
        check_delay(delay, "none", "--compare-delays")
        delays.append(delay)
    return sorted(set(delays))


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def human_summary(summary: dict[str, Any], out: Path, files: int) -> str:
    """A few lines for the terminal: what ran, the mission's phases, speeds, distances, errors
    (and the paper's comparison, for the paper's escort only)."""
    c = summary["config"]
    errors = ", ".join(
        f"{k} {'-' if v is None else format(v, '.4f')}" for k, v in summary["final_errors"].items()
    )
    team = f"{c['robots']} robots" + (f" (seed {c['seed']})" if c["seed"] is not None else "")
    if c.get("delay_s"):
        team += f", delay {c['delay_s'] * 1e3:.0f} ms ({c['compensation']})"
    speed_up = summary.get("real_time_factor") or math.nan
    lines = [
        f"{c['mission']}: {team}, {c['method']}/{c['space']}, {c['projection']} projection, "
        f"{summary['simulated_s']:.1f} s simulated in {summary.get('wall_time_s', math.nan):.2f} s"
        f" ({speed_up:.0f}x real time)",
        *mission_lines(summary),
        f"  max speed         P {summary['max_robot_speed_m_s']:.3f} m/s (v_max "
        f"{c['v_max_m_s']:.3f}), wheel rim {summary['max_wheel_speed_m_s']:.3f} m/s, "
        f"commanded {summary['max_command_speed_m_s']:.3f} m/s",
        f"  min distance      robots {_metres(summary['min_robot_distance_m'])}, "
        f"robot to target {summary['min_target_distance_m']:.3f} m",
        f"  final errors      {errors}",
        f"  controller step   median {summary['controller_step_us']['median']:.0f} us, "
        f"p99 {summary['controller_step_us']['p99']:.0f} us",
        f"  wrote {files} files to {out}",
    ]
    lines += [f"  note: {note}" for note in summary.get("notes", [])]
    return "\n".join(lines)


def mission_lines(summary: dict[str, Any]) -> list[str]:
    """One line per phase of the mission (when it was entered and left, what ended it), then
    the paper's comparison if the mission is the paper's escort (``config.paper_mission``)."""
    c = summary["config"]
    record = {p["name"]: p for p in summary.get("phases") or []}
    lines = []
    for name in c.get("phases", []):
        phase = record.get(name)
        if phase is None:
            lines.append(f"  phase {name:<11} never entered")
        elif phase["left_s"] is None:
            lines.append(f"  phase {name:<11} from {phase['entered_s']:.2f} s to the end")
        else:
            lines.append(
                f"  phase {name:<11} {phase['entered_s']:.2f} s → {phase['left_s']:.2f} s,"
                f" ended by {', '.join(phase['ended_by'])}"
            )
    if c.get("paper_mission"):
        lines += [
            f"  entrapment        {_seconds(summary['entrapment_time_s'])}"
            f" (paper: {PAPER_ENTRAPMENT_S} s)",
            f"  target arrived    {_seconds(summary['destination_reached_time_s'])},"
            f" entrapped there (done) {_seconds(summary['done_time_s'])}",
        ]
    return lines


def _plot(args: argparse.Namespace) -> int:
    from nsblab.experiments.plots import plot_command

    return plot_command(args)
