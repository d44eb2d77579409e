"""The emulator through real pseudo-terminals and TCP sockets opened with serial_for_url.

Every check of what "really happened" reads the emulator's own state (snapshot, history), never
the serial link, so the link cannot fool the test.
"""

from __future__ import annotations

import contextlib
import math
import os
import time

import numpy as np
import pytest
import serial

from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.khepera import protocol as kp
from nsblab.sim_backend.firmware import trapezoid
from nsblab.sim_backend.world import wrap_angle

QUIET = {"robot_defaults": {"emulation": {"ir_noise": 0.0}}}
PULSES_PER_S_PER_UNIT = 100.0  # 1 unit = 1 pulse / 10 ms


def ask(port: serial.SerialBase, cmd: str, *args: int) -> tuple:
    """One exchange through the codec: encode, send, read a line, parse it."""
    port.write(kp.encode_request(cmd, *args))
    line = port.read_until(b"\n")
    return kp.parse_version_reply(line) if cmd == "B" else kp.parse_reply(cmd, line)


def wait_for(condition, timeout_s: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll until condition() is true; False after the timeout (the test then fails)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return False


def last_two_d_times(emu, robot_id: int) -> float:
    d = [h for h in emu.history(robot_id) if h.cmd == "D"]
    return d[-1].t - d[-2].t


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_every_command_round_trips(emulator, serial_link, exchange, transport):
    emu = emulator(QUIET, transport, robots=2)
    port = serial_link(emu.urls[1])
    firmware = emu.firmware(1)

    assert ask(port, "B") == ("5.02", "5.01")
    assert ask(port, "A", 3000, 700, 90) == () and firmware.state.speed_pid == (3000, 700, 90)
    assert ask(port, "F", 2000, 10, 300) == () and firmware.state.position_pid == (2000, 10, 300)
    assert ask(port, "J", 10, 32, 12, 40) == () and firmware.state.profile == (10, 32, 12, 40)
    assert ask(port, "G", 1000, -1000) == ()
    assert ask(port, "H") == (1000, -1000) == emu.snapshot().robots[1].encoders
    assert ask(port, "D", 5, -5) == ()
    assert ask(port, "E") == (5, -5) == emu.snapshot().robots[1].wheel_units
    assert ask(port, "D", 0, 0) == ()
    assert abs(ask(port, "I", 5)[0] - 900) < 20  # the battery channel
    assert all(v < 50 for v in ask(port, "I", 0))
    assert ask(port, "K") == (1, kp.MODE_SPEED, 0, 1, kp.MODE_SPEED, 0)
    assert ask(port, "L", 0, 1) == () and emu.snapshot().robots[1].leds == (1, 0)
    assert ask(port, "L", 1, 2) == () and emu.snapshot().robots[1].leds == (1, 1)
    assert ask(port, "L", 1, 2) == () and emu.snapshot().robots[1].leds == (1, 0)
    assert len(ask(port, "N")) == 8
    assert all(300 < v < 500 for v in ask(port, "O"))
    assert ask(port, "P", 255, -255) == ()
    snap = emu.snapshot().robots[1]
    # Full PWM drives as fast as the robot can: ±127 units, not the controller's ±0.15 m/s.
    assert snap.mode == kp.MODE_PWM and snap.wheel_speeds == pytest.approx((1.016, -1.016))
    assert ask(port, "D", 0, 0) == ()
    assert ask(port, "W", 171, 7) == () and firmware.state.registers[7] == 171
    assert ask(port, "R", 7) == (171,) and ask(port, "R", 8) == (0,)
    h = ask(port, "H")
    assert ask(port, "C", h[0] + 10, h[1] - 10) == () and emu.snapshot().robots[1].mode == 1
    assert exchange(port, kp.encode_request("T", 1, 2)) == kp.PROTOCOL_ERROR
    assert emu.snapshot().robots[1].counters["internal_errors"] == 0


def test_d_10_10_for_two_seconds_moves_2000_pulses_and_16_cm(emulator, serial_link):
    """Deterministic World time: the hold is exactly 2 s, so the counters and pose are exact."""
    emu = emulator(QUIET, robots=1, realtime=False)
    port = serial_link(emu.urls[1])
    x0, y0, theta0 = emu.snapshot().robots[1].pose
    start = ask(port, "H")
    ask(port, "D", 10, 10)
    emu.step(2.0)
    ask(port, "D", 0, 0)
    moved = np.subtract(ask(port, "H"), start)
    assert np.all(np.abs(moved - 2000) <= 0.02 * 2000)
    x1, y1, theta1 = emu.snapshot().robots[1].pose
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(0.16, rel=0.02)
    assert theta1 == pytest.approx(theta0)


@pytest.mark.slow
def test_speed_held_on_the_wall_clock_moves_the_counters_at_1000_pulses_per_second(
    emulator, serial_link
):
    emu = emulator(QUIET, robots=1)
    port = serial_link(emu.urls[1])
    x0, y0, _ = emu.snapshot().robots[1].pose
    start = ask(port, "H")
    ask(port, "D", 10, 10)
    time.sleep(2.0)
    ask(port, "D", 0, 0)
    held = last_two_d_times(emu, 1)  # World times at which the two D's were applied
    assert held >= 2.0
    moved = np.subtract(ask(port, "H"), start)
    assert np.all(np.abs(moved - 10 * PULSES_PER_S_PER_UNIT * held) <= 2)
    x1, y1, _ = emu.snapshot().robots[1].pose
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(0.08 * held, rel=1e-3)


def test_a_spin_in_place_turns_at_the_rate_the_wheel_base_predicts(emulator, serial_link):
    emu = emulator(QUIET, robots=1)
    robot = emu.lab.robots[0]
    port = serial_link(emu.urls[1])
    x0, y0, theta0 = emu.snapshot().robots[1].pose
    ask(port, "D", -10, 10)
    time.sleep(0.5)
    ask(port, "D", 0, 0)
    held = last_two_d_times(emu, 1)
    omega = 2 * 10 * robot.speed_unit_m_s / (2 * robot.half_axle_m)  # (v_r − v_l) / 2b
    x1, y1, theta1 = emu.snapshot().robots[1].pose
    assert float(wrap_angle(theta1 - theta0 - omega * held)) == pytest.approx(0.0, abs=1e-6)
    assert math.hypot(x1 - x0, y1 - y0) < 1e-9


@pytest.mark.slow
def test_proximity_rises_as_a_robot_approaches_another(emulator, serial_link):
    # Robot 1 at (0.50, 0.60) faces robot 2 at (0.65, 0.60), which faces +y (its left is −x).
    poses = np.array([[0.50, 0.60, 0.0], [0.65, 0.60, math.pi / 2]])
    emu = emulator(QUIET, robots=2, poses=poses)
    mover, other = serial_link(emu.urls[1]), serial_link(emu.urls[2])
    ask(mover, "D", 5, 5)  # 4 cm/s; the 8 cm gap closes in 2 s
    front, left_of_other = [], []
    for _ in range(8):
        ir = ask(mover, "N")
        front.append(ir[2] + ir[3])
        left_of_other.append(ask(other, "N")[0])
        time.sleep(0.12)
    ask(mover, "D", 0, 0)
    assert emu.world.min_robot_distance() > 0.07  # stopped before touching
    assert front == sorted(front) and front[-1] > front[0] + 100
    assert left_of_other == sorted(left_of_other) and left_of_other[-1] > left_of_other[0] + 50


@pytest.mark.parametrize("end", [b"\r", b"\n", b"\r\n"])
def test_cr_lf_and_crlf_terminators_all_work(emulator, serial_link, end):
    emu = emulator(QUIET, "tcp", robots=1)
    port = serial_link(emu.urls[1])
    port.write(b"G,7,-8" + end + b"H" + end)
    assert port.read_until(b"\n") == b"g\r\n"
    assert port.read_until(b"\n") == b"h,7,-8\r\n"
    for byte in b"\r\n" + end + b"L,0,1" + end:  # byte by byte, after empty lines
        port.write(bytes([byte]))
    assert port.read_until(b"\n") == b"l\r\n"
    assert emu.snapshot().robots[1].leds == (1, 0)


BAD_LINES = [
    (b"garbage\r", kp.COMMAND_NOT_FOUND),
    (b"d,1,1\r", kp.COMMAND_NOT_FOUND),
    (b"\x00\xff\x80\r", kp.COMMAND_NOT_FOUND),
    (b"D,1\r", kp.PROTOCOL_ERROR),
    (b"D,1,2,3\r", kp.PROTOCOL_ERROR),
    (b"D,x,y\r", kp.PROTOCOL_ERROR),
    (b"D,1.5,1\r", kp.PROTOCOL_ERROR),
    (b"G,1\r", kp.PROTOCOL_ERROR),
    (b"C,1\r", kp.PROTOCOL_ERROR),
    (b"L,5,1\r", kp.PROTOCOL_ERROR),
    (b"J,1,2,3\r", kp.PROTOCOL_ERROR),
    (b"A,-1,0,0\r", kp.PROTOCOL_ERROR),
    (b"E,1\r", kp.PROTOCOL_ERROR),
    (b"D," + b"1" * 200 + b",1\r", kp.PROTOCOL_ERROR),
    (b"G," + b"5" * 5000 + b"\r", kp.PROTOCOL_ERROR),
    (b"T,1\r", kp.PROTOCOL_ERROR),
]


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_bad_lines_get_error_replies_and_change_nothing(emulator, serial_link, transport):
    emu = emulator(QUIET, transport, robots=1)
    port = serial_link(emu.urls[1])
    ask(port, "G", 100, 200)
    ask(port, "L", 0, 1)
    ask(port, "J", 12, 50, 13, 51)

    def state():
        snap = emu.snapshot().robots[1]
        fw = emu.firmware(1).state
        return (snap.pose, snap.encoders, snap.wheel_units, snap.leds, snap.mode,
                fw.profile, fw.speed_pid, fw.position_pid, fw.move)  # fmt: skip

    before = state()
    for line, reply in BAD_LINES:
        port.write(line)
        assert port.read_until(b"\n") == reply, line
    assert state() == before
    counters = emu.snapshot().robots[1].counters
    assert counters["error_replies"] == len(BAD_LINES)
    assert ask(port, "H") == (100, 200)  # and the link still works


def test_speeds_are_clamped_by_the_firmware_to_127_units_as_on_a_real_robot(emulator, serial_link):
    """The controller's ±0.15 m/s is no limit of the robot: D,127 drives at 127 units ≈ 1 m/s."""
    emu = emulator(QUIET, robots=1)
    port = serial_link(emu.urls[1])
    port.write(b"D,500,-500\r")
    assert port.read_until(b"\n") == b"d\r\n"
    snap = emu.snapshot().robots[1]
    assert snap.wheel_units == (127, -127)
    assert snap.wheel_speeds == pytest.approx((1.016, -1.016))  # the physical limit
    assert ask(port, "E") == (127, -127)
    assert ask(port, "K")[2] == 0  # nothing held the wheel back
    ask(port, "D", 60, 20)
    assert ask(port, "E") == (60, 20)  # far above the controller's 18 units


def test_a_slower_robot_is_clamped_by_its_wheels_below_the_firmware_limit(emulator, serial_link):
    emu = emulator({"robot_defaults": {"wheel_speed_physical_max_m_s": 0.4}}, robots=1)
    port = serial_link(emu.urls[1])
    ask(port, "D", 127, -127)
    snap = emu.snapshot().robots[1]
    assert snap.wheel_units == (127, -127)
    assert snap.wheel_speeds == pytest.approx((0.4, -0.4))
    assert ask(port, "E") == (50, -50)  # measured: 0.4 m/s is 50 units
    assert ask(port, "K")[2] == 127 - 50  # the speed controller's error


def test_position_mode_follows_the_j_trapezoid_and_stops_on_target(emulator):
    emu = emulator(QUIET, robots=1, realtime=False)
    assert emu.handle_line(1, b"J,15,64,15,64") == b"j\r\n"
    assert emu.handle_line(1, b"C,1000,-1000") == b"c\r\n"
    v_max, acc = 15 * 100.0, 64 / 256 / 0.01**2  # pulses/s, pulses/s²
    for t in (0.3, 0.6, 0.9, 1.2):
        emu.step(t - emu.world.t)
        expected = trapezoid(1000.5, v_max, acc, t)
        left, right = emu.world.encoders(0)
        assert abs(left - expected) <= 1 and abs(right + expected) <= 1.5
    emu.step(0.3)
    assert emu.handle_line(1, b"H") == b"h,1000,-1000\r\n"
    assert emu.handle_line(1, b"K") == b"k,1,1,0,1,1,0\r\n"
    assert emu.snapshot().robots[1].wheel_speeds == (0.0, 0.0)


@pytest.mark.slow
def test_position_mode_over_a_pty_reaches_the_target(emulator, serial_link):
    emu = emulator(QUIET, robots=1)
    port = serial_link(emu.urls[1])
    ask(port, "G", 2**31 - 100, 0)
    ask(port, "C", -(2**31) + 200, -300)  # the short way: +300 pulses through the wrap
    assert wait_for(lambda: ask(port, "K")[0::3] == (1, 1), timeout_s=20)
    assert ask(port, "H") == (-(2**31) + 200, -300)
    assert ask(port, "E") == (0, 0)


def test_a_new_tcp_connection_replaces_the_old_one(emulator, serial_link):
    emu = emulator(QUIET, "tcp", robots=1)
    first = serial_link(emu.urls[1], timeout=0.5)
    assert ask(first, "B") == ("5.02", "5.01")
    second = serial_link(emu.urls[1])
    assert ask(second, "B") == ("5.02", "5.01")
    first.write(b"B\r")
    with contextlib.suppress(serial.SerialException):  # pyserial may report the closed socket
        assert first.read_until(b"\n") == b""


@pytest.mark.slow
def test_a_pty_disconnect_goes_silent_keeps_driving_and_comes_back(emulator, serial_link):
    emu = emulator(QUIET, robots=1)
    port = serial_link(emu.urls[1], timeout=0.3)
    ask(port, "D", 10, 10)
    emu.inject(1, disconnect_for_s=0.8)
    port.write(b"D,0,0\r")  # lost: the robot must keep its speed
    assert port.read_until(b"\n") == b""
    snap = emu.snapshot().robots[1]
    assert not snap.connected and snap.wheel_units == (10, 10)
    assert snap.counters["bytes_discarded"] >= 6
    assert wait_for(lambda: emu.snapshot().robots[1].connected)
    port.timeout = 2.0
    assert ask(port, "E") == (10, 10)
    assert ask(port, "D", 0, 0) == ()


@pytest.mark.slow
def test_a_tcp_disconnect_closes_and_refuses_then_serves_again(emulator, serial_link):
    emu = emulator(QUIET, "tcp", robots=1)
    url = emu.urls[1]
    port = serial_link(url, timeout=0.3)
    ask(port, "D", 10, 10)
    emu.disconnect(1, 1.0)
    assert wait_for(lambda: _refused(url), timeout_s=5)
    assert emu.snapshot().robots[1].wheel_units == (10, 10)  # no watchdog
    assert wait_for(lambda: emu.snapshot().robots[1].connected)
    assert wait_for(lambda: not _refused(url), timeout_s=5)
    again = serial_link(url)
    assert ask(again, "E") == (10, 10)


def _refused(url: str) -> bool:
    try:
        serial.serial_for_url(url, timeout=0.1).close()
    except serial.SerialException:
        return True
    return False


def test_a_reboot_stops_zeroes_goes_deaf_then_sends_its_banner(emulator, serial_link):
    emu = emulator(QUIET, robots=1)
    port = serial_link(emu.urls[1])
    ask(port, "G", 500, 500)
    ask(port, "D", 10, 10)
    ask(port, "L", 1, 1)
    emu.reboot(1)
    port.write(b"B\r")  # sent while booting: ignored
    banner = port.read_until(b"\n")
    assert banner.startswith(b"ROM of minirobot KHEPERA") and kp.is_reboot_banner(banner)
    snap = emu.snapshot().robots[1]
    assert snap.wheel_speeds == (0.0, 0.0) and snap.leds == (0, 0)
    assert snap.counters["reboots"] == 1 and not snap.booting
    assert ask(port, "H")[0] < 5  # counters restarted from zero
    assert ask(port, "E") == (0, 0)


def test_latency_and_byte_timing_delay_the_replies(emulator, serial_link):
    emu = emulator(QUIET, "tcp", robots=2)
    slow_radio, slow_wire = serial_link(emu.urls[1]), serial_link(emu.urls[2])
    emu.inject(1, latency_mean_s=0.03, latency_jitter_s=0.005)
    emu.inject(2, baud=9600)
    t = time.perf_counter()
    ask(slow_radio, "H")
    assert time.perf_counter() - t >= 0.025
    t = time.perf_counter()
    reply_bytes = len(kp.format_reply("N", *ask(slow_wire, "N")))
    assert time.perf_counter() - t >= 11 * (reply_bytes + 2) / 9600


def test_dropped_replies_still_apply_and_corrupted_ones_never_parse(emulator, serial_link):
    emu = emulator(QUIET, "tcp", robots=2)
    dropping, corrupting = serial_link(emu.urls[1], 0.3), serial_link(emu.urls[2], 0.3)
    emu.inject(1, drop_reply=1.0)
    dropping.write(b"D,4,4\r")
    assert dropping.read_until(b"\n") == b""
    snap = emu.snapshot().robots[1]
    assert snap.wheel_units == (4, 4) and snap.counters["replies_dropped"] == 1
    emu.inject(2, corrupt_byte=1.0)
    corrupting.write(b"H\r")
    received = corrupting.read(len(b"h,0,0\r\n"))
    assert len(received) == 7 and all(a != b for a, b in zip(received, b"h,0,0\r\n", strict=True))
    with pytest.raises(kp.ReplyError):
        kp.parse_reply("H", received)
    assert emu.snapshot().robots[2].counters["replies_corrupted"] == 1


def test_a_stall_holds_the_reply_back(emulator, serial_link):
    emu = emulator(QUIET, "tcp", robots=1)
    port = serial_link(emu.urls[1])
    emu.inject(1, stall_probability=1.0, stall_s=0.2)
    t = time.perf_counter()
    assert ask(port, "B") == ("5.02", "5.01")
    assert time.perf_counter() - t >= 0.2
    assert emu.snapshot().robots[1].counters["stalls"] == 1


def test_bad_fault_settings_are_refused(emulator):
    emu = emulator(QUIET, "tcp", robots=1)
    with pytest.raises(TypeError, match="unknown link setting"):
        emu.inject(1, drop_replies=0.5)
    with pytest.raises(ValueError, match="drop_reply is a probability"):
        emu.inject(1, drop_reply=2.0)
    with pytest.raises(ValueError, match="baud"):
        emu.inject(1, baud=1234)
    with pytest.raises(KeyError, match="no emulated robot 9"):
        emu.reboot(9)


def test_timed_faults_from_the_config_fire(emulator):
    faults = {"disconnect_at_s": 0.0, "disconnect_for_s": 0.5, "reboot_at_s": 0.1}
    emu = emulator({"robot_defaults": {"emulation": {"faults": faults}}}, "tcp", robots=2)
    assert wait_for(lambda: emu.snapshot().robots[2].counters["reboots"] == 1)
    snap = emu.snapshot().robots[1]
    assert snap.counters["disconnects"] == 1
    assert wait_for(lambda: emu.snapshot().robots[1].connected)


def test_a_link_path_gets_a_symlink_to_the_pty_removed_on_stop(emulator, serial_link, tmp_path):
    lab = load_config("paper")
    for robot in lab.robots:
        robot.link = str(tmp_path / "lab" / f"robot-{robot.id}")
    emu = emulator(lab, make_links=True)
    link = tmp_path / "lab" / "robot-3"
    assert emu.urls[3] == str(link) and link.is_symlink()
    assert os.readlink(link).startswith("/dev/pts/")
    assert ask(serial_link(str(link)), "H") == (0, 0)
    emu.stop()
    assert list((tmp_path / "lab").iterdir()) == []


def test_an_occupied_link_path_is_a_clear_error(emulator, tmp_path):
    lab = load_config("paper")
    occupied = tmp_path / "robot-1"
    occupied.write_text("not a pty")
    lab.robots[0].link = str(occupied)
    with pytest.raises(UserError, match=f"{occupied}: exists and is not a symlink"):
        emulator(lab, make_links=True)
