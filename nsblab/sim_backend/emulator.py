"""The multi-robot Khepera II emulator: one shared World, one serial endpoint per robot.

Each robot gets a pseudo-terminal (default) or a TCP port and a thread that reads request lines,
lets the robot's ``Firmware`` execute them on the shared ``World`` and sends the replies through
the robot's ``LinkModel`` (byte timing, Bluetooth latency, dropped/corrupted replies, stalls).
A driver cannot tell it from a robot behind ``/dev/rfcommN``.

Time: in real-time mode World time is wall-clock seconds since ``start``; the World is exact
between commands, so it is advanced to "now" before each command and on a background tick that
also runs the firmware's position controller and the config's timed faults: every ``TICK_S``
while a robot moves in position mode, else at the next timed fault but at least every
``IDLE_TICK_S`` (the World is exact on its arcs, so a tick with nothing to control changes
nothing: a waking thread costs CPU). With ``realtime=False`` time only moves through ``step``
(deterministic tests).

Faults at run time: ``inject(robot_id, drop_reply=0.05, ...)`` changes link settings,
``disconnect(robot_id, seconds)`` and ``reboot(robot_id)`` act at once. A disconnected robot
keeps driving at its last speed (no firmware watchdog); on a pty it stops answering and discards
what it receives, on TCP its connection is closed and new ones are refused until it is over. A
rebooted robot stops, zeroes its counters, is deaf for ``faults.reboot_for_s`` and then sends
``protocol.REBOOT_BANNER``.

Tests read the truth through ``snapshot()`` (poses, wheel speeds, counters, link counters) and
``history(robot_id)`` (every request applied, with its World time), never through the link.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from nsblab.config.schema import Lab, Robot
from nsblab.khepera import protocol as kp
from nsblab.sim_backend.endpoints import PtyEndpoint, TcpEndpoint, is_link_path
from nsblab.sim_backend.faults import FaultSchedule, LinkModel, LinkSettings
from nsblab.sim_backend.firmware import TICK_S, Firmware
from nsblab.sim_backend.world import World

log = logging.getLogger(__name__)

Transport = Literal["pty", "tcp"]
POLL_S = 0.02  # how often a robot thread looks at its link while it is down or booting
IDLE_POLL_S = 0.1  # … and at its faults and stop flag otherwise (a request wakes it at once)
IDLE_TICK_S = 0.5  # the background tick with no position move and no fault due sooner
SLEEP_UNDER_S = 0.05  # a link delay shorter than this is slept, not waited on the stop flag
HISTORY_LENGTH = 100_000


@dataclass
class LinkCounters:
    """What happened on one robot's link since the emulator started."""

    bytes_in: int = 0
    bytes_discarded: int = 0  # received while disconnected or booting
    lines: int = 0
    applied: int = 0  # requests executed
    error_replies: int = 0  # lines answered with an error reply (and ignored)
    replies_sent: int = 0
    replies_dropped: int = 0
    replies_corrupted: int = 0
    bytes_unsent: int = 0  # the driver was not reading (pty buffer full, socket gone)
    stalls: int = 0
    disconnects: int = 0
    reboots: int = 0
    internal_errors: int = 0  # bugs: logged, answered as a protocol error, never fatal


@dataclass(frozen=True)
class AppliedCommand:
    """A request a robot executed, stamped with World time (s)."""

    t: float
    cmd: str
    args: tuple[int, ...]


@dataclass(frozen=True)
class RobotSnapshot:
    """One robot's true state: pose (x, y, θ), rim speeds (m/s), commanded units, counters."""

    id: int
    url: str
    pose: tuple[float, float, float]
    wheel_speeds: tuple[float, float]
    wheel_units: tuple[int, int]
    encoders: tuple[int, int]
    mode: int
    leds: tuple[int, int]
    connected: bool
    booting: bool
    counters: dict[str, int]


@dataclass(frozen=True)
class Snapshot:
    """The whole team at World time ``t``; arrays in the order of ``lab.robots``."""

    t: float
    poses: np.ndarray
    wheel_speeds: np.ndarray
    robots: dict[int, RobotSnapshot] = field(default_factory=dict)


