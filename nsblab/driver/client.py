r"""The Khepera II client: one method per protocol command, over a ``Link``.

Each exchange flushes stale input, writes one request and waits up to ``timeout_s`` for a line
that parses as the reply to that very command; anything else (silence, a corrupted line, another
letter, an error reply) fails the attempt, and the request is sent again up to ``retries`` more
times. A reply that does not parse is never taken for a good one. Counters record every attempt
(sent, retried, confirmed, failed, timeouts, rejected lines) and the round-trip time.

When an exchange exhausts its retries or the port fails, the link is reported down and a
background thread reopens it with exponential backoff, each time trying to deliver a stop
(``D,0,0``): the firmware has no watchdog and keeps its last speed, so the first thing a robot
hears after losing its link is a stop. Commands given while the link is down fail at once.

A reboot is noticed from the firmware's banner line (it begins ``ROM of minirobot KHEPERA``) or
from position counters that jump back to about zero faster than the wheels can turn, and
reported.

A reply must end with ``\r\n``: a line whose ``\r`` was corrupted is rejected even if its
letter survived. Limitations of the protocol: replies carry no checksum, so a corrupted *digit*
inside a numeric reply still parses (only the letter, separators, field count and ranges are
checkable); and they carry no sequence number, so a reply that arrives after its attempt timed
out may confirm the next attempt of the same letter (harmless for D: the robot executes the
requests in order, and every one it executes is one the driver sent).

Where a bad digit matters — the odometry of ``H`` — a reading is checked against how far the
wheels could have turned since the last one, at the robot's physical limit v_phys:

    |Δcounts| ≤ v_phys (Δt + timeout_s) / encoder_m_per_pulse + slack    (per wheel, 32-bit wrap)

(Δt between the two replies' arrival; ``timeout_s`` bounds how much earlier than its arrival the
firmware can have sampled a reply). A reading beyond it is rejected, counted
(``odometry_rejected``) and read again once: the second reading is taken if it fits the last good
one, or agrees with the rejected one (then the counters really moved, e.g. a ``G`` from another
client); otherwise the read fails with ``OdometryError``.
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, NoReturn

from nsblab.config.schema import Lab, Robot
from nsblab.driver.link import DEFAULT_BAUD, Link, LinkError, LinkIOError
from nsblab.errors import UserError
from nsblab.khepera import protocol
from nsblab.khepera.units import speed_to_units, units_to_speed, wrap_int32

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.2  # public clients wait 100–300 ms for a reply
DEFAULT_RETRIES = 3
RTT_WINDOW = 1000  # round trips kept for the median and p99
LED_ACTIONS = {"off": 0, "on": 1, "toggle": 2}
_SPEED_EPS = 1e-9  # m/s; absorbs float error at a limit given exactly
_COUNTER_SLACK = 50  # pulses of jitter tolerated by the tests on counters (reboot, jumps)
_Counters = tuple[int, int, float]  # an H reading: left, right (pulses) and time.monotonic()


# --- errors ---------------------------------------------------------------------------------


class DriverError(Exception):
    """Something went wrong talking to one robot; the message names the robot and its URL."""

    def __init__(self, name: str, url: str, what: str) -> None:
        super().__init__(f"{name} at {url}: {what}")
        self.name, self.url, self.what = name, url, what


class NotAKheperaError(DriverError, UserError):
    """The port opened but nothing on it answers ``B`` with a valid ``b`` reply."""


class SpeedOutOfRangeError(DriverError, UserError, ValueError):
    """A wheel speed outside the robot's wheel limits (or not a finite number)."""


class CommandFailedError(DriverError):
    """No valid reply after all retries, or the port failed during the exchange."""


class LinkDownError(CommandFailedError):
    """The link is down (being reopened in the background); the command was not sent."""


class OdometryError(CommandFailedError):
    """Two ``H`` readings in a row jumped further than the wheels can turn; neither was kept."""


# --- statistics -----------------------------------------------------------------------------


