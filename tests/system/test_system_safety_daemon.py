"""``nsblab run`` operated as people do, on a lab file that names no Zenoh endpoint (the
documented one-machine set-up), in a terminal of its own: the lab's other commands reach it by
``--config`` alone, a second daemon is refused, a killed driver's robots are stopped by the
daemon at once, a killed controller resumes its mission, the e-stop reads as such, and closing
the terminal stops every robot and every process.

One daemon serves the module (starting it costs seconds); the tests run in file order and each
leaves the lab running for the next, the last one closes its terminal. Everything is judged on
the emulator's true world and the process table.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator

import pytest

from nsblab.bus.address import address_file, lookup
from nsblab.system.supervisor import nsblab_command
from tests.support.probe import DaemonLab, first_still, lab_processes, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

NODES = "emulator,vision,controller,driver"
ESTOP = "stopped (e-stop)"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonLab]:
    daemon = DaemonLab.start(tmp_path_factory.mktemp("safety-daemon"), NODES)
    try:
        yield daemon
    finally:
        daemon.close()


def _start_moving(lab: DaemonLab) -> None:
    state = lab.mission_state()["state"]
    if state in ("waiting", "stopped", "done"):
        assert lab.nsblab("mission", "start").returncode == 0
    elif state == "paused":
        assert lab.nsblab("mission", "resume").returncode == 0
    lab.seen.wait_moving()


def test_mission_commands_reach_the_daemon_by_its_lab_file_alone(lab: DaemonLab) -> None:
    assert lab.mission_state()["state"] == "waiting"
    started = lab.nsblab("mission", "start")
    assert started.returncode == 0, started.stderr
    lab.seen.wait_moving()
    again = lab.nsblab("mission", "start")
    assert again.returncode == 1  # not accepted: the mission runs already


def test_the_monitor_reaches_the_daemon_by_its_lab_file_alone(lab: DaemonLab) -> None:
    result = lab.nsblab("monitor", "--once", "--json")
    assert result.returncode == 0, result.stderr
    snapshot = json.loads(result.stdout)
    robots = {r["id"]: r for r in snapshot["robots"]}
    assert set(robots) == set(lab.seen.ids)
    assert all(r["link"] == "up" for r in robots.values()), robots


def test_estop_reaches_the_daemon_reads_as_such_and_resets_to_the_phase(lab: DaemonLab) -> None:
    seen = lab.seen
    assert lab.mission_state()["state"] in ("entrapping", "escorting")
    engaged_at = time.time()
    try:
        result = lab.nsblab("estop")
        returned_at = time.time()
        assert result.returncode == 0, result.stderr
        still = wait_until(lambda: first_still(seen, engaged_at), 5, "every wheel at 0")
        # At 0 before the command even returned (it repeats the e-stop for 0.1 s).
        assert still.stamp < returned_at + 0.5, f"at 0 {still.stamp - returned_at:.2f} s late"
        # The controller keeps publishing telemetry, reading e-stop and commanding zeros.
        latched = wait_until(
            lambda: (
                [t for t in seen.telemetry_since(returned_at) if t.mission == ESTOP][-3:]
                if len(seen.telemetry_since(returned_at)) >= 3
                else None
            ),
            5,
            "telemetry in e-stop",
        )
        assert all(t.mission == ESTOP for t in seen.telemetry_since(returned_at)[-3:])
        assert all(v == 0.0 for t in latched for wheels in t.wheel_speeds for v in wheels)
        assert lab.mission_state()["state"] == "stopped (e-stop)"
        assert not seen.any_moving(time.time() - 0.5)
        # The phase the e-stop froze: the last cycle before the first one in e-stop (the mission
        # may have entrapped while the command started).
        cycles = seen.telemetry_since(engaged_at - 2.0)
        first = next(k for k, t in enumerate(cycles) if t.mission == ESTOP)
        phase = cycles[first - 1].mission
    finally:
        reset = lab.nsblab("estop", "--reset")
    assert reset.returncode == 0, reset.stderr
    wait_until(lambda: lab.mission_state()["state"] == phase, 5, f"the mission back in {phase}")
    seen.wait_moving()


def test_a_second_daemon_of_the_lab_is_refused_and_the_first_carries_on(lab: DaemonLab) -> None:
    second = subprocess.run(
        nsblab_command("run", "--config", str(lab.config), "--nodes", NODES),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert second.returncode == 2
    assert "already running" in second.stderr and str(lab.terminal.process.pid) in second.stderr
    lab.seen.wait_moving()  # the robots still driven by the first
    assert lookup(lab.lab.lab).pid == lab.terminal.process.pid


def test_a_killed_driver_s_robots_are_stopped_by_the_daemon(lab: DaemonLab) -> None:
    seen = lab.seen
    _start_moving(lab)
    driver = lab.node_pid("driver")
    assert driver is not None
    killed_at = time.time()
    os.kill(driver, signal.SIGKILL)
    still = wait_until(lambda: first_still(seen, killed_at), 5, "every wheel at 0")
    # The goal (0.3 s, bench/safety.py) is well inside this; before, nothing stopped them
    # until the restarted driver came back, 1.3 s later.
    assert still.stamp - killed_at < 1.0, f"wheels at 0 only {still.stamp - killed_at:.2f} s on"
    wait_until(lambda: lab.node_pid("driver") not in (None, driver), 30, "a restarted driver")
    since = time.time()
    wait_until(lambda: seen.any_moving(since), 30, "the team driven again")


def test_a_killed_controller_resumes_the_mission_where_it_was(lab: DaemonLab) -> None:
    _start_moving(lab)
    before = lab.mission_state()
    assert before["state"] in ("entrapping", "escorting")
    controller = lab.node_pid("controller")
    assert controller is not None
    os.kill(controller, signal.SIGKILL)
    wait_until(lambda: lab.node_pid("controller") not in (None, controller), 30, "a restart")
    after = wait_until(
        lambda: (s := lab.nsblab("mission", "state")).returncode == 0 and json.loads(s.stdout),
        30,
        "the restarted controller's answer",
    )
    assert after["state"] in ("entrapping", "escorting", "done")
    assert after["state"] != "waiting"
    assert after["goal"] == before["goal"]
    assert after["elapsed_s"] >= before["elapsed_s"]


def test_closing_the_terminal_stops_every_robot_and_every_process(lab: DaemonLab) -> None:
    seen = lab.seen
    _start_moving(lab)
    closed_at = time.time()
    lab.terminal.close()
    assert lab.terminal.process.wait(30) == 0
    last = seen.truth_since(closed_at)[-1]  # the emulator's final truth, after the drivers
    assert last.still(seen.ids, seen.ids), f"wheels at exit: {last.wheel_speeds}"
    wait_until(lambda: not lab_processes(str(lab.run_dir)), 5, "no process of the lab left")
    assert not address_file(lab.lab.lab).exists()
