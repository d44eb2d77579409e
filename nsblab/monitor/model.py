"""The monitor's model of a live lab: fed by bus messages, read as snapshots, no UI.

Every ``on_*`` input may be called from any Zenoh thread; ``snapshot(now)`` copies the state out
under one lock into plain dataclasses (``Snapshot.to_dict()`` is the ``--json`` line). Times are
Unix seconds (``time.time()``): an input's ``now`` is when it arrived (default: the clock), so
tests feed messages with chosen times.

Derived figures (T = ``lab.period_s``, the expected pose rate is 1/T ≈ 14.3 Hz):

- pose **age** = now − capture stamp of the newest pose set that contained the robot; the pose
  is **stale** when age > N·T, N = ``vision.missing_after_frames`` (or ``--stale-frames``);
- pose **rate** = (n − 1) / (t_n − t_1) over the capture stamps t_1…t_n of the last
  ``RATE_WINDOW_S`` of pose sets containing the robot (0 with fewer than two);
- controller **interval** and **jitter** = mean and standard deviation of the gaps between
  successive telemetry stamps (the last ``HISTORY`` cycles); a cycle **overruns** when its
  compute time ``cycle_s`` > T;
- **cpu** = cores (CPU s per wall s) of each process of the lab between the last two rounds of
  ``node/*/stats`` replies (``nsblab.bus.cpu``), summed per budget part (cameras, vision,
  emulator, …) and in total;
- the pose stream overruns when its mean gap (capture stamps, last ``RATE_WINDOW_S``) exceeds
  T·(1 + ``OVERRUN_TOLERANCE``): one late frame is jitter, a slow stream is an overrun.

Alert rules (:func:`alert_rules`): stale or missing poses, links down or silent drivers,
overruns, dropped messages (the bus's invalid-message and handler-error counters, and gaps in
the pose sequence numbers), vision warnings, robots held stopped, and the e-stop.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

from nsblab.bus.cpu import budget, cores_between, sample_of
from nsblab.bus.messages import (
    ESTOP_PHASE,
    EStop,
    MissionState,
    NodeStats,
    PoseSet,
    RobotState,
    Telemetry,
    VisionStatus,
    WheelCommand,
)
from nsblab.config.schema import Lab

RATE_WINDOW_S = 2.0
HISTORY = 120  # samples kept for the live plots (≈ 8 s at 14.3 Hz)
OVERRUN_TOLERANCE = 0.25
STATE_SILENCE_PERIODS = 15  # a driver publishes every period: this many missing → "no state"
TELEMETRY_SILENCE_S = 2.0

Level = Literal["error", "warning"]


# --- the snapshot -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Alert:
    """One active alert: ``kind`` (machine name), ``subject`` (robot id, node…), a sentence."""

    level: Level
    kind: str
    subject: str
    text: str


@dataclass
class RobotView:
    """One robot's row. Poses in m and rad, speeds in m/s, times in s; None: not known yet."""

    id: int
    pose: tuple[float, float, float] | None = None
    cameras: list[str] = field(default_factory=list)
    quality: float | None = None
    age_s: float | None = None
    stale: bool = True
    rate_hz: float = 0.0
    command: tuple[float, float] | None = None  # the controller's last WheelCommand
    written: tuple[float, float] | None = None  # the last speeds the driver wrote to the link
    link: str = "unknown"  # up / down / unknown (no state yet or driver silent)
    state_age_s: float | None = None
    rtt_ms: float | None = None
    retries: int = 0
    failures: int = 0
    ir: list[int] = field(default_factory=list)
    ir_max: int | None = None
    odometry: tuple[int, int] | None = None
    stopped: str = ""
    speed_history: list[float] = field(default_factory=list)  # ‖ṗ‖ from successive poses
    commands_written: int = 0  # by the driver since it started
    late_commands: int = 0  # of those, written after their instant


@dataclass
class CameraView:
    camera: str
    fps: float
    markers: int


@dataclass
class VisionView:
    cameras: list[CameraView] = field(default_factory=list)
    robots_seen_by_both: int = 0
    disagreement_m: float = 0.0
    missing: list[int] = field(default_factory=list)
    locate_ms: float = 0.0
    warnings: list[str] = field(default_factory=list)
    status_age_s: float | None = None
    pose_rate_hz: float = 0.0
    pose_interval_s: float | None = None
    seq_gaps: int = 0  # pose sets never received (gaps in seq)


