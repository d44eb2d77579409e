"""Rich renderings of a monitor snapshot: the cells of the live app and the ``--once`` print.

Units on screen: metres, degrees, milliseconds, m/s, Hz. A value not known yet is ``–``.
"""

from __future__ import annotations

import math

from rich.console import Group
from rich.table import Table
from rich.text import Text

from nsblab.bus.cpu import LAB_GOAL_CORES, NODE_GOAL_CORES
from nsblab.monitor.model import Alert, CpuView, Header, RobotView, Snapshot

NONE = "–"
ROBOT_COLUMNS = (
    "robot",
    "x m",
    "y m",
    "θ °",
    "age ms",
    "rate Hz",
    "cmd L/R m/s",
    "link",
    "rtt ms",
    "retry/fail",
    "IR max",
    "stopped",
    "late %",
)
LARGE_PARTS = ("cameras", "vision")  # budgeted per frame (DESIGN.md), not as a small node
LATE_ALERT = 0.005  # the goal: at most 0.5 % of the commands written late
BAR = " ▁▂▃▄▅▆▇█"
IR_FULL_SCALE = 1023


def _num(value: float | None, fmt: str) -> str:
    return NONE if value is None else format(value, fmt)


def header_text(header: Header) -> Text:
    """Lab, mission, e-stop, time and nodes on one line."""
    text = Text()
    text.append(f" {header.lab} ", style="bold reverse")
    mission = header.mission + (" (paused)" if header.paused else "")
    text.append("  mission ").append(mission, style="bold yellow" if header.paused else "bold")
    if header.mission_detail:
        text.append(f" ({header.mission_detail})", style="dim")
    if header.phase_note:
        text.append(f" [{header.phase_note}]", style="dim")
    text.append("  e-stop ")
    if header.estop:
        text.append(f"ENGAGED by {header.estop_by}", style="bold white on red")
    else:
        text.append("released", style="green")
    text.append(f"  {header.time}")
    text.append(f"  nodes: {', '.join(header.nodes) or 'none'}", style="cyan")
    if header.cpu.total is not None:
        text.append("\n").append(cpu_text(header.cpu))
    return text


def cpu_text(cpu: CpuView) -> Text:
    """`` cpu 0.62 core / 0.8 (cameras 0.21, vision 0.18, …)``: red over the lab's goal, a part
    yellow over a small node's (``nsblab.bus.cpu``)."""
    text = Text(" cpu ")
    total = cpu.total or 0.0
    text.append(f"{total:.2f} core", style="bold red" if total > LAB_GOAL_CORES else "bold")
    text.append(f" (goal ≤ {LAB_GOAL_CORES:g}): ")
    for k, (name, cores) in enumerate(cpu.nodes.items()):
        if k:
            text.append(", ")
        small = name not in LARGE_PARTS and cores > NODE_GOAL_CORES
        text.append(f"{name} {cores:.2f}", style="yellow" if small else "")
    return text


def robot_cells(robot: RobotView, header: Header) -> list[Text]:
    """The cells of one robot's row; stale, down and slow values highlighted."""
    pose = robot.pose
    x, y, th = (pose[0], pose[1], math.degrees(pose[2])) if pose else (None, None, None)
    bad = "bold white on red"
    age = Text(_num(None if robot.age_s is None else 1e3 * robot.age_s, ".0f"))
    if robot.stale:
        age.stylize(bad)
    rate = Text(f"{robot.rate_hz:.1f}/{header.expected_rate_hz:.1f}")
    if robot.rate_hz < 0.7 * header.expected_rate_hz:
        rate.stylize("yellow")
    command = NONE if robot.command is None else f"{robot.command[0]:+.3f} {robot.command[1]:+.3f}"
    link = Text(robot.link, style="green" if robot.link == "up" else bad)
    stopped = Text(robot.stopped, style="yellow") if robot.stopped else Text("")
    return [
        Text(str(robot.id), style="bold"),
        Text(_num(x, ".3f")),
        Text(_num(y, ".3f")),
        Text(_num(th, ".0f")),
        age,
        rate,
        Text(command),
        link,
        Text(_num(robot.rtt_ms, ".1f")),
        Text(f"{robot.retries}/{robot.failures}", style="yellow" if robot.failures else ""),
        Text(_num(robot.ir_max, "d")),
        stopped,
        late_cell(robot),
    ]


def late_cell(robot: RobotView) -> Text:
    """The share of the robot's commands written after their instant, alerted above the goal."""
    if not robot.commands_written:
        return Text(NONE)
    share = robot.late_commands / robot.commands_written
    return Text(f"{100 * share:.1f}", style="bold yellow" if share > LATE_ALERT else "")


def robots_table(snapshot: Snapshot) -> Table:
    table = Table(title="robots", title_justify="left", expand=True)
    for name in ROBOT_COLUMNS:
        table.add_column(name)
    for robot in snapshot.robots:
        table.add_row(*robot_cells(robot, snapshot.header))
    return table


def vision_table(snapshot: Snapshot) -> Table:
    """Per camera: frame rate and markers; then the fused figures."""
    vision = snapshot.vision
    table = Table(title="cameras", title_justify="left", expand=True)
    table.add_column("camera")
    table.add_column("fps", justify="right")
    table.add_column("markers", justify="right")
    for camera in vision.cameras:
        table.add_row(camera.camera, f"{camera.fps:.1f}", str(camera.markers))
    interval = vision.pose_interval_s
    table.add_row(
        "poses",
        f"{vision.pose_rate_hz:.1f}",
        f"{NONE if interval is None else f'{1e3 * interval:.0f} ms'}",
    )
    table.add_row("seen by both", "", str(vision.robots_seen_by_both))
    table.add_row("disagreement", "", f"{1e3 * vision.disagreement_m:.1f} mm")
    table.add_row("locate", "", f"{vision.locate_ms:.0f} ms")
    table.add_row("missing", "", ", ".join(map(str, vision.missing)) or NONE)
    table.add_row("seq gaps", "", str(vision.seq_gaps))
    return table


