"""One lab, one address: the lab's commands, as real processes, reach a lab claimed on this
machine with no flag but ``--config``, and say so in one line when they cannot.

Each running lab here is what ``nsblab run`` makes of a lab file without endpoints: a router
session (the hub) on a loopback port, claimed in the runtime file of the lab's name, and a real
``ControllerNode`` on a session of its own connected to it. Two such labs run at once under
different names. The runtime directory is the test session's own (tests/conftest.py), which the
commands inherit through the environment.
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from nsblab.bus import Bus, EStop, PoseSet
from nsblab.bus.address import claim, release
from nsblab.config import load_config, resolve_config_path
from nsblab.controller.node import ControllerNode
from nsblab.recording.fileformat import open_recording
from nsblab.system.lab import free_port

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

NSBLAB = [sys.executable, "-P", "-m", "nsblab"]


def nsblab(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*NSBLAB, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def write_lab(folder: Path, name: str, **zenoh: Any) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text())
    data["lab"] = name
    data["zenoh"] = zenoh
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def unique_name() -> str:
    return f"r{uuid.uuid4().hex[:10]}"


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


class RunningLab:
    """A hub claimed under the lab's name, and a controller node connected to it."""

    def __init__(self, folder: Path) -> None:
        self.path = write_lab(folder, unique_name())
        self.lab = load_config(self.path)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        hub = {"mode": "router", "listen": [self.endpoint], "replace_endpoints": True}
        self.hub = Bus(self.lab, "hub", **hub)
        self.address = claim(self.lab.lab, self.endpoint, "test hub", str(self.path))
        self.controller_bus = self.connect("controller")
        self.controller = ControllerNode(self.lab, self.controller_bus)
        self.controller.start()

    def connect(self, node: str) -> Bus:
        """A node's session as the daemon starts it: connected to the hub, listening too (peers
        do not forward between two others; gossip through the hub meshes them)."""
        listen = ["tcp/127.0.0.1:0"]
        return Bus(self.lab, node, connect=[self.endpoint], listen=listen, replace_endpoints=True)

    def close(self) -> None:
        release(self.address)
        self.controller_bus.close()
        self.hub.close()


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[], RunningLab]]:
    """``running()`` → a new running lab of its own name, closed at the module's end."""
    folder = tmp_path_factory.mktemp("labs")
    labs: list[RunningLab] = []

    def start() -> RunningLab:
        labs.append(RunningLab(folder))
        return labs[-1]

    yield start
    for lab in reversed(labs):
        lab.close()


@pytest.fixture(scope="module")
def two(running: Callable[[], RunningLab]) -> tuple[RunningLab, RunningLab]:
    return running(), running()


@pytest.fixture
def not_running(tmp_path: Path) -> Path:
    """A lab file naming no endpoint whose lab nobody claimed."""
    return write_lab(tmp_path, unique_name())


def mission(lab: RunningLab, *action: str) -> subprocess.CompletedProcess[str]:
    return nsblab("mission", "--config", str(lab.path), *action)


# --- mission ----------------------------------------------------------------------------------


def test_mission_state_is_one_json_line_from_the_claimed_lab(two) -> None:
    first, _ = two
    done = mission(first, "state")
    assert done.returncode == 0, done.stderr
    state = json.loads(one_line(done.stdout))
    assert state["kind"] == "mission_state" and state["state"] == "waiting"
    assert state["accepted"] is True


def test_mission_start_is_accepted_once_then_refused_with_the_reason(two) -> None:
    first, second = two
    started = mission(first, "start")
    assert started.returncode == 0, started.stderr
    assert one_line(started.stdout) == "mission started: entrapping"
    assert first.controller.phase() == "entrapping"
    again = mission(first, "start")
    assert again.returncode == 1
    assert one_line(again.stderr) == (
        "nsblab mission: start refused: start has no effect in entrapping"
    )
    # The other lab's controller heard nothing of it.
    assert second.controller.phase() == "waiting"
    other = mission(second, "--timeout", "10", "state")
    assert json.loads(other.stdout)["state"] == "waiting"


def test_mission_target_inside_the_arena_moves_the_goal(two) -> None:
    _, second = two
    done = mission(second, "target", "1.2", "0.8")
    assert done.returncode == 0, done.stderr
    assert one_line(done.stdout).startswith("mission target moved to (1.2, 0.8) m")
    assert tuple(second.controller.mission.waypoints[-1]) == pytest.approx((1.2, 0.8))


@pytest.mark.parametrize("x, y", [("1.7", "0.5"), ("0.5", "-0.01"), ("nan", "1")])
def test_mission_target_outside_the_arena_is_refused_before_sending(two, x, y) -> None:
    _, second = two
    before = [tuple(p) for p in second.controller.mission.waypoints]
    done = mission(second, "target", x, y)
    assert done.returncode == 2
    line = one_line(done.stderr)
    assert "outside the arena" in line and "0 <= X <= 1.6 m, 0 <= Y <= 1.5 m" in line
    assert [tuple(p) for p in second.controller.mission.waypoints] == before


