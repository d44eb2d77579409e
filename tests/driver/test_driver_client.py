"""The Khepera client and its link against a small scripted peer on a real pseudo-terminal.

The peer is not the emulator: it answers from a script so each test can make the far end do one
precise thing (answer, stay silent, corrupt a reply, send a late or foreign line, vanish).
"""

from __future__ import annotations

import math
import os
import random
import select
import threading
import time
import tty
from collections.abc import Callable

import pytest

from nsblab.config import load_config
from nsblab.driver.client import (
    CommandFailedError,
    Khepera,
    LinkDownError,
    NotAKheperaError,
    OdometryError,
    RttWindow,
    SpeedOutOfRangeError,
)
from nsblab.driver.link import Link, PortOpenError
from nsblab.khepera import protocol

Handler = Callable[[bytes], bytes | None]


class PtyPeer:
    """A pty pair: the test's client opens ``url`` (the slave), the peer answers on the master."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.url = os.ttyname(slave)
        self._slave = slave  # kept open so the pty survives the client closing and reopening
        self.received: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                buffer += os.read(self.master, 4096)
            except OSError:
                return
            while b"\r" in buffer:
                line, buffer = buffer.split(b"\r", 1)
                self.received.append(line)
                reply = self.handler(line)
                if reply:
                    os.write(self.master, reply)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self._slave)


class Firmware:
    """Just enough of a Khepera to answer the client: speeds, counters, LEDs, sensors."""

    def __init__(self) -> None:
        self.speed = (0, 0)
        self.counters = (0, 0)
        self.leds = [0, 0]

    def __call__(self, line: bytes) -> bytes:
        request = protocol.parse_request(line)
        cmd, args = request.cmd, request.args
        if cmd == "B":
            return b"b,5.02,5.01\r\n"
        if cmd == "D":
            self.speed = args
        if cmd == "G":
            self.counters = args
        if cmd == "L":
            self.leds[args[0]] = 1 - self.leds[args[0]] if args[1] == 2 else args[1]
        values = {
            "E": self.speed,
            "H": self.counters,
            "N": (10, 20, 30, 40, 50, 60, 70, 80),
            "O": (500,) * 8,
            "I": (512,),
        }.get(cmd, ())
        return protocol.format_reply(cmd, *values)


@pytest.fixture
def robot():
    return load_config("paper").robot(1)


@pytest.fixture
def firmware():
    return Firmware()


@pytest.fixture
def peer(firmware):
    p = PtyPeer(firmware)
    yield p
    p.close()


def connected(robot, url: str, **options) -> Khepera:
    client = Khepera(robot, url, timeout_s=0.05, history=100, **options)
    client.connect()
    return client


def test_every_command_round_trips(robot, peer, firmware):
    k = connected(robot, peer.url)
    assert k.version_info == ("5.02", "5.01")
    assert k.set_speed(0.08, -0.04) == (10, -5)
    assert firmware.speed == (10, -5)
    assert k.read_speed() == pytest.approx((0.08, -0.04))
    k.set_position(1200, -340)
    assert k.read_position() == (1200, -340)
    assert k.proximity() == (10, 20, 30, 40, 50, 60, 70, 80)
    assert k.ambient() == (500,) * 8
    assert k.adc(3) == 512
    k.led(1, "on")
    k.led(0, "toggle")
    assert firmware.leds == [1, 1]
    assert k.version() == ("5.02", "5.01")
    k.move_to(100, 100)
    k.stop()
    assert firmware.speed == (0, 0)
    assert k.raw("E") == b"e,0,0\r\n"
    stats = k.stats()
    assert stats.failed == stats.retried == stats.timeouts == 0
    assert stats.confirmed == stats.sent == 13  # B at connect + 12 exchanges (raw is uncounted)
    assert stats.rtt_median_s is not None and 0 < stats.rtt_median_s < 0.05
    k.close()
    assert firmware.speed == (0, 0)


def test_quantisation_stays_inside_limits(robot, peer):
    k = connected(robot, peer.url)
    # 0.15 / 0.008 = 18.75: rounding to nearest (19 → 0.152) would pass the limit.
    assert k.set_speed(0.15, -0.15) == (18, -18)
    assert k.set_speed(0.0999, 0.1001) == (12, 13)
    k.close()


@pytest.mark.parametrize("speeds", [(0.2, 0.0), (0.0, -0.151), (float("nan"), 0.0)])
def test_out_of_range_speed_names_robot_and_url(robot, peer, firmware, speeds):
    k = connected(robot, peer.url)
    with pytest.raises(SpeedOutOfRangeError) as err:
        k.set_speed(*speeds)
    assert "robot 1" in str(err.value) and peer.url in str(err.value)
    assert "wheel limits" in str(err.value)
    assert not any(line.startswith(b"D") for line in peer.received)  # nothing was sent
    k.close()


def test_unopenable_port_names_robot_and_url(robot, tmp_path):
    url = str(tmp_path / "no-such-rfcomm")
    with pytest.raises(PortOpenError) as err:
        Khepera(robot, url).connect()
    assert str(err.value).startswith(f"robot 1 at {url}: cannot open port")


def test_a_peer_that_answers_garbage_is_not_a_khepera(robot):
    peer = PtyPeer(lambda line: b"AT+OK hello\r\n")
    try:
        with pytest.raises(NotAKheperaError) as err:
            Khepera(robot, peer.url, timeout_s=0.05).connect()
        text = str(err.value)
        assert f"robot 1 at {peer.url}: not a Khepera" in text and "AT+OK hello" in text
    finally:
        peer.close()


def test_a_silent_peer_is_not_a_khepera(robot):
    peer = PtyPeer(lambda line: None)
    try:
        with pytest.raises(NotAKheperaError, match="nothing received"):
            Khepera(robot, peer.url, timeout_s=0.03, retries=1).connect()
        assert peer.received == [b"B", b"B"]
    finally:
        peer.close()


def corrupting(firmware: Firmware, bad_replies: list[bytes]) -> Handler:
    """Answer each D first with the next bad reply in the list, then properly."""

    def handler(line: bytes) -> bytes:
        reply = firmware(line)
        if line.startswith(b"D") and bad_replies:
            return bad_replies.pop(0)
        return reply

    return handler


@pytest.mark.parametrize(
    "bad",
    [
        b"D\r\n",  # wrong letter (case)
        b"dX\n",  # corrupted \r
        b"d,1\r\n",  # a field too many
        b"\xe4\r\n",  # noise
        b"z,Protocol error\r\n",  # the robot refused it
        b"e,0,0\r\n",  # a reply to another command
    ],
)
def test_a_corrupted_reply_is_never_accepted(robot, firmware, bad):
    peer = PtyPeer(corrupting(firmware, [bad]))
    try:
        k = connected(robot, peer.url)
        k.set_speed(0.08, 0.08)
        stats = k.stats()
        assert stats.rejected == 1 and stats.retried == 1 and stats.failed == 0
        assert [reply for _, reply in k.history] == [b"b,5.02,5.01\r\n", b"d\r\n"]
        k.close()
    finally:
        peer.close()


def test_a_corrupted_line_end_is_not_accepted(robot, firmware):
    # "d\rX" has a good letter but a broken terminator: it must not confirm the command.
    peer = PtyPeer(corrupting(firmware, [b"d\rX", b"d\rX"]))
    try:
        k = connected(robot, peer.url)
        k.stop()
        assert k.stats().confirmed == 2 and k.stats().retried == 2
        k.close()
    finally:
        peer.close()


def test_exhausted_retries_fail_report_down_and_stop_is_delivered(robot, firmware):
    silent = threading.Event()
    peer = PtyPeer(lambda line: None if silent.is_set() else firmware(line))
    events = []
    try:
        k = connected(robot, peer.url, retries=2, on_event=events.append)
        k.set_speed(0.08, 0.08)
        silent.set()
        with pytest.raises(CommandFailedError, match=r"robot 1 at .*after 3 tries"):
            k.set_speed(0.04, 0.04)
        assert not k.up
        with pytest.raises(LinkDownError):
            k.read_position()
        stats = k.stats()
        assert stats.failed == 2 and stats.timeouts == 3 and stats.downs == 1
        silent.clear()
        deadline = time.monotonic() + 5
        while not k.up and time.monotonic() < deadline:
            time.sleep(0.01)
        assert k.up and firmware.speed == (0, 0)
        assert [e.kind for e in events][:1] == ["link_down"] and events[-1].kind == "link_up"
        assert k.stats().stops_delivered == 1
        k.set_speed(0.04, 0.04)
        assert firmware.speed == (5, 5)
        k.close()
    finally:
        peer.close()


def test_toggle_is_not_repeated_after_a_lost_reply(robot, firmware):
    def handler(line: bytes) -> bytes | None:
        reply = firmware(line)
        return None if line.startswith(b"L") else reply

    peer = PtyPeer(handler)
    try:
        k = connected(robot, peer.url)
        with pytest.raises(CommandFailedError):
            k.led(0, "toggle")
        assert firmware.leds[0] == 1 and peer.received.count(b"L,0,2") == 1
        k.close(stop=False)
    finally:
        peer.close()


def test_stale_input_is_flushed_and_banner_is_a_reboot(robot, firmware):
    peer = PtyPeer(firmware)
    try:
        k = connected(robot, peer.url)
        os.write(peer.master, b"h,1,1\r\n" + protocol.REBOOT_BANNER)
        time.sleep(0.05)
        assert k.read_position() == (0, 0)
        assert k.stats().reboots == 1 and k.stats().stale_bytes > 0
        assert k.events()[-1].kind == "reboot"
        k.close()
    finally:
        peer.close()


def test_counters_falling_back_to_zero_are_a_reboot(robot, firmware):
    peer = PtyPeer(firmware)
    try:
        k = connected(robot, peer.url)
        k.set_position(500_000, 500_000)
        assert k.read_position() == (500_000, 500_000)
        firmware.counters = (3, 2)  # what a rebooted firmware reads a moment later
        k.read_position()
        assert k.stats().reboots == 1
        firmware.counters = (200, 200)  # ordinary motion afterwards is not a reboot
        time.sleep(0.02)
        k.read_position()
        assert k.stats().reboots == 1
        k.close()
    finally:
        peer.close()


def test_link_reads_lines_over_loop_url():
    link = Link("loop://", name="robot 9")
    link.open()
    link.write(b"h,1,2\r\nd\r")
    assert link.read_line(time.monotonic() + 0.1) == b"h,1,2\r\n"
    assert link.read_line(time.monotonic() + 0.02) is None  # "d\r" is not a whole line yet
    link.write(b"\n")
    assert link.read_line(time.monotonic() + 0.1) == b"d\r\n"
    link.close()


def test_link_backoff_doubles_up_to_its_cap():
    link = Link("loop://", backoff_initial_s=0.1, backoff_max_s=0.3)
    waits = []
    for _ in range(4):
        link.mark_down("test")
        waits.append(round(link.seconds_to_reopen(), 2))
    assert waits == [0.1, 0.2, 0.3, 0.3]
    link.mark_up()
    link.mark_down("test")
    assert round(link.seconds_to_reopen(), 2) == 0.1


def test_rtt_window_quantiles():
    window = RttWindow(size=100)
    for k in range(1, 201):
        window.add(k / 1000)
    assert window.last == 0.2
    assert window.quantile(0.5) == 0.15  # the window holds 0.101 .. 0.200
    assert window.quantile(0.99) == 0.199


def test_rtt_window_quantiles_follow_the_window_as_values_leave_it():
    """Repeated values and out-of-order arrivals: the quantiles are those of the last ``size``."""
    rng = random.Random(7)
    window = RttWindow(size=50)
    values = [rng.choice([0.004, 0.005, 0.006]) + rng.random() * 0.01 for _ in range(400)]
    for k, value in enumerate(values):
        window.add(value)
        held = sorted(values[max(0, k - 49) : k + 1])
        assert window.quantile(0.5) == held[math.ceil(0.5 * len(held)) - 1]
        assert window.quantile(0.99) == held[math.ceil(0.99 * len(held)) - 1]


def test_a_corrupted_digit_in_the_odometry_is_rejected_and_read_again(robot, firmware):
    """H replies carry no checksum: a digit flipped on the air still parses. The client rejects
    a reading further than the wheels can turn since the last one, counts it, reads again."""
    corrupt = []  # H replies to corrupt, in order: (good digits, bad digits)

    def handler(line: bytes) -> bytes | None:
        reply = firmware(line)
        if line == b"H" and corrupt:
            good, bad = corrupt.pop(0)
            reply = reply.replace(good, bad, 1)
        return reply

    peer = PtyPeer(handler)
    try:
        k = connected(robot, peer.url)
        k.set_position(500_000, -500_000)
        corrupt.append((b"500000", b"900000"))  # '5' ^ 0x0C: one flipped byte, still a digit
        assert k.read_position() == (500_000, -500_000)
        assert k.stats().odometry_rejected == 1 and peer.received.count(b"H") == 2
        firmware.counters = (500_120, -499_880)  # ordinary motion is never rejected
        assert k.read_position() == (500_120, -499_880)
        assert k.stats().odometry_rejected == 1
        # Two bad readings that disagree: neither is kept, the read fails, the next one works.
        corrupt += [(b"500120", b"100120"), (b"499880", b"699880")]
        with pytest.raises(OdometryError, match="jump further than the wheels can turn"):
            k.read_position()
        assert k.stats().odometry_rejected == 3
        assert k.read_position() == (500_120, -499_880)
        # Counters really moved (a G from another client): two readings agree, the jump is kept.
        firmware.counters = (7_000_000, 0)
        assert k.read_position() == (7_000_000, 0)
        assert k.stats().odometry_rejected == 4 and k.stats().reboots == 0
        k.close()
    finally:
        peer.close()


def test_odometry_jumps_are_bounded_by_the_physical_wheel_speed(robot, firmware):
    """The bound is the robot's physical limit (127 units = 12 700 pulses/s), not the
    controller's: a robot driven at full speed is never taken for a corrupted one."""
    peer = PtyPeer(firmware)
    try:
        k = connected(robot, peer.url)
        k.set_position(0, 0)
        time.sleep(0.1)
        firmware.counters = (1270, -1270)  # 0.1 s at ±127 units
        assert k.read_position() == (1270, -1270)
        firmware.counters = (1270 + 200, -1270 - 200)
        assert k.read_position() == (1470, -1470) and k.stats().odometry_rejected == 0
        k.close()
    finally:
        peer.close()
