"""The driver under the emulator's faults: dropped and corrupted replies, a disconnect, a reboot.

Each test checks the driver's own account (return values, counters, events) against what the
emulated robots really did (``history``: every request applied; ``snapshot``: true state).
"""

from __future__ import annotations

import contextlib
import random
import threading
import time

import pytest

from nsblab.driver.client import CommandFailedError, Khepera
from nsblab.khepera.protocol import REPLY_END

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

COMMANDS_PER_ROBOT = 1000
QUIET = {"robot_defaults": {"emulation": {"ir_noise": 0.0}}}


@pytest.fixture
def khepera(emulator):
    """Factory of connected clients, closed (robots stopped) before the emulator stops."""
    made: list[Khepera] = []

    def make(robot, url: str, **options) -> Khepera:
        k = Khepera(robot, url, **options)
        made.append(k)
        k.connect()
        return k

    yield make
    for k in made:
        k.close()


def wait_for(condition, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def is_subsequence(items: list, of: list) -> bool:
    remaining = iter(of)
    return all(any(x == y for y in remaining) for x in items)


def drive_noisy_robot(k: Khepera, seed: int, report: dict) -> None:
    """1000 random speed commands; what was asked, confirmed and failed goes into ``report``."""
    rng = random.Random(seed)
    asked, confirmed, failed = [], [], 0
    for _ in range(COMMANDS_PER_ROBOT):
        units = (rng.randint(-18, 18), rng.randint(-18, 18))
        asked.append(units)
        try:
            k.set_speed_units(*units)
            confirmed.append(units)
        except CommandFailedError:
            failed += 1
    report.update(asked=asked, confirmed=confirmed, failed=failed)


def test_dropped_and_corrupted_replies(emulator, khepera):
    """5 % dropped replies, 1 % corrupted bytes, 1000 speed commands to each of 4 robots."""
    emu = emulator(QUIET, "pty", robots=4, seed=7)
    ids = sorted(emu.urls)
    clients = {i: khepera(emu.lab.robot(i), emu.urls[i], timeout_s=0.05, history=5000) for i in ids}
    for i in ids:
        emu.inject(i, drop_reply=0.05, corrupt_byte=0.01)
    reports: dict[int, dict] = {i: {} for i in ids}
    threads = [
        threading.Thread(target=drive_noisy_robot, args=(clients[i], i, reports[i])) for i in ids
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    truth = emu.snapshot().robots
    for i in ids:
        k, report = clients[i], reports[i]
        last_sent = report["asked"][-1]
        if report["confirmed"] and report["confirmed"][-1] == last_sent:
            assert truth[i].wheel_units == last_sent  # a confirmed speed is the one applied
        emu.inject(i, drop_reply=0.0, corrupt_byte=0.0)
        k.close()
        stats = k.stats()
        # Every command is either confirmed or counted as failed.
        assert len(report["confirmed"]) + report["failed"] == COMMANDS_PER_ROBOT
        assert stats.failed == report["failed"]
        # No corrupted reply is ever accepted: each accepted line is exactly a good reply.
        replies = [reply for _, reply in k.history]
        assert replies[0].startswith(b"b,") and set(replies[1:]) == {b"d" + REPLY_END}
        # The robot only ever applied speeds the driver sent (stops included), in its order.
        applied = [h.args for h in emu.history(i) if h.cmd == "D"]
        assert len(applied) == stats.sent - 1  # each D written (retries too) applied once; 1 B
        sent = report["asked"]
        assert set(applied) <= set(sent) | {(0, 0)}
        # Retries apply a command again: collapse repeats before comparing the order.
        once = [a for n, a in enumerate(applied) if a != (0, 0) and (n == 0 or a != applied[n - 1])]
        assert is_subsequence(once, sent)
        assert applied[-1] == (0, 0)  # closing the client stopped the robot
        # The faults did happen and were seen.
        counters = truth[i].counters
        assert counters["replies_dropped"] > 0 and counters["replies_corrupted"] > 0
        assert stats.timeouts > 0 and stats.rejected > 0 and stats.retried > 0
        print(
            f"robot {i}: confirmed {len(report['confirmed'])} failed {report['failed']}"
            f" sent {stats.sent} retried {stats.retried} timeouts {stats.timeouts}"
            f" rejected {stats.rejected} downs {stats.downs};"
            f" emulator dropped {counters['replies_dropped']}"
            f" corrupted {counters['replies_corrupted']}"
        )


def drive_until(k: Khepera, units: tuple[int, int], done, timeout_s: float = 15.0) -> int:
    """Send ``units`` every 20 ms, as a controller would, until done(); the failures seen."""
    failures = 0
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        try:
            k.set_speed_units(*units)
        except CommandFailedError:
            failures += 1
        time.sleep(0.02)
    return failures


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_two_second_disconnect_is_reported_and_recovered(emulator, khepera, transport):
    emu = emulator(QUIET, transport, robots=1)
    events = []
    k = khepera(emu.lab.robot(1), emu.urls[1], timeout_s=0.05, retries=2, on_event=events.append)
    k.set_speed_units(10, 10)
    t_cut = time.monotonic()
    emu.inject(1, disconnect_for_s=2.0)
    drive_until(k, (10, 10), lambda: not k.up)
    t_down = time.monotonic()
    assert k.stats().downs == 1
    # Meanwhile the robot, like the real firmware, keeps driving: hence the stops.
    snapshot = emu.snapshot().robots[1]
    assert not snapshot.connected and snapshot.wheel_units == (10, 10)
    failures = drive_until(k, (5, 5), lambda: emu.snapshot().robots[1].wheel_units == (5, 5))
    t_driven = time.monotonic()
    k.close()
    kinds = [e.kind for e in events]
    assert kinds[0] == "link_down" and "stop_undelivered" in kinds
    assert kinds.index("link_up") > kinds.index("stop_undelivered")
    stats = k.stats()
    assert stats.downs == 1 and stats.stops_delivered == 1 and failures > 0
    # After the link came back: first the stop, then the controller's speed again.
    applied = [h.args for h in emu.history(1) if h.cmd == "D"]
    assert applied[:1] == [(10, 10)] and (0, 0) in applied
    assert applied.index((5, 5)) > applied.index((0, 0))
    print(
        f"{transport}: down after {t_down - t_cut:.2f} s, driven again {t_driven - t_cut:.2f} s"
        f" after the cut; stop attempts {stats.stop_attempts}, reopens {stats.reopens},"
        f" failed commands {failures}"
    )


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_reboot_is_noticed_and_the_robot_driven_again(emulator, khepera, transport):
    emu = emulator(QUIET, transport, robots=1)
    k = khepera(emu.lab.robot(1), emu.urls[1], timeout_s=0.05)
    k.set_speed_units(10, -10)
    k.set_position(700_000, -700_000)
    k.read_position()
    emu.inject(1, reboot=True)
    assert emu.snapshot().robots[1].wheel_units == (0, 0)  # it stopped by itself

    def driver_cycle() -> bool:
        """What a driver node does each period: send the speed, read the odometry."""
        with contextlib.suppress(CommandFailedError):
            k.set_speed_units(3, 3)
            k.read_position()
        return k.stats().reboots > 0 and k.up

    assert wait_for(driver_cycle)
    assert any(e.kind == "reboot" for e in k.events())
    k.set_speed_units(3, 3)
    left, right = k.read_position()
    assert abs(left) < 10_000 and abs(right) < 10_000  # counters restarted from zero
    assert k.stats().reboots == 1  # the zeroed counters are not taken for a second reboot
    assert emu.snapshot().robots[1].wheel_units == (3, 3)
    print(f"{transport}: reboot noticed ({[e.detail for e in k.events() if e.kind == 'reboot']})")


def test_a_reboot_at_rest_is_noticed_from_the_rom_banner_alone(emulator, khepera):
    """Counters already at zero cannot show a reboot: only the banner (``ROM of minirobot
    KHEPERA…``, which never parses as a reply) tells the driver."""
    emu = emulator(QUIET, robots=1)
    k = khepera(emu.lab.robot(1), emu.urls[1], timeout_s=0.05)
    k.set_position(0, 0)
    assert k.read_position() == (0, 0)
    emu.inject(1, reboot=True)

    def read_when_booted() -> bool:
        with contextlib.suppress(CommandFailedError):
            k.read_position()
        return k.stats().reboots > 0 and k.up

    assert wait_for(read_when_booted)
    assert next(e.detail for e in k.events() if e.kind == "reboot").startswith("banner")
    assert k.stats().reboots == 1 and k.stats().odometry_rejected == 0


def test_corrupted_odometry_digits_are_rejected_against_the_true_counters(emulator, khepera):
    """1 % of the bytes flipped while the robot drives: replies whose digits still parse are
    caught by the jump rule, and no accepted reading is far from the emulator's true counters."""
    emu = emulator(QUIET, robots=1, seed=11)
    k = khepera(emu.lab.robot(1), emu.urls[1], timeout_s=0.05)
    k.set_position(100_000_000, -100_000_000)  # nine digits: most flips land in a high one
    k.set_speed_units(50, -50)  # 5000 pulses/s each way
    emu.inject(1, corrupt_byte=0.01)
    accepted, failed, far = 0, 0, []
    for _ in range(400):
        before = emu.snapshot().robots[1].encoders
        try:
            reading = k.read_position()
        except CommandFailedError:
            failed += 1
            continue
        after = emu.snapshot().robots[1].encoders
        accepted += 1
        # The truth lies between the two snapshots; a flipped digit in the ten thousands or
        # above would be ≥ 10 000 pulses away (the bound here is < 4 000 pulses).
        if not (before[0] - 10_000 < reading[0] < after[0] + 10_000) or not (
            after[1] - 10_000 < reading[1] < before[1] + 10_000
        ):
            far.append((before, reading, after))
    emu.inject(1, corrupt_byte=0.0)
    stats, counters = k.stats(), emu.snapshot().robots[1].counters
    assert counters["replies_corrupted"] > 0
    assert far == []
    assert stats.odometry_rejected > 0  # corrupted digits did reach the client, and were caught
    assert accepted > 300
    print(
        f"accepted {accepted} failed {failed} odometry rejected {stats.odometry_rejected}"
        f" lines rejected {stats.rejected}; emulator corrupted {counters['replies_corrupted']}"
    )
