"""Time-triggered actuation: the driver's robot worker holds each command until its instant.

A real worker drives an emulated robot over a pseudo-terminal; what happened is read from the
emulator — its true wheel speeds (``snapshot``) and every request it applied, stamped with World
time (``history``) — never from the driver's own account. Instants are a few hundred ms ahead,
so "not before" is exact and "at its instant" has a generous bound; the jitter itself is
measured by bench/system.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from nsblab.bus.messages import RobotState, WheelCommand
from nsblab.driver.node import HOLD_LIMIT_S, RobotWorker
from nsblab.lifecycle import children_normal, os_priority, thread_fifo
from nsblab.sim_backend.emulator import Emulator

pytestmark = pytest.mark.slow  # real processes, image sheets or wall-clock waits

QUIET = {"robot_defaults": {"emulation": {"ir_noise": 0.0}}}
SLACK_S = 0.25  # "at its instant": a write this late would be a bug, not load
UNIT_M_S = 0.008  # one speed unit of the Khepera II


def wait_for(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return False


class Rig:
    """One emulated robot, its running worker, the states it published."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.states: list[RobotState] = []
        lab = emu.lab
        self.worker = RobotWorker(
            lab.robot(1),
            lab.period_s,
            lab.controller.command_timeout_periods,
            lambda _id, state: self.states.append(state),
            emu.urls[1],
        )
        self.worker.start()
        assert wait_for(lambda: self.worker.client.up and self.speeds_written() != [])
        self.seq = 0

    def world_time(self, unix_s: float) -> float:
        """The emulator's World time of a Unix instant."""
        return self.emu.now() + (unix_s - time.time())

    def command(self, units: int, ahead_s: float | None) -> tuple[WheelCommand, float | None]:
        """A command for ``units`` on both wheels due ``ahead_s`` from now (None: at once);
        returns it and its instant in World time."""
        now = time.time()
        self.seq += 1
        apply_at = None if ahead_s is None else now + ahead_s
        command = WheelCommand(
            robot=1,
            seq=self.seq,
            stamp=now,
            capture_stamp=now - 0.2,
            left=units * UNIT_M_S,
            right=units * UNIT_M_S,
            apply_at=apply_at,
        )
        return command, None if apply_at is None else self.world_time(apply_at)

    def wheels(self) -> tuple[int, int]:
        return self.emu.snapshot().robots[1].wheel_units

    def speeds_written(self) -> list[tuple[float, tuple[int, ...]]]:
        return [(c.t, c.args) for c in self.emu.history(1) if c.cmd == "D"]

    def written_at(self, units: int) -> list[float]:
        return [t for t, args in self.speeds_written() if args == (units, units)]


@pytest.fixture
def rig(emulator) -> Iterator[Rig]:
    made = Rig(emulator(QUIET, robots=1))
    yield made
    made.worker.shutdown()


def test_held_command_is_written_at_its_instant_not_before(rig):
    command, instant = rig.command(10, 0.4)
    rig.worker.submit(command)
    time.sleep(0.25)
    assert rig.wheels() == (0, 0)  # held: the true wheels have not moved yet
    assert wait_for(lambda: rig.wheels() == (10, 10))
    (written,) = rig.written_at(10)
    assert instant <= written < instant + SLACK_S
    assert wait_for(lambda: rig.worker.written == 1)
    assert rig.worker.late == 0


def test_two_held_commands_in_order(rig):
    first, first_at = rig.command(10, 0.2)
    second, second_at = rig.command(12, 0.35)  # sent before the first is due, as with L > T
    rig.worker.submit(first)
    rig.worker.submit(second)
    assert wait_for(lambda: rig.wheels() == (12, 12))
    (t1,), (t2,) = rig.written_at(10), rig.written_at(12)
    assert first_at <= t1 < second_at <= t2 < second_at + SLACK_S


def test_a_newer_command_supersedes_held_ones_due_later(rig):
    replanned, replanned_at = rig.command(10, 0.4)
    newer, newer_at = rig.command(12, 0.2)
    rig.worker.submit(replanned)
    rig.worker.submit(newer)
    assert wait_for(lambda: rig.wheels() == (12, 12))
    assert wait_for(lambda: rig.emu.now() > replanned_at + 0.1)
    assert rig.written_at(10) == []
    assert rig.worker.expired == 1
    assert newer_at <= rig.written_at(12)[0]


def test_late_command_written_at_once_and_counted(rig):
    command, _ = rig.command(10, -0.05)  # its instant passed before it reached the driver
    sent = rig.emu.now()
    rig.worker.submit(command)
    assert wait_for(lambda: rig.wheels() == (10, 10))
    assert rig.written_at(10)[0] < sent + SLACK_S
    assert wait_for(lambda: rig.states[-1].late == 1 and rig.states[-1].written == 1)
    last = rig.states[-1].last_command
    assert last is not None and last.apply_at == command.apply_at and last.received is not None