def test_mission_arguments_are_checked_and_described(not_running: Path) -> None:
    assert nsblab("mission", "--config", str(not_running), "stop", "now").returncode == 2
    assert nsblab("mission", "--config", str(not_running), "target", "1").returncode == 2
    assert nsblab("mission", "--config", str(not_running), "launch").returncode == 2
    helped = nsblab("mission", "--help")
    assert helped.returncode == 0
    for action in ("start", "pause", "resume", "stop", "state", "target"):
        assert f"    {action} " in helped.stdout
    assert "    mission " in nsblab("--help").stdout


def test_mission_stop_after_start_is_accepted(running: Callable[[], RunningLab]) -> None:
    """Needs the controller's "stop" action (issue 9, the controller side)."""
    lab = running()
    assert mission(lab, "start").returncode == 0
    stopped = mission(lab, "stop")
    assert stopped.returncode == 0, stopped.stderr
    assert one_line(stopped.stdout).startswith("mission stopped: ")
    assert not lab.controller.mission.drive


# --- e-stop -----------------------------------------------------------------------------------


def test_estop_reaches_the_claimed_labs_subscribers_only(two, wait_for) -> None:
    first, second = two
    heard: dict[str, list[EStop]] = {first.lab.lab: [], second.lab.lab: []}
    buses = [lab.connect("driver") for lab in two]
    try:
        for bus in buses:
            got = heard[bus.lab.lab]
            bus.subscribe(bus.keys.estop, EStop, lambda m, k, got=got: got.append(m))
        done = nsblab("estop", "--config", str(first.path), "--by", "tester")
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: len(heard[first.lab.lab]) == 5)
        assert all(s.engaged and s.by == "tester" for s in heard[first.lab.lab])
        reset = nsblab("estop", "--config", str(first.path), "--reset")
        assert reset.returncode == 0, reset.stderr
        assert wait_for(lambda: len(heard[first.lab.lab]) == 10)
    finally:
        for bus in buses:
            bus.close()
    assert heard[second.lab.lab] == []
    assert first.controller.estop is False and second.controller.estop is False


# --- record and replay ------------------------------------------------------------------------


def test_record_and_replay_reach_the_claimed_lab(two, tmp_path: Path, wait_for) -> None:
    first, _ = two
    out = tmp_path / "run.mcap"
    recorder = subprocess.Popen(
        [*NSBLAB, "record", "--config", str(first.path), "--out", str(out), "--duration", "4"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    vision = first.connect("vision")
    try:
        publisher = vision.publisher(vision.keys.poses, PoseSet)
        assert recorder.stderr is not None
        ready, _, _ = select.select([recorder.stderr], [], [], 30)
        assert ready and "recording nsblab/" in recorder.stderr.readline()
        time.sleep(0.5)  # its subscription reaches the hub
        for seq in range(3):
            publisher.put(PoseSet(seq=seq, stamp=time.time(), robots=[]))
        stdout, stderr = recorder.communicate(timeout=30)
        assert recorder.returncode == 0, stderr
        assert "pose_set 3" in stdout
        with open_recording(out) as recording:
            assert recording.lab is not None and recording.lab.lab == first.lab.lab

        # The recording's own lab name, claimed here: the replay needs no flag at all.
        seqs: list[int] = []
        vision.subscribe(vision.keys.poses, PoseSet, lambda m, k: seqs.append(m.seq))
        replayed = nsblab("replay", str(out), "--speed", "4", "--wait", "10")
        assert replayed.returncode == 0, replayed.stderr
        assert wait_for(lambda: seqs == [0, 1, 2])
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
        vision.close()


# --- a lab that cannot be reached -------------------------------------------------------------


@pytest.mark.parametrize(
    "command",
    [
        ["estop"],
        ["monitor", "--once"],
        ["monitor", "--json"],
        ["monitor", "--once", "--json"],
        ["mission", "state"],
        ["mission", "start"],
        ["record", "--out", "never.mcap"],
    ],
    ids=" ".join,
)
def test_a_lab_not_running_is_one_line_and_non_zero(not_running: Path, command) -> None:
    name = load_config(not_running).lab
    done = nsblab(*command[:1], "--config", str(not_running), *command[1:])
    assert done.returncode == 2
    assert f"lab {name!r} is not running on this machine" in one_line(done.stderr)
    assert done.stdout == ""
    assert not Path("never.mcap").exists()


@pytest.fixture
def silent(tmp_path: Path) -> Iterator[Path]:
    """A lab claimed (by this live process) at a loopback port nobody serves."""
    path = write_lab(tmp_path, unique_name())
    address = claim(load_config(path).lab, f"tcp/127.0.0.1:{free_port()}", "test", str(path))
    yield path
    release(address)


def test_a_claimed_lab_where_nothing_answers_is_one_line_and_exit_1(silent: Path) -> None:
    estop = nsblab("estop", "--config", str(silent))
    assert estop.returncode == 1
    assert "no subscriber of" in one_line(estop.stderr)
    once = nsblab("monitor", "--config", str(silent), "--once", "--json")
    assert once.returncode == 1 and once.stdout == ""
    assert "no node of lab" in one_line(once.stderr) and "test (pid" in once.stderr
    state = nsblab("mission", "--config", str(silent), "--timeout", "0.5", "state")
    assert state.returncode == 1 and state.stdout == ""
    assert "no answer from the controller" in one_line(state.stderr)