class RobotPort:
    """One robot's link: endpoint, line framer, link model and firmware, served by one thread."""

    def __init__(
        self,
        emulator: Emulator,
        index: int,
        endpoint: PtyEndpoint | TcpEndpoint,
        firmware: Firmware,
        rng: random.Random,
    ) -> None:
        self.emulator = emulator
        self.index = index
        self.robot: Robot = firmware.robot
        self.endpoint = endpoint
        self.firmware = firmware
        self.link = LinkModel(LinkSettings.from_emulation(self.robot.emulation), rng)
        self.schedule = FaultSchedule.from_emulation(self.robot.emulation)
        self.framer = kp.RequestFramer()
        self.counters = LinkCounters()
        self.history: deque[AppliedCommand] = deque(maxlen=HISTORY_LENGTH)
        self._lock = threading.Lock()
        self._disconnected_until = 0.0  # time.monotonic()
        self._booting_until: float | None = None
        self._suspended = False
        self._thread = threading.Thread(
            target=self._run, name=f"emulated-robot-{self.robot.id}", daemon=True
        )

    @property
    def url(self) -> str:
        return self.endpoint.url

    # --- faults -----------------------------------------------------------------------------

    def disconnect(self, seconds: float) -> None:
        if not seconds >= 0:
            raise ValueError(f"robot {self.robot.id}: disconnect time must be >= 0, got {seconds}")
        with self._lock:
            self._disconnected_until = max(self._disconnected_until, time.monotonic() + seconds)
            self.counters.disconnects += 1

    def reconnect(self) -> None:
        """Plug the link back in now, ending any disconnect."""
        with self._lock:
            self._disconnected_until = 0.0

    def reboot(self) -> None:
        """Power-cycle now (the caller holds the World lock): stopped, zeroed, deaf, then banner."""
        self.firmware.reboot()
        with self._lock:
            self._booting_until = time.monotonic() + self.robot.emulation.faults.reboot_for_s
            self.counters.reboots += 1
        self.history.append(AppliedCommand(self.emulator.world.t, "reboot", ()))

    @property
    def connected(self) -> bool:
        return time.monotonic() >= self._disconnected_until

    @property
    def booting(self) -> bool:
        return self._booting_until is not None

    def _deaf(self) -> bool:
        return not self.connected or self.booting

    # --- the thread -------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        stop = self.emulator._stopping
        while not stop.is_set():
            try:
                self._service()
                data = self.endpoint.read(POLL_S if self._pending() else IDLE_POLL_S)
                if data:
                    self._receive(data)
            except Exception:  # a bug must not kill the robot: log, count, carry on
                log.exception("emulated robot %s: internal error", self.robot.id)
                self.counters.internal_errors += 1
                stop.wait(POLL_S)

    def _service(self) -> None:
        """Apply the link's state: unplug/replug the endpoint, finish a boot with its banner."""
        connected = self.connected
        if not connected and not self._suspended:
            self.endpoint.suspend()
            self.framer.reset()
            self._suspended = True
        elif connected and self._suspended:
            self.endpoint.resume()
            self._suspended = False
        if self._booting_until is not None and time.monotonic() >= self._booting_until:
            with self._lock:
                self._booting_until = None
            self.framer.reset()
            if connected:
                self._send(kp.REBOOT_BANNER)

    def _pending(self) -> bool:
        """A link change to apply soon: a disconnect or a boot to finish, an endpoint to resume."""
        return self._suspended or self._booting_until is not None or not self.connected

    def _receive(self, data: bytes) -> None:
        self.counters.bytes_in += len(data)
        if self._deaf():
            self.counters.bytes_discarded += len(data)
            return
        for line in self.framer.feed(data):
            self._serve(line)

    def _serve(self, line: bytes) -> None:
        """Execute one line once it is fully on the wire, then send its reply as the link would."""
        stop = self.emulator._stopping
        _pause(stop, self.link.wire_time(len(line) + 1))
        reply = self.emulator.handle_line(self.robot.id, line)
        plan = self.link.plan(reply)
        if plan.stalled:
            self.counters.stalls += 1
        if plan.delay_s > 0:
            _pause(stop, plan.delay_s)
        if plan.data is None or self._deaf() or stop.is_set():
            self.counters.replies_dropped += 1  # lost on the air, or while the radio was down
            return
        if plan.corrupted_bytes:
            self.counters.replies_corrupted += 1
        self._send(plan.data)

    def _send(self, data: bytes) -> None:
        written = self.endpoint.write(data)
        self.counters.bytes_unsent += len(data) - written
        if written == len(data):
            self.counters.replies_sent += 1

    def execute(self, line: bytes, now: float) -> bytes:
        """Run one line on the firmware (World lock held, World at ``now``) and count it."""
        self.counters.lines += 1
        try:
            request, reply = self.firmware.handle(line, now)
        except Exception:
            log.exception("emulated robot %s: internal error on %r", self.robot.id, line)
            self.counters.internal_errors += 1
            return kp.PROTOCOL_ERROR
        if request is None:
            self.counters.error_replies += 1
        else:
            self.counters.applied += 1
            self.history.append(AppliedCommand(now, request.cmd, request.args))
        return reply

    def close(self) -> None:
        self.endpoint.close()