class RttWindow:
    """The last round-trip times (s) with their median and 99th percentile (nearest rank)."""

    def __init__(self, size: int = RTT_WINDOW) -> None:
        self._values: deque[float] = deque(maxlen=size)
        # Kept sorted as values come and go: a full sort per new value (every exchange, read
        # back by the state and the poll check) cost ~0.1 ms a time, a fifth of the driver.
        self._ordered: list[float] = []
        self.last: float | None = None

    def add(self, rtt_s: float) -> None:
        if len(self._values) == self._values.maxlen:
            oldest = self._values[0]
            del self._ordered[bisect.bisect_left(self._ordered, oldest)]
        self._values.append(rtt_s)
        bisect.insort(self._ordered, rtt_s)
        self.last = rtt_s

    def quantile(self, q: float) -> float | None:
        """Nearest-rank quantile: the smallest value with at least q·n values at or below it."""
        ordered = self._ordered
        if not ordered:
            return None
        return ordered[max(0, math.ceil(q * len(ordered)) - 1)]


@dataclass
class LinkStats:
    """Counters of one robot's link since the client was made."""

    sent: int = 0  # request lines written, retries included
    confirmed: int = 0  # exchanges that got a valid reply
    retried: int = 0  # attempts after the first of an exchange
    failed: int = 0  # exchanges that got no valid reply (or found the link down)
    timeouts: int = 0  # attempts that saw no line before the deadline
    rejected: int = 0  # reply lines that did not parse as the expected reply
    stale_bytes: int = 0  # bytes found waiting before a request and discarded
    downs: int = 0
    reopens: int = 0
    stop_attempts: int = 0  # stops tried while the link was down
    stops_delivered: int = 0  # … of which confirmed (each one brings the link back up)
    reboots: int = 0
    odometry_rejected: int = 0  # H readings that jumped further than the wheels can turn
    rtt_last_s: float | None = None
    rtt_median_s: float | None = None
    rtt_p99_s: float | None = None


@dataclass(frozen=True)
class Event:
    t: float  # time.monotonic() of the event
    kind: str  # link_down, link_up, stop_undelivered, reboot
    detail: str


@dataclass(frozen=True)
class KheperaState:
    """A snapshot for the monitor: link, counters and the last speed the robot confirmed."""

    robot_id: int
    url: str
    up: bool
    down_reason: str
    version: tuple[str, str] | None
    last_speed_units: tuple[int, int] | None
    stats: LinkStats
    events: tuple[Event, ...] = field(default=())


# --- the client -----------------------------------------------------------------------------


