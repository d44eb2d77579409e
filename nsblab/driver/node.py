"""The driver node: owns robots' serial links and turns wheel commands into ``D,l,r``.

Actuation is time-triggered: a command carrying ``apply_at`` (Unix s) is held by its robot's
worker thread and written at that instant, so the writes land on the camera's grid and the
pipeline's own variation stays inside the controller's delay L. Held commands wait in a short
queue sorted by instant (with L longer than a period, command k+1 arrives before k is due); a
newer command supersedes held ones due at or after its own instant. A command that arrives
after its instant is written at once and counted ``late``; one superseded, overdue by more than
the timeout, or beyond ``HOLD_LIMIT_S`` (the clocks are out of step) is never written and
counted ``expired``. A command without ``apply_at`` is written at once, as before.

In the spare time between instants the worker polls odometry (``H``) or proximity (``N``), one of
them a period (each every second period: only the monitor and the records read them, and every
exchange costs CPU on both ends of the link), only when the poll can finish before the next
instant. A robot is stopped — and held stopped until a
fresh command arrives — when no command has taken effect for ``command_timeout_periods``
periods after the newest one's instant; every robot is stopped at once on e-stop (latched
until reset; held commands are dropped) and on shutdown, never waiting for an instant. A robot
that cannot be reached is retried in the background; the others carry on.

The worker threads run at SCHED_FIFO ``WORKER_FIFO`` when the OS permits (the driver process
itself is raised by ``nsblab node``, see docs/deployment.md), so a busy machine does not delay
the writes.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass

from nsblab.bus.messages import (
    EStop,
    LastCommand,
    MessageError,
    Odometry,
    RobotState,
    WheelCommand,
)
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab, Robot
from nsblab.driver.client import DriverError, Khepera
from nsblab.driver.link import LinkError
from nsblab.lifecycle import thread_fifo
from nsblab.logs import event

log = logging.getLogger("nsblab.driver")

CONNECT_RETRY_S = (0.2, 2.0)  # backoff of a robot that cannot be connected: first, max
PATH_POLL_S = 0.05  # how often a link path that does not exist yet is looked for
MAX_HELD = 8  # held commands per robot; L of a few periods needs at most ⌈L/T⌉ + 1
HOLD_LIMIT_S = 2.0  # an instant further ahead than this means the clocks disagree
POLL_MARGIN_S = 0.002  # a poll must end this long before the next instant
WORKER_FIFO = 20  # real-time priority of the worker threads, above the process's own


@dataclass(frozen=True)
class Held:
    """A command waiting for its instant."""

    command: WheelCommand
    received: float  # time.time() when it reached the driver
    due: float  # time.monotonic() of its instant (of its arrival without apply_at)
    late: bool  # it reached the driver after its instant


class RobotWorker:
    """One robot: held commands, command watchdog, e-stop, sensor polling, state."""

    def __init__(
        self, robot: Robot, period_s: float, timeout_periods: int, publish, url: str | None = None
    ) -> None:
        self.robot = robot
        self.period_s = period_s
        self.timeout_s = timeout_periods * period_s
        self.publish = publish
        self.client = Khepera(robot, url, name=f"robot {robot.id}")
        self._wake = threading.Condition()
        self._held: list[Held] = []  # sorted by due
        self._estop = False
        self._estop_news = False  # an e-stop change the worker has not acted on yet
        self._stopping = False
        self._last_due: float | None = None  # instant of the newest command written
        self._held_reason = "waiting for the first command"
        self._last_written: LastCommand | None = None
        self._odometry: Odometry | None = None
        self._ir: list[int] | None = None
        self._poll_turn = 0
        self._next_poll = 0.0  # time.monotonic() from which the next poll may run
        self._next_state = 0.0  # time.monotonic() of the next periodic state message
        self._refused_ahead = False
        self.clamped = 0
        self.written = 0
        self.late = 0
        self.expired = 0
        self.realtime = False
        self._thread = threading.Thread(target=self._run, name=f"robot-{robot.id}", daemon=True)

    # --- inputs (from Zenoh callback threads) -----------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def submit(self, command: WheelCommand) -> None:
        """Hold ``command`` until its instant; it supersedes held ones due at or after it."""
        received, now = time.time(), time.monotonic()
        apply_at = command.apply_at
        due = now if apply_at is None else now + (apply_at - received)
        held = Held(command, received, due, late=apply_at is not None and received > apply_at)
        with self._wake:
            if self._estop or self._stopping:
                return  # refused while latched: nothing from now may run after the reset
            if due - now > HOLD_LIMIT_S:
                self.expired += 1
                self._warn_far_ahead(due - now)
                return
            kept = [h for h in self._held if h.due < due]
            self.expired += len(self._held) - len(kept)
            kept.append(held)
            if len(kept) > MAX_HELD:
                self.expired += len(kept) - MAX_HELD
                kept = kept[-MAX_HELD:]
            self._held = kept
            self._wake.notify()

    def set_estop(self, engaged: bool) -> None:
        with self._wake:
            self._estop = engaged
            self._estop_news = True
            self._held = []  # a command from before the e-stop must never run after it
            self._wake.notify()

    def shutdown(self, timeout_s: float = 3.0) -> None:
        """Stop the robot and release its link; the thread ends after the stop."""
        with self._wake:
            self._stopping = True
            self._held = []
            self._wake.notify()
        self._thread.join(timeout_s)

    def _warn_far_ahead(self, ahead_s: float) -> None:
        if not self._refused_ahead:
            self._refused_ahead = True
            event(
                log,
                f"command instant {ahead_s:.1f} s ahead: clocks out of step?",
                logging.WARNING,
                robot=self.robot.id,
            )

    # --- the worker -------------------------------------------------------------------------

    def _run(self) -> None:
        """Connect, then serve commands until shutdown; the robot is stopped however it ends."""
        self.realtime = thread_fifo(WORKER_FIFO)
        try:
            self._connect_until_up()
            while not self._cycle():
                pass
        finally:
            self.client.close(stop=True)
            self._held_reason = "driver shut down"
            self._publish_state()

    def _cycle(self) -> bool:
        """One wake-up: e-stop, a due command or watchdog, spare-time polling, state; True to end.

        An unexpected error (a bug) is logged and answered with a stop, never left to end the
        thread with the robot still driving.
        """
        with self._wake:
            if not (self._stopping or self._estop_news or self._head_due()):
                self._wake.wait(self._wait_s())
            due = self._pop_due()
            estop, stopping = self._estop, self._stopping
            self._estop_news = False
        if stopping:
            return True
        try:
            wrote = False
            if estop:
                self._hold_stopped("e-stop")
            elif due is not None:
                wrote = self._apply(due)
            elif self._timed_out():
                self._hold_stopped("command timeout")
            if time.monotonic() >= self._next_poll:
                if self._has_spare_time():
                    self._poll_sensors()
                self._next_poll = time.monotonic() + self.period_s  # polled or not: next period
            if time.monotonic() >= self._next_state or wrote:
                self._publish_state()
                self._next_state = time.monotonic() + self.period_s
        except Exception:
            log.exception("robot %s: worker error; stopping the robot", self.robot.id)
            self._held_reason = ""
            self._hold_stopped("driver error")
        return False

    def _head_due(self) -> bool:
        return bool(self._held) and self._held[0].due <= time.monotonic()

    def _pop_due(self) -> Held | None:
        """The newest of the commands whose instant has come (under the lock); older ones are
        superseded by it and count as expired."""
        now = time.monotonic()
        due = [h for h in self._held if h.due <= now]
        if not due:
            return None
        self._held = self._held[len(due) :]
        self.expired += len(due) - 1
        return due[-1]

    def _wait_s(self) -> float:
        """Until the next instant, the command timeout, a poll or a state message, whichever
        comes first (under the lock)."""
        now = time.monotonic()
        until = [self._next_state, max(self._next_poll, now + 0.001)]
        if self._held:
            until.append(self._held[0].due)
        if self._last_due is not None and not self._held_reason:
            until.append(self._last_due + self.timeout_s)
        return max(0.0, min(until) - now)

    def _connect_until_up(self) -> None:
        delay = CONNECT_RETRY_S[0]
        while True:
            with self._wake:
                if self._stopping:
                    return
            try:
                version = self.client.connect()
                event(
                    log,
                    "robot connected",
                    robot=self.robot.id,
                    url=self.client.url,
                    version=",".join(version),
                )
                self._try(self.client.stop)  # the firmware keeps its last speed: start stopped
                return
            except (DriverError, LinkError) as exc:
                event(
                    log,
                    "robot not reachable",
                    logging.WARNING,
                    robot=self.robot.id,
                    error=str(exc),
                    retry_in_s=delay,
                )
                self._publish_state(up=False)
                self._wait_to_retry(delay)
                delay = min(delay * 2, CONNECT_RETRY_S[1])

    def _wait_to_retry(self, delay: float) -> None:
        """Wait out a failed connect's backoff, or until we stop. A link path not made yet (an
        emulator or rfcomm still starting) is tried as soon as it appears."""
        url = self.client.url
        missing = "://" not in url and not os.path.exists(url)
        deadline = time.monotonic() + delay
        with self._wake:
            while not self._stopping:
                left = deadline - time.monotonic()
                if left <= 0 or (missing and os.path.exists(url)):
                    return
                self._wake.wait(min(left, PATH_POLL_S) if missing else left)

    def _apply(self, held: Held) -> bool:
        """Write a due command; True if written. One overdue beyond the timeout is dropped: the
        robot would already have been stopped by then."""
        if time.monotonic() - held.due > self.timeout_s:
            with self._wake:
                self.expired += 1
            return False
        command = held.command
        left, right = self._within_limits(command.left, command.right)
        written = time.time()
        if self._try(lambda: self.client.set_speed(left, right)):
            self.written += 1
            self.late += held.late
            self._last_written = LastCommand(
                seq=command.seq,
                left=left,
                right=right,
                stamp=written,
                apply_at=command.apply_at,
                sent=command.stamp,
                received=held.received,
                acked_s=time.time() - written,
            )
        self._last_due = held.due
        self._held_reason = ""
        return True

    def _within_limits(self, left: float, right: float) -> tuple[float, float]:
        lo, hi = self.robot.wheel_speed_min_m_s, self.robot.wheel_speed_max_m_s
        clamped = (min(max(left, lo), hi), min(max(right, lo), hi))
        if clamped != (left, right):
            self.clamped += 1
            if self.clamped == 1:
                event(
                    log,
                    "command beyond the wheel limits clamped",
                    logging.WARNING,
                    robot=self.robot.id,
                    left=left,
                    right=right,
                )
        return clamped

    def _timed_out(self) -> bool:
        """No command has taken effect for the timeout since the newest one's instant."""
        return (
            not self._held_reason
            and self._last_due is not None
            and time.monotonic() - self._last_due > self.timeout_s
        )

    def _hold_stopped(self, reason: str) -> None:
        if self._held_reason == reason:
            return
        if self._try(self.client.stop):
            self._last_written = LastCommand(
                seq=self._last_written.seq if self._last_written else 0,
                left=0.0,
                right=0.0,
                stamp=time.time(),
            )
        self._held_reason = reason
        event(log, "robot stopped", logging.WARNING, robot=self.robot.id, reason=reason)

    def _has_spare_time(self) -> bool:
        """Poll only when the poll can end before the next instant (the head of the queue, or
        one period after the last one while driving)."""
        if not self.client.up:
            return False
        with self._wake:
            head = self._held[0].due if self._held else None
        if head is None and self._last_due is not None and not self._held_reason:
            head = self._last_due + self.period_s
        if head is None:
            return True
        stats = self.client.stats()
        rtt = max(3 * (stats.rtt_median_s or 0.005), stats.rtt_p99_s or 0.0)
        return time.monotonic() + rtt + POLL_MARGIN_S < head

    def _poll_sensors(self) -> None:
        self._poll_turn ^= 1
        if self._poll_turn:
            counters = self._try(self.client.read_position)
            if counters:
                self._odometry = Odometry(left=counters[0], right=counters[1])
        else:
            ir = self._try(self.client.proximity)
            if ir:
                self._ir = list(ir)

    def _try(self, call):
        """Run one exchange; a failed one is counted by the client and logged here, never raised."""
        try:
            return call() or True
        except (DriverError, LinkError) as exc:
            log.debug("robot %s: %s", self.robot.id, exc)
            return None

    def _publish_state(self, up: bool | None = None) -> None:
        """Publish the robot's state; a bus failure is logged, never fatal to the worker."""
        try:
            self._put_state(up)
        except Exception as exc:
            log.debug("robot %s: state not published: %s", self.robot.id, exc)

    def _put_state(self, up: bool | None) -> None:
        stats = self.client.stats()
        self.publish(
            self.robot.id,
            RobotState(
                robot=self.robot.id,
                stamp=time.time(),
                link="up" if (self.client.up if up is None else up) else "down",
                rtt_s=stats.rtt_last_s,
                retries=stats.retried,
                failures=stats.failed,
                odometry=self._odometry,
                ir=self._ir,
                last_command=self._last_written,
                stopped=self._held_reason,
                written=self.written,
                late=self.late,
                expired=self.expired,
            ),
        )