def controller_summary(snapshot: Snapshot) -> Text:
    """Cycle time, interval ± jitter, β and overruns."""
    c = snapshot.controller
    period_ms = 1e3 * snapshot.header.period_s
    text = Text()
    if c.cycle_s is None:
        return text.append("controller: no telemetry yet", style="dim")
    text.append("cycle ").append(f"{1e3 * c.cycle_s:.1f} ms", style="bold")
    text.append(f" (max {_num(None if c.cycle_max_s is None else 1e3 * c.cycle_max_s, '.1f')})")
    interval = _num(None if c.interval_s is None else 1e3 * c.interval_s, ".1f")
    jitter = _num(None if c.jitter_s is None else 1e3 * c.jitter_s, ".1f")
    text.append(f"  interval {interval} ± {jitter} ms (period {period_ms:.0f})")
    text.append(f"  β {_num(c.beta, '.2f')}")
    text.append(f"  overruns {c.overruns}", style="yellow" if c.overruns else "")
    text.append("  entrapped" if c.entrapped else "  not entrapped", style="cyan")
    if c.actuation_delay_s:
        text.append(f"  delay {1e3 * c.actuation_delay_s:.0f} ms {c.compensation}")
    return text


def spark(values: list[float], width: int = 30, top: float | None = None) -> str:
    """A text sparkline of the last ``width`` values, scaled to ``top`` (default: their max)."""
    data = values[-width:]
    if not data:
        return ""
    high = top if top is not None else max(data)
    if high <= 0:
        return BAR[0] * len(data)
    steps = len(BAR) - 1
    return "".join(BAR[min(steps, max(0, round(steps * v / high)))] for v in data)


def tasks_table(snapshot: Snapshot, width: int = 30) -> Table:
    """Per task: ᾱ_k, error and their recent history."""
    c = snapshot.controller
    table = Table(title="tasks", title_justify="left", expand=True)
    for name in ("task", "ᾱ", "error", "ᾱ history", "error history"):
        table.add_column(name)
    for k, name in enumerate(c.tasks):
        alphas = c.alpha_history[k] if k < len(c.alpha_history) else []
        errors = c.error_history[k] if k < len(c.error_history) else []
        table.add_row(
            name,
            f"{c.alpha[k]:.2f}",
            f"{c.task_errors[k]:.4f}",
            spark(alphas, width, top=1.0),
            spark(errors, width),
        )
    return table


def alert_line(alert: Alert) -> Text:
    style = "bold red" if alert.level == "error" else "yellow"
    return Text.assemble((f"{alert.level.upper():7} ", style), f"{alert.subject}: {alert.text}")


def alerts_text(alerts: list[Alert]) -> Text:
    if not alerts:
        return Text("no alerts", style="green")
    return Text("\n").join(alert_line(a) for a in alerts)


def ir_bars(ir: list[int]) -> Text:
    """The 8 IR readings as bars (0…1023; higher is closer)."""
    text = Text()
    for i, value in enumerate(ir):
        filled = round(20 * value / IR_FULL_SCALE)
        style = "red" if value > 0.5 * IR_FULL_SCALE else "green"
        text.append(f"IR{i} {value:4d} ").append("█" * filled, style=style).append("\n")
    return text or Text("no IR reading yet", style="dim")


def robot_detail(robot: RobotView, header: Header) -> Text:
    """The robot detail view: everything known about one robot."""
    text = Text()
    text.append(f"robot {robot.id}\n\n", style="bold")
    if robot.pose:
        x, y, th = robot.pose
        text.append(f"pose      x {x:.4f} m  y {y:.4f} m  θ {math.degrees(th):.1f}°\n")
    cameras = ", ".join(robot.cameras) or NONE
    text.append(f"cameras   {cameras}  quality {_num(robot.quality, '.2f')}\n")
    age = _num(None if robot.age_s is None else 1e3 * robot.age_s, ".0f")
    text.append(f"pose age  {age} ms  rate {robot.rate_hz:.1f}/{header.expected_rate_hz:.1f} Hz\n")
    for label, wheels in (("commanded", robot.command), ("written  ", robot.written)):
        value = NONE if wheels is None else f"L {wheels[0]:+.3f}  R {wheels[1]:+.3f} m/s"
        text.append(f"{label} {value}\n")
    odometry = NONE if robot.odometry is None else f"L {robot.odometry[0]}  R {robot.odometry[1]}"
    text.append(f"odometry  {odometry} pulses\n")
    text.append(
        f"link      {robot.link}  rtt {_num(robot.rtt_ms, '.1f')} ms  "
        f"retries {robot.retries}  failures {robot.failures}\n"
    )
    text.append(f"stopped   {robot.stopped or 'no'}\n\n")
    text.append(ir_bars(robot.ir))
    return text


def snapshot_renderable(snapshot: Snapshot) -> Group:
    """The ``--once`` print: header, robots, cameras, controller, tasks, alerts."""
    return Group(
        header_text(snapshot.header),
        robots_table(snapshot),
        vision_table(snapshot),
        controller_summary(snapshot),
        tasks_table(snapshot),
        Text("alerts", style="bold"),
        alerts_text(snapshot.alerts),
    )
