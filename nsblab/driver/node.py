"""The driver node: owns robots' serial links and turns wheel commands into ``D,l,r``.

One worker thread per robot keeps only the newest command (a late command is never queued behind
a newer one), writes it as soon as it arrives, and in the spare time of the 70 ms period polls
odometry (``H``) and proximity (``N``). A robot is stopped — and held stopped until a fresh
command arrives — when its commands stop coming for ``command_timeout_periods`` periods, and
every robot is stopped on e-stop (latched until reset) and on shutdown. A robot that cannot be
reached is retried in the background; the others carry on.
"""

from __future__ import annotations

import logging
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
from nsblab.logs import event

log = logging.getLogger("nsblab.driver")

CONNECT_RETRY_S = (0.2, 2.0)  # backoff of a robot that cannot be connected: first, max


@dataclass
class Pending:
    command: WheelCommand
    received: float  # time.monotonic()


class RobotWorker:
    """One robot: newest-command slot, command watchdog, e-stop, sensor polling, state."""

    def __init__(
        self, robot: Robot, period_s: float, timeout_periods: int, publish, url: str | None = None
    ) -> None:
        self.robot = robot
        self.period_s = period_s
        self.timeout_s = timeout_periods * period_s
        self.publish = publish
        self.client = Khepera(robot, url, name=f"robot {robot.id}")
        self._wake = threading.Condition()
        self._pending: Pending | None = None
        self._estop = False
        self._stopping = False
        self._last_command_at: float | None = None
        self._held_reason = "waiting for the first command"
        self._last_written: LastCommand | None = None
        self._odometry: Odometry | None = None
        self._ir: list[int] | None = None
        self._poll_turn = 0
        self._next_state = 0.0  # time.monotonic() of the next periodic state message
        self.clamped = 0
        self.latencies_s: list[float] = []
        self._thread = threading.Thread(target=self._run, name=f"robot-{robot.id}", daemon=True)

    # --- inputs (from Zenoh callback threads) -----------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def submit(self, command: WheelCommand) -> None:
        with self._wake:
            self._pending = Pending(command, time.monotonic())
            self._wake.notify()

    def set_estop(self, engaged: bool) -> None:
        with self._wake:
            self._estop = engaged
            self._pending = None  # a command from before the e-stop must never run after it
            self._wake.notify()

    def shutdown(self, timeout_s: float = 3.0) -> None:
        """Stop the robot and release its link; the thread ends after the stop."""
        with self._wake:
            self._stopping = True
            self._wake.notify()
        self._thread.join(timeout_s)

    # --- the worker -------------------------------------------------------------------------

    def _run(self) -> None:
        """Connect, then serve commands until shutdown; the robot is stopped however it ends."""
        try:
            self._connect_until_up()
            while not self._cycle():
                pass
        finally:
            self.client.close(stop=True)
            self._held_reason = "driver shut down"
            self._publish_state()

    def _cycle(self) -> bool:
        """One wake-up: e-stop, newest command or watchdog, spare-time polling, state; True to end.

        An unexpected error (a bug) is logged and answered with a stop, never left to end the
        thread with the robot still driving.
        """
        with self._wake:
            if not self._stopping and self._pending is None:
                self._wake.wait(self._idle_wait())
            pending, self._pending = self._pending, None
            estop, stopping = self._estop, self._stopping
        if stopping:
            return True
        try:
            if estop:
                self._hold_stopped("e-stop")
            elif pending is not None:
                self._apply(pending)
            elif self._timed_out():
                self._hold_stopped("command timeout")
            if self._has_spare_time():
                self._poll_sensors()
            if time.monotonic() >= self._next_state or pending is not None:
                self._publish_state()
                self._next_state = time.monotonic() + self.period_s
        except Exception:
            log.exception("robot %s: worker error; stopping the robot", self.robot.id)
            self._held_reason = ""
            self._hold_stopped("driver error")
        return False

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
                with self._wake:
                    self._wake.wait_for(lambda: self._stopping, timeout=delay)
                delay = min(delay * 2, CONNECT_RETRY_S[1])

    def _idle_wait(self) -> float:
        if self._last_command_at is None or self._held_reason:
            return self.period_s
        return max(0.001, self._last_command_at + self.timeout_s - time.monotonic())

    def _apply(self, pending: Pending) -> None:
        command = pending.command
        left, right = self._within_limits(command.left, command.right)
        written = time.time()
        if self._try(lambda: self.client.set_speed(left, right)):
            self.latencies_s.append(written - command.capture_stamp)
            self._last_written = LastCommand(seq=command.seq, left=left, right=right, stamp=written)
        self._last_command_at = pending.received
        self._held_reason = ""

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
        return (
            not self._held_reason
            and self._last_command_at is not None
            and time.monotonic() - self._last_command_at > self.timeout_s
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
        """Poll only when the next command is not due before a poll could finish."""
        if not self.client.up:
            return False
        if self._last_command_at is None or self._held_reason:
            return True
        rtt = self.client.stats().rtt_median_s or 0.005
        due = self._last_command_at + self.period_s
        return time.monotonic() + 3 * rtt < due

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