def test_old_command_without_apply_at_written_at_once(rig):
    command, _ = rig.command(10, None)
    sent = rig.emu.now()
    rig.worker.submit(command)
    assert wait_for(lambda: rig.wheels() == (10, 10))
    assert rig.written_at(10)[0] < sent + SLACK_S
    assert rig.worker.late == 0


def test_estop_clears_held_commands_and_stops_at_once(rig):
    driving, _ = rig.command(10, None)
    rig.worker.submit(driving)
    assert wait_for(lambda: rig.wheels() == (10, 10))
    held, held_at = rig.command(12, 1.0)
    rig.worker.submit(held)
    engaged = rig.emu.now()
    rig.worker.set_estop(True)
    assert wait_for(lambda: rig.wheels() == (0, 0))
    stopped = [t for t, args in rig.speeds_written() if args == (0, 0) and t >= engaged]
    assert stopped and stopped[0] < engaged + SLACK_S  # the stop did not wait for the instant
    assert wait_for(lambda: rig.emu.now() > held_at + 0.2)
    assert rig.written_at(12) == [] and rig.wheels() == (0, 0)
    rig.worker.set_estop(False)


def test_commands_sent_while_latched_never_run_after_the_reset(rig):
    rig.worker.set_estop(True)
    held, held_at = rig.command(12, 0.3)
    rig.worker.submit(held)
    rig.worker.set_estop(False)
    assert wait_for(lambda: rig.emu.now() > held_at + 0.2)
    assert rig.written_at(12) == [] and rig.wheels() == (0, 0)


def test_shutdown_does_not_wait_for_held(rig):
    driving, _ = rig.command(10, None)
    rig.worker.submit(driving)
    assert wait_for(lambda: rig.wheels() == (10, 10))
    held, _ = rig.command(12, 1.5)
    rig.worker.submit(held)
    started = time.monotonic()
    rig.worker.shutdown()
    assert time.monotonic() - started < 1.0
    assert rig.wheels() == (0, 0) and rig.written_at(12) == []


def test_command_far_ahead_is_refused(rig):
    command, _ = rig.command(10, HOLD_LIMIT_S + 1.0)  # the clocks disagree: never held
    rig.worker.submit(command)
    assert rig.worker.expired == 1
    time.sleep(0.3)
    assert rig.written_at(10) == [] and rig.wheels() == (0, 0)


def test_timeout_counts_from_the_instant(rig):
    """With the instant 0.4 s after receipt and a timeout of 3 periods (0.21 s), a timeout from
    receipt would never let the command run; from the instant, it runs for the timeout."""
    timeout_s = rig.worker.timeout_s
    command, instant = rig.command(10, 0.4)
    rig.worker.submit(command)
    assert wait_for(lambda: rig.wheels() == (10, 10))
    assert wait_for(lambda: rig.wheels() == (0, 0))
    (driven,) = rig.written_at(10)
    stop = next(t for t, args in rig.speeds_written() if args == (0, 0) and t > driven)
    assert instant + timeout_s <= stop < instant + timeout_s + SLACK_S
    assert rig.worker.written == 1


def test_os_priority_reports_not_permitted(monkeypatch):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert os_priority(fifo=10) == "normal (not permitted: Operation not permitted)"
    assert thread_fifo(20) is False


def _policy_of_a_child() -> str:
    child = [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"]
    return subprocess.run(child, capture_output=True, text=True, check=True).stdout.strip()


def test_realtime_reaches_the_threads_but_not_the_children():
    """A raised process: its threads inherit SCHED_FIFO, the processes it spawns do not."""
    seen: dict[str, object] = {}

    def node_main() -> None:  # a thread of its own, so pytest's main thread stays normal
        seen["priority"] = os_priority(fifo=5)
        inner = threading.Thread(target=lambda: seen.update(thread=os.sched_getscheduler(0)))
        inner.start()
        inner.join()
        children_normal()
        seen["child"] = _policy_of_a_child()
        seen["raised"] = thread_fifo(6)
        seen["child of a raised thread"] = _policy_of_a_child()

    thread = threading.Thread(target=node_main)
    thread.start()
    thread.join()
    if seen["priority"] != "fifo 5":
        pytest.skip(f"SCHED_FIFO not permitted here: {seen['priority']}")
    assert seen["thread"] == os.SCHED_FIFO
    assert seen["child"] == seen["child of a raised thread"] == str(os.SCHED_OTHER)
    assert seen["raised"] is True
