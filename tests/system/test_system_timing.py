"""Time-triggered actuation in the running lab: the emulator and the driver as real processes.

The test is the controller: it publishes wheel commands carrying ``apply_at`` on the bus, and
judges on the emulator's true wheel speeds (``sim/truth``, every 20 ms) and on the driver's
published state — a command held to its instant and written within a few ms of it, one that
arrived after its instant written at once and counted late, and an e-stop that never waits for
a held command's instant.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from nsblab.bus.messages import EStop, RobotState, WheelCommand
from nsblab.system.lab import EmulatedLab
from tests.support.probe import Observer, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

ROBOT = 1
SPEED = 0.08  # m/s, 10 units
WRITE_WITHIN_S = 0.015  # the goal is 2 ms (bench/system.py); this only catches a broken hold
TRUTH_S = 0.02  # the emulator's truth period
# A long command timeout, so a robot stops only when a test says so (or the e-stop does).
LONG_TIMEOUT = {"controller": {"command_timeout_periods": 30}}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedLab]:
    run = tmp_path_factory.mktemp("timing-lab")
    with EmulatedLab(run, "paper", LONG_TIMEOUT, nodes=("emulator", "driver")) as lab:
        yield lab


@pytest.fixture(scope="module")
def seen(lab: EmulatedLab) -> Observer:
    return Observer(lab.bus)


def send(lab: EmulatedLab, ahead_s: float | None, speed: float = SPEED) -> WheelCommand:
    """A command for both wheels of ROBOT due ``ahead_s`` from now (None: at once)."""
    now = time.time()
    command = WheelCommand(
        robot=ROBOT,
        seq=int(now * 1e3) % 1_000_000,
        stamp=now,
        capture_stamp=now - 0.2,
        left=speed,
        right=speed,
        apply_at=None if ahead_s is None else now + ahead_s,
    )
    lab.bus.put(lab.bus.keys.cmd(ROBOT), command)
    return command


def state_after(seen: Observer, command: WheelCommand) -> RobotState:
    """The driver's first state reporting ``command`` written."""

    def written() -> RobotState | None:
        state = seen.last_state(ROBOT)
        last = state.last_command if state is not None else None
        return state if last is not None and last.apply_at == command.apply_at else None

    return wait_until(written, 5, "the driver's state with the command written")


def moving(seen: Observer, since: float) -> list[float]:
    return [t.stamp for t in seen.truth_since(since) if t.moving(ROBOT, seen.ids)]


@pytest.fixture(autouse=True)
def halted(lab: EmulatedLab, seen: Observer) -> None:
    """Each test starts with the robot at rest (a zero command at once)."""
    send(lab, None, speed=0.0)
    wait_until(
        lambda: (
            (recent := seen.truth_since(time.time() - 0.1)) and recent[-1].still([ROBOT], seen.ids)
        ),
        5,
        "the robot at rest",
    )


def test_a_command_is_written_at_its_instant(lab: EmulatedLab, seen: Observer) -> None:
    sent = time.time()
    command = send(lab, 0.5)
    state = state_after(seen, command)
    first = wait_until(lambda: moving(seen, sent), 5, "the robot to move")[0]
    assert command.apply_at <= first <= command.apply_at + TRUTH_S + 0.03  # not before; then soon
    last = state.last_command
    assert last is not None and abs(last.stamp - command.apply_at) <= WRITE_WITHIN_S
    assert last.received is not None and last.received < command.apply_at  # it was held


def test_a_late_command_is_written_at_once_and_counted(lab: EmulatedLab, seen: Observer) -> None:
    before = seen.last_state(ROBOT)
    late_before = before.late if before is not None else 0
    sent = time.time()
    command = send(lab, -0.05)  # its instant passed before it was even sent
    state = state_after(seen, command)
    assert state.late == late_before + 1
    first = wait_until(lambda: moving(seen, sent), 5, "the robot to move")[0]
    assert first - sent < 0.2  # at once, not held


def test_an_estop_does_not_wait_for_a_held_command(lab: EmulatedLab, seen: Observer) -> None:
    send(lab, None)
    wait_until(lambda: moving(seen, time.time() - 0.05), 5, "the robot to move")
    held = send(lab, 1.0, speed=-SPEED)
    time.sleep(0.05)
    pressed = time.time()
    lab.bus.put(lab.bus.keys.estop, EStop(engaged=True, by="test", stamp=pressed))
    try:
        still = wait_until(
            lambda: next((t for t in seen.truth_since(pressed) if t.still([ROBOT], seen.ids)), 0),
            5,
            "the robot stopped by the e-stop",
        )
        assert still.stamp - pressed < 0.2 < held.apply_at - pressed  # long before the instant
        wait_until(lambda: time.time() > held.apply_at + 0.3, 5, "past the held instant")
        after = seen.truth_since(still.stamp)
        assert after and all(t.still([ROBOT], seen.ids) for t in after)  # it never ran
        assert seen.last_state(ROBOT).stopped == "e-stop"
    finally:
        lab.bus.put(lab.bus.keys.estop, EStop(engaged=False, by="test", stamp=time.time()))