class Emulator:
    """A whole team of emulated Khepera II robots in one World.

    ``Emulator(lab, transport="pty" | "tcp", base_port=None, realtime=True)``; ``start()`` opens
    the endpoints (``urls``: robot id → pyserial URL) and the threads; ``stop()`` stops every
    robot and releases everything. Usable as a context manager.

    pty: a robot whose ``link`` is a filesystem path outside /dev
    (``/tmp/nsblab-links/paper/robot-1``) gets a symlink there to its pty (``make_links``), so a
    driver opens the path from the config.
    TCP: robot k listens on 127.0.0.1:base_port+k (``base_port`` None or 0: free ports).
    """

    def __init__(
        self,
        lab: Lab,
        transport: Transport = "pty",
        base_port: int | None = None,
        realtime: bool = True,
        *,
        host: str = "127.0.0.1",
        make_links: bool = True,
        seed: int | None = None,
        poses: np.ndarray | None = None,
    ) -> None:
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        self.lab = lab
        self.transport = transport
        self.base_port = base_port
        self.host = host
        self.realtime = realtime
        self.make_links = make_links
        self.seed = seed
        self.world = World(lab, poses=poses, seed=seed)
        self.lock = threading.RLock()  # guards the World and every firmware
        self.ports: dict[int, RobotPort] = {}
        self._stopping = threading.Event()
        self._wake_tick = threading.Event()  # a move started while the tick was idle
        self._tick_idle = False
        self._ticker: threading.Thread | None = None
        self._t0 = 0.0
        self._started = False

    # --- life cycle -------------------------------------------------------------------------

    def start(self) -> Emulator:
        if self._started:
            raise RuntimeError("emulator already started")
        self._started = True
        try:
            for index, robot in enumerate(self.world.robots):
                self.ports[robot.id] = self._make_port(index, robot)
        except BaseException:
            self._close_ports()
            raise
        self._t0 = time.monotonic() - self.world.t
        for port in self.ports.values():
            port.start()
        if self.realtime:
            self._ticker = threading.Thread(
                target=self._tick_loop, name="emulator-tick", daemon=True
            )
            self._ticker.start()
        return self

    def _make_port(self, index: int, robot: Robot) -> RobotPort:
        if self.transport == "tcp":
            port = 0 if not self.base_port else self.base_port + index
            endpoint: PtyEndpoint | TcpEndpoint = TcpEndpoint(self.host, port)
        else:
            link = robot.link if self.make_links and is_link_path(robot.link) else None
            endpoint = PtyEndpoint(link)
        seed = robot.emulation.seed
        if seed is None:
            seed = None if self.seed is None else self.seed * 1000 + robot.id
        rng = random.Random(seed)
        return RobotPort(self, index, endpoint, Firmware(self.world, index, rng), rng)

    def stop(self) -> None:
        """Stop every robot (D,0,0 semantics), end the threads, close endpoints and symlinks."""
        if not self._started:
            return
        self._stopping.set()
        self._wake_tick.set()
        for port in self.ports.values():
            port.join(2.0)
        if self._ticker is not None:
            self._ticker.join(2.0)
        with self.lock:
            self._advance()
            self.world.stop()
        self._close_ports()
        self._started = False

    def _close_ports(self) -> None:
        for port in self.ports.values():
            port.close()

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def urls(self) -> dict[int, str]:
        return {robot_id: port.url for robot_id, port in self.ports.items()}

    # --- time -------------------------------------------------------------------------------

    def now(self) -> float:
        """World time (s): wall clock since start in real time, else the World's own clock."""
        return time.monotonic() - self._t0 if self.realtime and self._started else self.world.t

    def _advance(self) -> float:
        now = self.now()
        if now > self.world.t:
            self.world.advance_to(now)
        return self.world.t

    def _tick_loop(self) -> None:
        next_tick = time.monotonic()
        interval = TICK_S
        while not self._stopping.is_set():
            next_tick = max(next_tick + interval, time.monotonic())
            if self._wake_tick.wait(next_tick - time.monotonic()):
                self._wake_tick.clear()
                next_tick = time.monotonic()
            try:
                with self.lock:
                    now = self._advance()
                    self._tick(now)
                    interval = self._tick_interval(now)
                    self._tick_idle = interval > TICK_S
            except Exception:
                log.exception("emulator tick failed")
                interval = TICK_S

    def _tick_interval(self, now: float) -> float:
        """``TICK_S`` while a firmware runs its position loop, else until the next timed fault,
        between ``TICK_S`` and ``IDLE_TICK_S`` (under the World's lock; a request that starts
        a move wakes the tick at once, ``handle_line``)."""
        if any(port.firmware.state.move is not None for port in self.ports.values()):
            return TICK_S
        upcoming = [
            at - now
            for port in self.ports.values()
            for at in (port.schedule.disconnect_at_s, port.schedule.reboot_at_s)
            if at is not None
        ]
        return min(max(min(upcoming, default=IDLE_TICK_S), TICK_S), IDLE_TICK_S)

    def _tick(self, now: float) -> None:
        for port in self.ports.values():
            port.firmware.tick(now)
            for fault in port.schedule.due(now):
                if fault == "disconnect":
                    port.disconnect(port.schedule.disconnect_for_s)
                else:
                    port.reboot()

    def step(self, dt: float) -> None:
        """Advance a non-real-time emulator by dt seconds in ``TICK_S`` steps."""
        if self.realtime:
            raise RuntimeError("step() is for realtime=False; a real-time World follows the clock")
        end = self.world.t + dt
        with self.lock:
            while self.world.t < end - 1e-12:
                self.world.advance_to(min(self.world.t + TICK_S, end))
                self._tick(self.world.t)

    # --- the line handler -------------------------------------------------------------------

    def handle_line(self, robot_id: int, line: bytes) -> bytes:
        """Execute one request line on a robot, no link model; returns the reply bytes.

        This is what each robot thread calls for every line its framer cuts; tests and fuzzers
        may call it directly. It never raises on any input.
        """
        port = self._port(robot_id)
        with self.lock:
            reply = port.execute(line, self._advance())
            if self._tick_idle and port.firmware.state.move is not None:
                self._tick_idle = False
                self._wake_tick.set()  # its position loop starts now, not at an idle tick
            return reply

    # --- faults -----------------------------------------------------------------------------

    def inject(
        self,
        robot_id: int,
        *,
        disconnect_for_s: float | None = None,
        reboot: bool = False,
        reconnect: bool = False,
        **link_settings: float,
    ) -> LinkSettings:
        """Inject faults now; returns the link settings in force.

        Link settings: ``drop_reply``, ``corrupt_byte``, ``stall_probability``, ``stall_s``,
        ``latency_mean_s``, ``latency_jitter_s``, ``baud``; plus a disconnect and a reboot, or
        a reconnect (first, so a fault can be undone and another injected in one call).
        """
        port = self._port(robot_id)
        settings = port.link.update(**link_settings) if link_settings else port.link.settings
        if reconnect:
            port.reconnect()
        if disconnect_for_s is not None:
            port.disconnect(disconnect_for_s)
        if reboot:
            self.reboot(robot_id)
        return settings

    def disconnect(self, robot_id: int, seconds: float) -> None:
        self._port(robot_id).disconnect(seconds)

    def reboot(self, robot_id: int) -> None:
        port = self._port(robot_id)
        with self.lock:
            self._advance()
            port.reboot()

    # --- the truth, for tests ---------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        with self.lock:
            t = self._advance()
            robots = {}
            for robot_id, port in self.ports.items():
                i = port.index
                state = port.firmware.state
                robots[robot_id] = RobotSnapshot(
                    id=robot_id,
                    url=port.url,
                    pose=tuple(float(v) for v in self.world.poses[i]),
                    wheel_speeds=tuple(float(v) for v in self.world.wheel_speeds[i]),
                    wheel_units=tuple(int(v) for v in self.world.wheel_units[i]),
                    encoders=self.world.encoders(i),
                    mode=state.mode,
                    leds=(state.leds[0], state.leds[1]),
                    connected=port.connected,
                    booting=port.booting,
                    counters=asdict(port.counters),
                )
            return Snapshot(t, self.world.poses.copy(), self.world.wheel_speeds.copy(), robots)

    def history(self, robot_id: int) -> list[AppliedCommand]:
        with self.lock:
            return list(self._port(robot_id).history)

    def firmware(self, robot_id: int) -> Firmware:
        return self._port(robot_id).firmware

    def with_world(self, fn: Callable[[World], object]) -> object:
        """Run ``fn(world)`` under the lock with the World at "now" (e.g. to place a robot)."""
        with self.lock:
            self._advance()
            return fn(self.world)

    def _port(self, robot_id: int) -> RobotPort:
        try:
            return self.ports[robot_id]
        except KeyError:
            known = ", ".join(map(str, self.ports)) or "none (not started)"
            raise KeyError(f"no emulated robot {robot_id} (robots: {known})") from None


def _pause(stop: threading.Event, seconds: float) -> None:
    """Wait ``seconds`` of link time: a short one slept (a timed wait on an Event costs twice
    the CPU of a sleep), a long one (a stall) on ``stop`` so a shutdown cuts it short."""
    if seconds < SLEEP_UNDER_S:
        time.sleep(seconds)
    else:
        stop.wait(seconds)