class Khepera:
    """One robot over one link. Thread-safe: exchanges are serialised by a per-robot lock."""

    def __init__(
        self,
        robot: Robot,
        url: str | None = None,
        *,
        name: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        baud: int = DEFAULT_BAUD,
        down_after_failures: int = 1,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 1.0,
        on_event: Callable[[Event], None] | None = None,
        history: int = 0,
    ) -> None:
        self.robot = robot
        self.name = name or f"robot {robot.id}"
        self.timeout_s = timeout_s
        self.retries = retries
        self.down_after_failures = down_after_failures
        self.link = Link(
            url or robot.link,
            name=self.name,
            baud=baud,
            write_timeout_s=max(timeout_s, 0.1),
            backoff_initial_s=backoff_initial_s,
            backoff_max_s=backoff_max_s,
        )
        self.on_event = on_event
        self.version_info: tuple[str, str] | None = None
        self.last_speed_units: tuple[int, int] | None = None
        # (request, accepted reply line) of the last ``history`` exchanges (0: none kept).
        self.history: deque[tuple[bytes, bytes]] = deque(maxlen=history)
        self._stats = LinkStats()
        self._rtt = RttWindow()
        self._events: deque[Event] = deque(maxlen=256)
        self._lock = threading.RLock()
        self._stats_lock = threading.Lock()
        self._closing = threading.Event()
        self._recovery: threading.Thread | None = None
        self._recovering = False  # guarded by _lock: set while a recovery thread owns the link
        self._consecutive_failures = 0
        self._counters: _Counters | None = None  # last H reading kept, and its time

    @property
    def url(self) -> str:
        return self.link.url

    @property
    def up(self) -> bool:
        return self.link.up

    # --- connection -----------------------------------------------------------------------

    def connect(self) -> tuple[str, str]:
        """Open the port and check that a Khepera answers ``B``; returns (bios, protocol)."""
        with self._lock:
            self._closing.clear()
            self.link.open()  # PortOpenError names robot and URL
            request = protocol.encode_request("B")
            heard: bytes | None = None
            try:
                for _ in range(1 + self.retries):
                    outcome = self._attempt(request, "B", after_connect=False)
                    if outcome.accepted:
                        self.version_info = outcome.value
                        self.link.mark_up()
                        return self.version_info
                    heard = outcome.line or heard
            except LinkIOError as exc:
                self.link.close()
                raise NotAKheperaError(self.name, self.url, f"not a Khepera: {exc.what}") from exc
            self.link.close()
            what = f"last line received {heard!r}" if heard is not None else "nothing received"
            raise NotAKheperaError(
                self.name,
                self.url,
                f"not a Khepera: no valid 'b' reply to B in {1 + self.retries} tries ({what})",
            )

    def close(self, stop: bool = True) -> None:
        """Stop the robot (best effort, one last reopen if the link is down) and release it."""
        self._closing.set()
        if self._recovery is not None:
            self._recovery.join()
            self._recovery = None
        with self._lock:
            if stop and self.link.up:
                try:
                    self._exchange_locked("D", (0, 0), self.retries)
                except CommandFailedError as exc:
                    log.warning("stop at close failed: %s", exc)
            elif stop and self.link.opens:
                self._try_stop_after_reopen()
            self.link.close()

    def __enter__(self) -> Khepera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- commands -------------------------------------------------------------------------

    def set_speed(self, left_m_s: float, right_m_s: float) -> tuple[int, int]:
        """Set the rim speeds (m/s); returns the speed units (pulses / 10 ms) the robot took."""
        units = self.speed_units(left_m_s, right_m_s)
        self.set_speed_units(*units)
        return units

    def set_speed_units(self, left: int, right: int) -> None:
        """Set the wheel speeds in firmware units (pulses / 10 ms, −127..127), with ``D``."""
        self._exchange("D", left, right)

    def stop(self) -> None:
        self._exchange("D", 0, 0)

    def speed_units(self, left_m_s: float, right_m_s: float) -> tuple[int, int]:
        """Rim speeds → D arguments; rejects speeds outside the robot's wheel limits.

        One unit is ``speed_unit_m_s`` (8 mm/s): u = round(v / unit), pulled toward zero where
        the nearest unit would pass the limit, so |u · unit| never exceeds the limit asked for.
        """
        lo, hi = self.robot.wheel_speed_min_m_s, self.robot.wheel_speed_max_m_s
        for side, v in (("left", left_m_s), ("right", right_m_s)):
            if not (math.isfinite(v) and lo - _SPEED_EPS <= v <= hi + _SPEED_EPS):
                raise SpeedOutOfRangeError(
                    self.name,
                    self.url,
                    f"{side} wheel speed {v!r} m/s is outside the wheel limits [{lo}, {hi}] m/s",
                )
        return speed_to_units(left_m_s, self.robot), speed_to_units(right_m_s, self.robot)

    def read_speed(self) -> tuple[float, float]:
        """Current wheel speeds at the rim (m/s), from ``E``."""
        left, right = self._exchange("E")
        return units_to_speed(left, self.robot), units_to_speed(right, self.robot)

    def read_position(self) -> tuple[int, int]:
        """The two position counters (pulses, signed 32-bit), from ``H``.

        A reading that jumps further than the wheels can turn is rejected and read again once
        (see the module notes); ``OdometryError`` if the second one does not settle it.
        """
        self._require_up()  # as _exchange: fail fast rather than wait for a recovery
        with self._lock:  # the re-read follows its rejected reading directly
            first = self._read_counters()
            if self._counters_plausible(first):
                return self._keep_counters(first)
            self._count("odometry_rejected")
            second = self._read_counters()
            if self._counters_plausible(second) or _within_reach(first, second, self._reach):
                return self._keep_counters(second)
            self._count("odometry_rejected")
        raise OdometryError(
            self.name,
            self.url,
            f"position counters {first[:2]} then {second[:2]} jump further than the wheels can"
            f" turn from {self._counters[:2] if self._counters else None}",
        )

    def read_byte(self, address: int) -> int:
        """The byte (0..255) at ``address`` (0..255) of the extension bus, with ``R``."""
        return self._exchange("R", address)[0]

    def write_byte(self, address: int, value: int) -> None:
        """Write ``value`` at ``address`` on the extension bus (both 0..255): ``W,value,addr``."""
        self._exchange("W", value, address)

    def set_position(self, left: int, right: int) -> None:
        """Set the two position counters (pulses), with ``G``."""
        self._exchange("G", left, right)
        self._counters = (left, right, time.monotonic())

    def move_to(self, left: int, right: int) -> None:
        """Drive each wheel to an absolute counter value (pulses) with the ``J`` profile (``C``)."""
        self._exchange("C", left, right)

    def proximity(self) -> tuple[int, ...]:
        """The 8 infrared proximity values, 0..1023, larger = closer (``N``)."""
        return self._exchange("N")

    def ambient(self) -> tuple[int, ...]:
        """The 8 ambient-light values, 0..1023, smaller = brighter (``O``)."""
        return self._exchange("O")

    def adc(self, channel: int) -> int:
        """A/D channel 0–5, 10-bit (0..1023 ↔ 0..4.096 V), with ``I``."""
        return self._exchange("I", channel)[0]

    def version(self) -> tuple[str, str]:
        """(bios, protocol) version strings, from ``B``."""
        self.version_info = self._exchange("B")
        return self.version_info

    def led(self, n: int, action: str | int) -> None:
        """LED n (0 or 1): ``off``, ``on`` or ``toggle`` (``L``).

        A toggle is not repeated when its reply is lost: the robot may have toggled already.
        """
        code = LED_ACTIONS[action] if isinstance(action, str) else action
        self._exchange("L", n, code, retries=0 if code == 2 else None)

    def raw(self, line: str) -> bytes | None:
        """Send one raw line (``\\r`` appended) and return the first line heard, or None."""
        self._require_up()
        with self._lock:
            self._require_up()
            try:
                self.link.flush_input()
                self.link.write(line.encode("ascii", "replace") + b"\r")
                return self.link.read_line(time.monotonic() + self.timeout_s)
            except LinkIOError as exc:
                self._go_down(exc.what)
                raise CommandFailedError(self.name, self.url, exc.what) from exc

    # --- state ----------------------------------------------------------------------------

    def stats(self) -> LinkStats:
        with self._stats_lock:
            return replace(
                self._stats,
                rtt_last_s=self._rtt.last,
                rtt_median_s=self._rtt.quantile(0.5),
                rtt_p99_s=self._rtt.quantile(0.99),
            )

    def events(self) -> tuple[Event, ...]:
        with self._stats_lock:
            return tuple(self._events)

    def state(self) -> KheperaState:
        return KheperaState(
            robot_id=self.robot.id,
            url=self.url,
            up=self.up,
            down_reason=self.link.down_reason,
            version=self.version_info,
            last_speed_units=self.last_speed_units,
            stats=self.stats(),
            events=self.events(),
        )

    # --- exchanges ------------------------------------------------------------------------

    def _exchange(self, cmd: str, *args: int, retries: int | None = None) -> Any:
        self._require_up()  # fail fast rather than wait for a recovery attempt holding the lock
        with self._lock:
            return self._exchange_locked(cmd, args, self.retries if retries is None else retries)

    def _exchange_locked(self, cmd: str, args: tuple[int, ...], retries: int) -> Any:
        """Send until a valid reply comes (1 + retries attempts); its parsed value."""
        self._require_up()
        request = protocol.encode_request(cmd, *args)
        for attempt in range(1 + retries):
            if attempt:
                self._count("retried")
            try:
                outcome = self._attempt(request, cmd, after_connect=True)
            except LinkIOError as exc:
                self._count("failed")
                self._go_down(exc.what)
                raise CommandFailedError(self.name, self.url, exc.what) from exc
            if outcome.accepted:
                self._consecutive_failures = 0
                if cmd == "D":
                    self.last_speed_units = (args[0], args[1])
                return outcome.value
        self._failed(request, 1 + retries)

    def _attempt(self, request: bytes, cmd: str, *, after_connect: bool) -> _Outcome:
        """Write once and read lines until one answers ``cmd``, a wrong one comes or time is up.

        Raises LinkIOError when the port fails. A banner heard after connecting is a reboot.
        """
        stale = self.link.flush_input()
        if stale:
            self._count("stale_bytes", len(stale))
            if after_connect and any(map(protocol.is_reboot_banner, stale.splitlines())):
                self._reboot("banner before a request")
        t0 = time.monotonic()
        self.link.write(request)
        self._count("sent")
        deadline = t0 + self.timeout_s
        while (line := self.link.read_line(deadline)) is not None:
            if line in (b"\n", b"\r\n"):
                continue  # an idle line end
            if protocol.is_reboot_banner(line):
                if after_connect:
                    self._reboot("banner")
                continue
            try:
                value = _parse(cmd, line)
            except protocol.ProtocolError:
                self._count("rejected")
                return _Outcome(line=line)
            rtt = time.monotonic() - t0
            with self._stats_lock:
                self._stats.confirmed += 1
                self._rtt.add(rtt)
            self.history.append((request, line))
            return _Outcome(line=line, value=value, accepted=True)
        self._count("timeouts")
        return _Outcome()

    def _failed(self, request: bytes, tries: int) -> NoReturn:
        """Count a failed exchange, maybe report the link down, and raise."""
        self._count("failed")
        self._consecutive_failures += 1
        what = f"no valid reply to {request!r} after {tries} tries"
        if self._consecutive_failures >= self.down_after_failures:
            self._go_down(what)
        raise CommandFailedError(self.name, self.url, what)

    def _require_up(self) -> None:
        if not self.link.up:
            self._count("failed")
            raise LinkDownError(self.name, self.url, f"link down ({self.link.down_reason})")

    def _count(self, name: str, n: int = 1) -> None:
        with self._stats_lock:
            setattr(self._stats, name, getattr(self._stats, name) + n)

    # --- down, recovery, reboot -----------------------------------------------------------

    def _go_down(self, reason: str) -> None:
        self.link.mark_down(reason)
        self._consecutive_failures = 0
        self._count("downs")
        self._event("link_down", reason)
        if not self._closing.is_set() and not self._recovering:
            self._recovering = True
            self._recovery = threading.Thread(
                target=self._recover, name=f"khepera-{self.robot.id}-recovery", daemon=True
            )
            self._recovery.start()

    def _recover(self) -> None:
        """Reopen with backoff and deliver a stop, until one is confirmed or we close."""
        try:
            while not self._closing.wait(self.link.seconds_to_reopen()):
                with self._lock:
                    if self.link.up or self._try_stop_after_reopen():
                        return
        finally:
            with self._lock:
                self._recovering = False

    def _try_stop_after_reopen(self) -> bool:
        self._count("stop_attempts")
        try:
            self.link.open()
            self._count("reopens")
            request = protocol.encode_request("D", 0, 0)
            for _ in range(1 + self.retries):
                if self._attempt(request, "D", after_connect=True).accepted:
                    self.link.mark_up()
                    self.last_speed_units = (0, 0)
                    self._count("stops_delivered")
                    self._event("link_up", "stop delivered")
                    return True
            reason = "stop not delivered: no valid reply to D,0,0"
        except LinkError as exc:
            reason = f"stop not delivered: {exc.what}"
        self.link.mark_down(reason)
        self._event("stop_undelivered", reason)
        return False

    def _read_counters(self) -> _Counters:
        left, right = self._exchange("H")
        return left, right, time.monotonic()

    def _reach(self, elapsed_s: float) -> float:
        """Pulses a wheel can turn at the physical limit in ``elapsed_s`` (+ timing, slack)."""
        pulses_per_s = self.robot.wheel_speed_physical_max_m_s / self.robot.encoder_m_per_pulse
        return pulses_per_s * (max(elapsed_s, 0.0) + self.timeout_s) + _COUNTER_SLACK

    def _counters_plausible(self, reading: _Counters) -> bool:
        """Whether a reading follows the last kept one: within reach, or a reboot's zeroes.

        Counters back near zero further than the wheels can turn are a reboot, reported here.
        """
        previous = self._counters
        if previous is None or _within_reach(previous, reading, self._reach):
            return True
        bound = self._reach(reading[2] - previous[2])
        if max(abs(reading[0]), abs(reading[1])) <= bound:
            self._reboot(f"counters jumped from {previous[:2]} to {reading[:2]}")
            return True
        return False

    def _keep_counters(self, reading: _Counters) -> tuple[int, int]:
        self._counters = reading
        return reading[0], reading[1]

    def _reboot(self, detail: str) -> None:
        self._count("reboots")
        self.last_speed_units = (0, 0)  # a rebooted firmware starts with its wheels stopped
        self._counters = None  # zeroed counters are expected now, not a second reboot
        self._event("reboot", detail)

    def _event(self, kind: str, detail: str) -> None:
        event = Event(time.monotonic(), kind, detail)
        with self._stats_lock:
            self._events.append(event)
        level = logging.INFO if kind == "link_up" else logging.WARNING
        log.log(
            level,
            "%s at %s: %s (%s)",
            self.name,
            self.url,
            kind,
            detail,
            extra={"fields": {"event": kind, "robot": self.robot.id, "url": self.url}},
        )
        if self.on_event is not None:
            self.on_event(event)