class DriverNode:
    """The driver process: the workers of its robots, wired to the bus."""

    def __init__(
        self,
        lab: Lab,
        bus: Bus,
        robot_ids: list[int] | None = None,
        urls: dict[int, str] | None = None,
    ) -> None:
        self.lab = lab
        self.bus = bus
        ids = robot_ids or [r.id for r in lab.robots]
        urls = urls or {}
        timeout = lab.controller.command_timeout_periods
        self._publishers = {i: bus.publisher(bus.keys.state(i), RobotState) for i in ids}
        self.workers = {
            i: RobotWorker(lab.robot(i), lab.period_s, timeout, self._publish, urls.get(i))
            for i in ids
        }

    def start(self) -> None:
        for worker in self.workers.values():
            worker.start()
        self.bus.subscribe(self.bus.keys.cmd_all, WheelCommand, self._on_command)
        self.bus.subscribe(self.bus.keys.estop, EStop, self._on_estop)

    def _on_command(self, command: WheelCommand, key: str) -> None:
        try:
            robot_id = self.bus.keys.robot_id(key)
        except ValueError as exc:
            self.bus.stats.count_dropped(
                "wheel_command", key, MessageError("wheel_command", "key", str(exc))
            )
            return
        worker = self.workers.get(robot_id)
        if worker is None:
            return  # another driver owns that robot
        if command.robot != worker.robot.id:
            self.bus.stats.count_dropped("wheel_command", key, _mismatch(command, key))
            return
        worker.submit(command)

    def _on_estop(self, estop: EStop, key: str) -> None:
        event(
            log,
            "e-stop engaged" if estop.engaged else "e-stop reset",
            logging.WARNING,
            by=estop.by,
            reason=estop.reason,
        )
        for worker in self.workers.values():
            worker.set_estop(estop.engaged)

    def _publish(self, robot_id: int, state: RobotState) -> None:
        self._publishers[robot_id].put(state)

    def run(self, stop: threading.Event) -> None:
        """The workers do the work; the node waits for the end."""
        stop.wait()

    def stats(self) -> dict[str, int]:
        clients = [w.client.stats() for w in self.workers.values()]
        return {
            "robots": len(clients),
            "sent": sum(c.sent for c in clients),
            "retried": sum(c.retried for c in clients),
            "failed": sum(c.failed for c in clients),
            "clamped": sum(w.clamped for w in self.workers.values()),
            "written": sum(w.written for w in self.workers.values()),
            "late": sum(w.late for w in self.workers.values()),
            "expired": sum(w.expired for w in self.workers.values()),
        }

    def stop(self) -> None:
        """Stop every robot, concurrently, before anything else goes."""
        threads = [threading.Thread(target=w.shutdown) for w in self.workers.values()]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()


def _mismatch(command: WheelCommand, key: str) -> MessageError:
    return MessageError("wheel_command", "robot", f"says robot {command.robot} on key {key}")