@dataclass
class ControllerView:
    tasks: list[str] = field(default_factory=list)
    alpha: list[float] = field(default_factory=list)
    beta: float | None = None
    task_errors: list[float] = field(default_factory=list)
    cycle_s: float | None = None
    cycle_max_s: float | None = None
    interval_s: float | None = None
    jitter_s: float | None = None
    overruns: int = 0
    entrapped: bool = False
    age_s: float | None = None
    cycle_history_ms: list[float] = field(default_factory=list)
    beta_history: list[float] = field(default_factory=list)
    alpha_history: list[list[float]] = field(default_factory=list)  # [task][sample]
    error_history: list[list[float]] = field(default_factory=list)  # [task][sample]
    actuation_delay_s: float = 0.0  # the lab's L: capture → wheels
    compensation: str = ""


@dataclass
class CpuView:
    """Cores per budget part and in total over ``span_s`` before ``at`` (None: not measured
    yet, it takes two rounds of stats)."""

    total: float | None = None
    nodes: dict[str, float] = field(default_factory=dict)
    span_s: float | None = None
    at: float | None = None


@dataclass
class Header:
    lab: str
    time: str
    stamp: float
    mission: str
    paused: bool
    mission_detail: str
    estop: bool
    estop_by: str
    nodes: list[str]
    period_s: float
    expected_rate_hz: float
    stale_after_s: float
    phase_note: str = ""  # "phase 2/3 — until arrived and entrapped: arrived ✓, entrapped ✗ (…)"
    cpu: CpuView = field(default_factory=CpuView)


@dataclass
class Snapshot:
    header: Header
    robots: list[RobotView]
    vision: VisionView
    controller: ControllerView
    alerts: list[Alert]
    dropped: dict[str, int]
    received: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def robot(self, robot_id: int) -> RobotView:
        for row in self.robots:
            if row.id == robot_id:
                return row
        raise KeyError(f"robot {robot_id} is not in the lab")


# --- per-robot tracking -----------------------------------------------------------------------


class _RobotTrack:
    def __init__(self, robot_id: int) -> None:
        self.id = robot_id
        self.pose: tuple[float, float, float] | None = None
        self.pose_stamp: float | None = None
        self.cameras: list[str] = []
        self.quality: float | None = None
        self.stamps: deque[float] = deque()
        self.speeds: deque[float] = deque(maxlen=HISTORY)
        self.command: WheelCommand | None = None
        self.state: RobotState | None = None
        self.state_at: float | None = None

    def add_pose(self, x: float, y: float, theta: float, stamp: float, now: float) -> None:
        if self.pose is not None and self.pose_stamp is not None and stamp > self.pose_stamp:
            dt = stamp - self.pose_stamp
            self.speeds.append(math.hypot(x - self.pose[0], y - self.pose[1]) / dt)
        if self.pose_stamp is None or stamp >= self.pose_stamp:
            self.pose, self.pose_stamp = (x, y, theta), stamp
        self.stamps.append(stamp)
        _trim(self.stamps, now - RATE_WINDOW_S)


def _trim(times: deque[float], oldest: float) -> None:
    while times and times[0] < oldest:
        times.popleft()


def _rate(stamps: deque[float], now: float) -> float:
    """Pose sets per second from capture stamps of the last window: (n − 1) / (t_n − t_1).

    Capture stamps, not arrival times: the figure is the vision's rate, whatever delays the
    delivery to this process. It falls to 0 when fewer than two stamps are left in the window.
    """
    recent = [t for t in stamps if t >= now - RATE_WINDOW_S]
    if len(recent) < 2 or recent[-1] <= recent[0]:
        return 0.0
    return (len(recent) - 1) / (recent[-1] - recent[0])


def _mean_std(values: Iterable[float]) -> tuple[float | None, float | None]:
    data = list(values)
    if not data:
        return None, None
    mean = sum(data) / len(data)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in data) / len(data))


# --- the model --------------------------------------------------------------------------------