# --- the team -------------------------------------------------------------------------------


class Team:
    """The Khepera clients of a lab, driven concurrently: one thread per robot in a pool.

    A round of speed commands costs one round trip of the slowest robot, not the sum of all.
    ``urls`` overrides robots' configured links (e.g. the emulator's ptys), ``robot_ids``
    selects a subset, other keywords go to each :class:`Khepera`.
    """

    def __init__(
        self,
        lab: Lab,
        *,
        urls: Mapping[int, str] | None = None,
        robot_ids: Iterable[int] | None = None,
        **client_options: Any,
    ) -> None:
        ids = list(robot_ids) if robot_ids is not None else [r.id for r in lab.robots]
        urls = urls or {}
        self.clients: dict[int, Khepera] = {
            i: Khepera(lab.robot(i), urls.get(i), **client_options) for i in ids
        }
        self._pool = ThreadPoolExecutor(
            max_workers=max(1, len(self.clients)), thread_name_prefix="khepera"
        )

    def connect(self) -> dict[int, tuple[str, str]]:
        """Connect every robot (concurrently); on any failure close all and raise.

        The error lists every robot that failed, each with its URL and reason.
        """
        results = self._map(lambda c: c.connect(), self.clients)
        failures = [r for r in results.values() if isinstance(r, Exception)]
        if failures:
            self.close()
            if len(failures) == 1:
                raise failures[0]
            raise TeamConnectError("; ".join(map(str, failures)))
        return results

    def send_round(self, commands: Mapping[int, tuple[float, float]]) -> dict[int, bool]:
        """Send (left, right) rim speeds (m/s) to each robot at once; True where confirmed.

        Every speed is checked against its robot's limits before anything is sent, so an
        out-of-range request raises :class:`SpeedOutOfRangeError` without a partial round.
        """
        units = {i: self.clients[i].speed_units(*lr) for i, lr in commands.items()}
        results = self._map(lambda c: c.set_speed_units(*units[c.robot.id]), units)
        return {i: not isinstance(r, Exception) for i, r in results.items()}

    def stop_all(self) -> dict[int, bool]:
        """Send D,0,0 to every robot at once; True where confirmed (down ones keep trying)."""
        results = self._map(lambda c: c.stop(), self.clients)
        return {i: not isinstance(r, Exception) for i, r in results.items()}

    def states(self) -> dict[int, KheperaState]:
        return {i: c.state() for i, c in self.clients.items()}

    def close(self) -> None:
        """Stop every robot and release every port."""
        self._map(lambda c: c.close(), self.clients)
        self._pool.shutdown(wait=True)

    def __enter__(self) -> Team:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _map(self, call: Callable[[Khepera], Any], ids: Iterable[int]) -> dict[int, Any]:
        """Run ``call`` on the given robots concurrently: result or DriverError per robot."""
        futures = {i: self._pool.submit(_catch, call, self.clients[i]) for i in ids}
        return {i: f.result() for i, f in futures.items()}


class TeamConnectError(UserError):
    """Several robots failed to connect; the message names each with its URL."""


def _catch(call: Callable[[Khepera], Any], client: Khepera) -> Any:
    try:
        return call(client)
    except (DriverError, LinkError) as exc:
        return exc


@dataclass(frozen=True)
class _Outcome:
    """One attempt: the line heard (None: silence) and, when accepted, its parsed value."""

    line: bytes | None = None
    value: Any = None
    accepted: bool = False


def _within_reach(earlier: _Counters, later: _Counters, reach: Callable[[float], float]) -> bool:
    """Whether both wheels moved no further than ``reach(Δt)`` pulses (32-bit wrap-around)."""
    bound = reach(later[2] - earlier[2])
    return all(abs(wrap_int32(later[k] - earlier[k])) <= bound for k in range(2))


def _parse(cmd: str, line: bytes) -> Any:
    """The reply's value; insists on the ``\\r\\n`` framing, so a corrupted end is rejected."""
    if not line.endswith(protocol.REPLY_END):
        raise protocol.ReplyError(f"reply to {cmd!r} does not end with \\r\\n", line)
    return protocol.parse_version_reply(line) if cmd == "B" else protocol.parse_reply(cmd, line)
