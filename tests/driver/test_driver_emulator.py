"""The driver against the running emulator, over real pseudo-terminals and TCP sockets.

What really happened is read from the emulator (``snapshot``, ``history``), never from the link.
"""

from __future__ import annotations

import time

import pytest

from nsblab.driver.client import Khepera, SpeedOutOfRangeError, Team
from nsblab.driver.link import PortOpenError

QUIET = {"robot_defaults": {"emulation": {"ir_noise": 0.0}}}


def wait_for(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_every_client_method_round_trips(emulator, transport):
    emu = emulator(QUIET, transport, robots=2)
    robot = emu.lab.robot(1)
    with Khepera(robot, emu.urls[1], timeout_s=0.5) as k:
        assert k.version_info == ("5.02", "5.01") == k.version()
        assert k.set_speed(0.08, -0.04) == (10, -5)
        assert emu.snapshot().robots[1].wheel_units == (10, -5)
        assert k.read_speed() == pytest.approx((0.08, -0.04))
        k.stop()
        assert emu.snapshot().robots[1].wheel_units == (0, 0)
        k.set_position(1200, -340)
        assert k.read_position() == (1200, -340) == emu.snapshot().robots[1].encoders
        ir = k.proximity()
        assert len(ir) == 8 and all(0 <= v <= 1023 for v in ir)
        assert len(k.ambient()) == 8
        assert 0 <= k.adc(5) <= 1023
        k.led(1, "on")
        k.led(0, "toggle")
        assert emu.snapshot().robots[1].leds == (1, 1)
        k.move_to(1300, -240)
        assert wait_for(lambda: k.read_position() == (1300, -240))
        k.set_speed(0.04, 0.04)
        stats = k.stats()
        assert stats.failed == stats.retried == stats.rejected == 0
        assert stats.confirmed == stats.sent
    # Closing the client stops the robot.
    assert emu.snapshot().robots[1].wheel_units == (0, 0)
    applied = [(h.cmd, h.args) for h in emu.history(1)]
    assert applied[0] == ("B", ()) and applied[-1] == ("D", (0, 0))


@pytest.mark.slow
def test_six_robots_driven_at_once_from_one_process(emulator):
    emu = emulator(QUIET, "tcp", robots=6)
    team = Team(emu.lab, urls=emu.urls, timeout_s=1.0)
    with team:
        ids = sorted(team.clients)
        assert len(ids) == 6
        for k in range(1, 11):
            commands = {i: (0.008 * ((i + k) % 7), -0.008 * ((i * k) % 5)) for i in ids}
            assert team.send_round(commands) == dict.fromkeys(ids, True)
            truth = emu.snapshot().robots
            for i in ids:
                assert truth[i].wheel_units == ((i + k) % 7, -((i * k) % 5))
        # All six requests of a round are out before the first reply can be back: with a
        # 0.5 s reply latency, a sequential round would apply them ≥ 5 × 0.5 s apart.
        for i in ids:
            emu.inject(i, latency_mean_s=0.5)
        assert all(team.send_round(dict.fromkeys(ids, (0.04, 0.04))).values())
        applied_at = [emu.history(i)[-1].t for i in ids]
        assert max(applied_at) - min(applied_at) < 0.5
        states = team.states()
        assert all(s.up and s.last_speed_units == (5, 5) for s in states.values())
        assert all(team.stop_all().values())
    truth = emu.snapshot().robots
    assert all(truth[i].wheel_units == (0, 0) for i in ids)


def test_team_refuses_a_round_with_an_out_of_range_speed(emulator):
    emu = emulator(QUIET, "pty", robots=3)
    with Team(emu.lab, urls=emu.urls, timeout_s=1.0) as team:
        before = {i: len(emu.history(i)) for i in team.clients}
        with pytest.raises(SpeedOutOfRangeError) as err:
            team.send_round({1: (0.05, 0.05), 2: (0.05, 0.16), 3: (0.0, 0.0)})
        assert str(err.value).startswith(f"robot 2 at {emu.urls[2]}: right wheel speed 0.16")
        assert {i: len(emu.history(i)) for i in team.clients} == before  # nothing sent at all


def test_team_connect_names_each_robot_that_fails(emulator, tmp_path):
    emu = emulator(QUIET, "pty", robots=3)
    urls = {**emu.urls, 3: str(tmp_path / "rfcomm9")}
    team = Team(emu.lab, urls=urls, timeout_s=0.2)
    with pytest.raises(PortOpenError, match=rf"^robot 3 at {tmp_path}/rfcomm9: cannot open port"):
        team.connect()
    # The robots that did connect were released (and stopped) again.
    assert all(not k.link.is_open for k in team.clients.values())