class LabModel:
    """Thread-safe state of one lab as seen on the bus; ``snapshot()`` for the views."""

    def __init__(
        self,
        lab: Lab,
        stale_frames: int | None = None,
        clock: Callable[[], float] = time.time,
        drop_counts: Callable[[], dict[str, int]] | None = None,
    ) -> None:
        if stale_frames is not None and stale_frames < 1:
            raise ValueError(f"stale frames must be >= 1, got {stale_frames}")
        self.lab = lab
        self.period_s = lab.period_s
        self.stale_frames = stale_frames or lab.vision.missing_after_frames
        self._clock = clock
        self._drop_counts = drop_counts
        self._lock = threading.Lock()
        self._robots = {r.id: _RobotTrack(r.id) for r in lab.robots}
        self._pose_stamps: deque[float] = deque()
        self._last_seq: int | None = None
        self._seq_gaps = 0
        self._vision: VisionStatus | None = None
        self._vision_at: float | None = None
        self._telemetry: Telemetry | None = None
        self._telemetry_at: float | None = None
        self._tele_stamps: deque[float] = deque(maxlen=HISTORY)
        self._cycles: deque[float] = deque(maxlen=HISTORY)
        self._betas: deque[float] = deque(maxlen=HISTORY)
        self._alphas: list[deque[float]] = []
        self._errors: list[deque[float]] = []
        self._overruns = 0
        self._mission = "unknown"
        self._mission_stamp = 0.0
        self._mission_detail = ""
        self._phase_note = ""
        self._paused = False
        self._estop: EStop | None = None
        self._nodes: set[str] = set()
        self._received: dict[str, int] = {}
        self._cpu_sample: tuple[float, dict[str, tuple[float, float]]] | None = None
        self._cpu = CpuView()

    # --- inputs (any thread) ----------------------------------------------------------------

    def on_poses(self, poses: PoseSet, key: str = "", now: float | None = None) -> None:
        now = self._now(now)
        with self._lock:
            self._count("pose_set")
            self._pose_stamps.append(poses.stamp)
            _trim(self._pose_stamps, now - RATE_WINDOW_S)
            if self._last_seq is not None and poses.seq > self._last_seq + 1:
                self._seq_gaps += poses.seq - self._last_seq - 1
            self._last_seq = poses.seq if self._last_seq is None else max(poses.seq, self._last_seq)
            for pose in poses.robots:
                track = self._robots.get(pose.id)
                if track is None:
                    continue  # a marker of another lab or a stray id: not ours to show
                track.add_pose(pose.x, pose.y, pose.theta, poses.stamp, now)
                track.cameras, track.quality = list(pose.cameras), pose.quality

    def on_command(self, command: WheelCommand, key: str = "") -> None:
        with self._lock:
            self._count("wheel_command")
            track = self._robots.get(command.robot)
            if track is not None:
                track.command = command

    def on_state(self, state: RobotState, key: str = "", now: float | None = None) -> None:
        now = self._now(now)
        with self._lock:
            self._count("robot_state")
            track = self._robots.get(state.robot)
            if track is not None:
                track.state, track.state_at = state, now

    def on_telemetry(self, telemetry: Telemetry, key: str = "", now: float | None = None) -> None:
        now = self._now(now)
        with self._lock:
            self._count("telemetry")
            self._telemetry, self._telemetry_at = telemetry, now
            self._tele_stamps.append(telemetry.stamp)
            self._cycles.append(telemetry.cycle_s)
            self._betas.append(telemetry.beta)
            if telemetry.cycle_s > self.period_s:
                self._overruns += 1
            if len(self._alphas) != len(telemetry.tasks):
                self._alphas = [deque(maxlen=HISTORY) for _ in telemetry.tasks]
                self._errors = [deque(maxlen=HISTORY) for _ in telemetry.tasks]
            for k, (a, e) in enumerate(zip(telemetry.alpha, telemetry.task_errors, strict=True)):
                self._alphas[k].append(a)
                self._errors[k].append(e)
            self._set_mission(telemetry.mission, telemetry.stamp)

    def on_vision(self, status: VisionStatus, key: str = "", now: float | None = None) -> None:
        now = self._now(now)
        with self._lock:
            self._count("vision_status")
            self._vision, self._vision_at = status, now

    def on_estop(self, estop: EStop, key: str = "") -> None:
        with self._lock:
            self._count("estop")
            if self._estop is None or estop.stamp >= self._estop.stamp:
                self._estop = estop

    def on_mission(self, state: MissionState, action: str = "state") -> None:
        """A reply of ``controller/mission``; an accepted pause/resume/start sets ``paused``.

        The phase list has ``paused``, but a controller may report the phase it paused in; the
        pause this monitor asked for is remembered until it resumes or starts the mission.
        """
        with self._lock:
            self._set_mission(state.state, state.stamp)
            self._mission_detail = state.detail  # why refused, or why held paused
            self._phase_note = phase_note(state)
            if state.accepted and action == "pause":
                self._paused = True
            elif state.accepted and action in ("resume", "start"):
                self._paused = False

    def on_alive(self, node: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._nodes.add(node)
            else:
                self._nodes.discard(node)

    def on_stats(self, reports: Iterable[NodeStats], now: float | None = None) -> None:
        """One round of ``node/*/stats`` replies: the cores since the previous round."""
        now = self._now(now)
        sample = sample_of(reports)
        with self._lock:
            previous = self._cpu_sample
            self._cpu_sample = (now, sample)
            if previous is None:
                return
            parts = budget(cores_between(previous[1], sample))
            self._cpu = CpuView(
                total=sum(parts.values()), nodes=parts, span_s=now - previous[0], at=now
            )

    def _set_mission(self, phase: str, stamp: float) -> None:
        if stamp >= self._mission_stamp:
            self._mission, self._mission_stamp = phase, stamp

    def _count(self, kind: str) -> None:
        self._received[kind] = self._received.get(kind, 0) + 1

    def _now(self, now: float | None) -> float:
        return self._clock() if now is None else now

    # --- output -----------------------------------------------------------------------------

    def snapshot(self, now: float | None = None) -> Snapshot:
        """Everything the views show, at ``now``, with the alerts of that moment."""
        now = self._now(now)
        dropped = dict(self._drop_counts()) if self._drop_counts else {}
        with self._lock:
            robots = [self._robot_view(t, now) for t in self._robots.values()]
            header = self._header(robots, now)
            vision = self._vision_view(now)
            controller = self._controller_view(now)
            received = dict(self._received)
        alerts = alert_rules(header, robots, vision, controller, dropped)
        return Snapshot(header, robots, vision, controller, alerts, dropped, received)

    @property
    def stale_after_s(self) -> float:
        return self.stale_frames * self.period_s

    def _robot_view(self, track: _RobotTrack, now: float) -> RobotView:
        view = RobotView(id=track.id, pose=track.pose, cameras=list(track.cameras))
        view.quality = track.quality
        if track.pose_stamp is not None:
            view.age_s = max(0.0, now - track.pose_stamp)
            view.stale = view.age_s > self.stale_after_s
        view.rate_hz = _rate(track.stamps, now)
        view.speed_history = list(track.speeds)
        if track.command is not None:
            view.command = (track.command.left, track.command.right)
        state = track.state
        if state is not None and track.state_at is not None:
            view.state_age_s = now - track.state_at
            silent = view.state_age_s > STATE_SILENCE_PERIODS * self.period_s
            view.link = "unknown" if silent else state.link
            view.rtt_ms = None if state.rtt_s is None else 1e3 * state.rtt_s
            view.retries, view.failures = state.retries, state.failures
            view.ir = list(state.ir or [])
            view.ir_max = max(view.ir) if view.ir else None
            if state.odometry is not None:
                view.odometry = (state.odometry.left, state.odometry.right)
            if state.last_command is not None:
                view.written = (state.last_command.left, state.last_command.right)
            view.stopped = state.stopped
            view.commands_written, view.late_commands = state.written, state.late
        return view

    def _header(self, robots: list[RobotView], now: float) -> Header:
        estop = self._estop
        engaged = estop.engaged if estop is not None else False
        by = estop.by if estop is not None else ""
        if estop is None and any(r.stopped == "e-stop" for r in robots):
            engaged, by = True, "(seen from the drivers)"  # engaged before this monitor started
        return Header(
            lab=self.lab.lab,
            time=datetime.fromtimestamp(now, UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
            stamp=now,
            # Even before the controller's next cycle says so (or with no poses to answer).
            mission=ESTOP_PHASE if engaged else self._mission,
            paused=self._paused or self._mission == "paused",
            mission_detail=self._mission_detail,
            estop=engaged,
            estop_by=by,
            nodes=sorted(self._nodes),
            period_s=self.period_s,
            expected_rate_hz=1.0 / self.period_s,
            stale_after_s=self.stale_after_s,
            phase_note=self._phase_note,
            cpu=CpuView(self._cpu.total, dict(self._cpu.nodes), self._cpu.span_s, self._cpu.at),
        )

    def _vision_view(self, now: float) -> VisionView:
        view = VisionView(seq_gaps=self._seq_gaps)
        view.pose_rate_hz = _rate(self._pose_stamps, now)
        stamps = list(self._pose_stamps)
        if len(stamps) >= 2:
            view.pose_interval_s = (stamps[-1] - stamps[0]) / (len(stamps) - 1)
        status = self._vision
        if status is not None and self._vision_at is not None:
            view.cameras = [CameraView(c.camera, c.fps, c.markers) for c in status.cameras]
            view.robots_seen_by_both = status.robots_seen_by_both
            view.disagreement_m = status.disagreement_m
            view.missing = list(status.missing)
            view.locate_ms = status.locate_ms
            view.warnings = list(status.warnings)
            view.status_age_s = now - self._vision_at
        return view

    def _controller_view(self, now: float) -> ControllerView:
        view = ControllerView(overruns=self._overruns)
        view.actuation_delay_s = self.lab.controller.actuation_delay_s
        view.compensation = self.lab.controller.compensation
        telemetry = self._telemetry
        if telemetry is None or self._telemetry_at is None:
            return view
        view.tasks = list(telemetry.tasks)
        view.alpha = list(telemetry.alpha)
        view.beta = telemetry.beta
        view.task_errors = list(telemetry.task_errors)
        view.entrapped = telemetry.entrapped
        view.cycle_s = telemetry.cycle_s
        view.cycle_max_s = max(self._cycles)
        stamps = list(self._tele_stamps)
        view.interval_s, view.jitter_s = _mean_std(b - a for a, b in itertools.pairwise(stamps))
        view.age_s = now - self._telemetry_at
        view.cycle_history_ms = [1e3 * c for c in self._cycles]
        view.beta_history = list(self._betas)
        view.alpha_history = [list(a) for a in self._alphas]
        view.error_history = [list(e) for e in self._errors]
        return view


# --- alert rules ------------------------------------------------------------------------------


def alert_rules(
    header: Header,
    robots: list[RobotView],
    vision: VisionView,
    controller: ControllerView,
    dropped: dict[str, int],
) -> list[Alert]:
    """The active alerts, errors first (pure: the same views always give the same alerts)."""
    alerts: list[Alert] = []
    if header.estop:
        alerts.append(Alert("error", "estop", "lab", f"e-stop engaged by {header.estop_by}"))
    for robot in robots:
        alerts += _robot_alerts(robot, header)
    alerts += _timing_alerts(header, vision, controller)
    lost = sum(dropped.values())
    if lost:
        detail = ", ".join(f"{k} {n}" for k, n in sorted(dropped.items()) if n)
        alerts.append(Alert("warning", "dropped", "bus", f"{lost} messages dropped ({detail})"))
    if vision.seq_gaps:
        alerts.append(
            Alert("warning", "dropped", "poses", f"{vision.seq_gaps} pose sets never arrived")
        )
    alerts += [Alert("warning", "vision", "vision", w) for w in vision.warnings]
    return sorted(alerts, key=lambda a: a.level != "error")


def _robot_alerts(robot: RobotView, header: Header) -> list[Alert]:
    subject = f"robot {robot.id}"
    alerts = []
    if robot.age_s is None:
        alerts.append(Alert("error", "stale_pose", subject, "no pose received yet"))
    elif robot.stale:
        alerts.append(
            Alert("error", "stale_pose", subject, f"pose {1e3 * robot.age_s:.0f} ms old (stale)")
        )
    if robot.link == "down":
        alerts.append(Alert("error", "link_down", subject, "link down"))
    elif robot.link == "unknown":
        alerts.append(Alert("error", "link_down", subject, "no state from its driver"))
    if robot.stopped and not (robot.stopped == "e-stop" and header.estop):
        alerts.append(Alert("warning", "stopped", subject, f"held stopped: {robot.stopped}"))
    return alerts


def _timing_alerts(header: Header, vision: VisionView, controller: ControllerView) -> list[Alert]:
    alerts = []
    period = header.period_s
    if controller.cycle_max_s is not None and controller.cycle_max_s > period:
        alerts.append(
            Alert(
                "warning",
                "overrun",
                "controller",
                f"cycle {1e3 * controller.cycle_max_s:.0f} ms > period {1e3 * period:.0f} ms "
                f"({controller.overruns} overruns)",
            )
        )
    if controller.age_s is not None and controller.age_s > TELEMETRY_SILENCE_S:
        alerts.append(
            Alert("warning", "silent", "controller", f"no telemetry for {controller.age_s:.1f} s")
        )
    interval = vision.pose_interval_s
    if interval is not None and interval > period * (1 + OVERRUN_TOLERANCE):
        alerts.append(
            Alert(
                "warning",
                "overrun",
                "poses",
                f"pose period {1e3 * interval:.0f} ms > {1e3 * period:.0f} ms",
            )
        )
    return alerts


def phase_note(state: MissionState) -> str:
    """Which phase of how many, what ends it and how far that is ('' outside a phase)."""
    if state.phase_index is None or not state.phases:
        return ""
    note = f"phase {state.phase_index + 1}/{len(state.phases)}"
    if state.until:
        note += f" — {state.until}"
    return note + (f": {state.progress}" if state.progress else "")
