"""The real monitor app, driven headless by textual's pilot, against a live emulated mission.

One emulated lab (emulator, vision, controller, driver as processes over Zenoh) for the module,
its mission started. Robot 3 is configured to lose its serial link ``DISCONNECT_AT_S`` after the
emulator starts (for ten minutes); the link test runs last and waits for it. What the keys do to
the robots is judged on the emulator's true world (``sim/truth``), not on what the monitor says.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest
import yaml

from nsblab.bus.messages import PoseSet, SimFault
from nsblab.monitor.app import MonitorApp, RobotDetail
from nsblab.monitor.client import MonitorClient
from nsblab.system.lab import EmulatedLab
from tests.support.probe import LONG_MISSION

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

DROPPED = 3
IDS = (1, 2, 3, 4, 5, 6)
RATE_RANGE = (12.9, 15.7)  # Hz: 1/0.07 = 14.3 ± 10 % (the monitor's rate is over a window)
WAIT_S = 10.0  # bound of every wait for an effect (the machine is shared and loaded)

Scenario = Callable[[MonitorApp, object], Awaitable[None]]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    # The long mission: the team still drives when the last key is pressed, on a slow machine too.
    with EmulatedLab(tmp_path_factory.mktemp("monitor-lab"), "paper", LONG_MISSION) as lab:
        assert lab.mission("start").accepted
        yield lab


@pytest.fixture(scope="module")
def client(lab):
    with MonitorClient(lab.lab) as client:
        yield client


def run_app(client: MonitorClient, scenario: Scenario) -> None:
    async def main() -> None:
        app = MonitorApp(client)
        async with app.run_test(size=(150, 48)) as pilot:
            await scenario(app, pilot)

    asyncio.run(main())


async def until(pilot, condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s:.0f} s: {what}; shown: {shown(pilot.app)}")
        await pilot.pause(0.1)


def shown(app: MonitorApp) -> str:
    """What the rows and alerts say, for a failure message."""
    snap = app.snapshot
    rows = [f"{r.id}: {r.rate_hz:.1f} Hz {r.link} {r.stopped!r}" for r in snap.robots]
    return f"{rows}, alerts {[a.text for a in snap.alerts]}, mission {snap.header.mission}"


def cell(app: MonitorApp, robot: int, column: str) -> str:
    return str(app.query_one("#robots").get_cell(str(robot), column))


def wheels_since(lab: EmulatedLab, since: float) -> list[list[float]] | None:
    """The true wheel speeds of a truth message sent after ``since`` (None until one is)."""
    truth = lab.recorder.truth
    return truth.wheel_speeds if truth is not None and truth.stamp > since else None


def all_stopped(lab: EmulatedLab, since: float) -> bool:
    wheels = wheels_since(lab, since)
    return wheels is not None and all(w == [0.0, 0.0] for w in wheels)


def some_moving(lab: EmulatedLab, since: float) -> bool:
    wheels = wheels_since(lab, since)
    return wheels is not None and any(w != [0.0, 0.0] for w in wheels)


def pose_rate(stamps: list[float]) -> float:
    """The rate of the pose stream as the test itself sees it: (n − 1) / span, last 2 s."""
    recent = [t for t in stamps if t >= time.time() - 2.0]
    return (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 else 0.0


def test_every_robot_row_with_its_pose_rate(lab, client):
    stamps: list[float] = []
    lab.bus.subscribe(lab.bus.keys.poses, PoseSet, lambda poses, key: stamps.append(poses.stamp))

    async def scenario(app: MonitorApp, pilot) -> None:
        def rates_ok() -> bool:
            # Near 14.3 Hz — every pose set of the lab — and what the stream does.
            rates = [float(cell(app, i, "rate Hz").split("/")[0]) for i in IDS]
            truth = pose_rate(stamps)
            return all(
                RATE_RANGE[0] <= r <= RATE_RANGE[1] and abs(r - truth) <= 0.15 * truth
                for r in rates
            ) and all(cell(app, i, "link") == "up" for i in IDS)

        await until(pilot, rates_ok, f"every row at {RATE_RANGE} Hz with its link up")
        table = app.query_one("#robots")
        assert [str(k.value) for k in table.rows] == [str(i) for i in IDS]
        assert all(cell(app, i, "rate Hz").endswith("/14.3") for i in IDS)
        header = str(app.query_one("#header").content)
        assert "paper" in header and "e-stop released" in header
        await until(pilot, lambda: app.snapshot.vision.cameras, "a vision status (1 s period)")
        snap = app.snapshot
        assert {"emulator", "vision", "controller", "driver"} <= set(snap.header.nodes)
        assert snap.header.mission in ("entrapping", "escorting")
        assert [c.camera for c in snap.vision.cameras] == ["left", "right"]
        assert snap.controller.tasks[0] == "obstacle_avoidance" and snap.controller.cycle_s

    run_app(client, scenario)


def test_robot_detail_view(lab, client):
    async def scenario(app: MonitorApp, pilot) -> None:
        await pilot.press("down", "enter")  # the second row: robot 2
        await until(pilot, lambda: isinstance(app.screen, RobotDetail), "the detail view")
        detail = app.screen
        assert detail.robot_id == 2
        await until(  # the view's widgets mount after the screen is shown
            pilot,
            lambda: bool(detail.query("#speed")) and len(detail.query_one("#speed").data or []) > 5,
            "a speed history",
        )
        text = str(detail.query_one("#detail").content)
        assert text.startswith("robot 2") and "odometry  L " in text and "link      up" in text
        assert sum(line.startswith("IR") for line in text.splitlines()) == 8
        await pilot.press("escape")
        await until(pilot, lambda: not isinstance(app.screen, RobotDetail), "back to the table")

    run_app(client, scenario)


def test_pause_key_holds_the_robots_and_resume_releases_them(lab, client):
    async def scenario(app: MonitorApp, pilot) -> None:
        now = time.time()
        await until(pilot, lambda: some_moving(lab, now), "the team moving")
        pressed = time.time()
        await pilot.press("p")
        await until(pilot, lambda: app.snapshot.header.paused, "the mission paused")
        await until(pilot, lambda: "(paused)" in str(app.query_one("#header").content), "shown")
        await until(pilot, lambda: all_stopped(lab, pressed), "every robot stopped (truth)")
        pressed = time.time()
        await pilot.press("p")
        await until(pilot, lambda: not app.snapshot.header.paused, "the mission resumed")
        await until(pilot, lambda: some_moving(lab, pressed), "the team moving again (truth)")

    run_app(client, scenario)


def test_estop_key_stops_the_emulated_robots_and_reset_releases(lab, client):
    async def scenario(app: MonitorApp, pilot) -> None:
        now = time.time()
        await until(pilot, lambda: some_moving(lab, now), "the team moving")
        pressed = time.time()
        await pilot.press("e")
        await until(pilot, lambda: all_stopped(lab, pressed), "every wheel at 0 (truth)")
        await until(
            pilot,
            lambda: all(app.snapshot.robot(i).stopped == "e-stop" for i in IDS),
            "the drivers report the e-stop",
        )
        snap = app.snapshot
        assert snap.header.estop and snap.header.estop_by == "monitor"
        assert snap.alerts[0].kind == "estop"
        assert "e-stop engaged by monitor" in str(app.query_one("#alert-lines").content)
        pressed = time.time()
        await pilot.press("r")
        await until(pilot, lambda: not app.snapshot.header.estop, "the e-stop released")
        await until(pilot, lambda: some_moving(lab, pressed), "the team moving again (truth)")

    run_app(client, scenario)


def test_an_invalid_message_is_dropped_and_alerted(lab, client):
    async def scenario(app: MonitorApp, pilot) -> None:
        lab.bus.session.put(lab.bus.keys.poses, b'{"v": 1, "kind": "pose_set", "seq": -1}')
        await until(
            pilot,
            lambda: any(a.subject == "bus" for a in app.snapshot.alerts),
            "a dropped-message alert",
        )
        assert app.snapshot.dropped.get("pose_set", 0) >= 1
        assert "messages dropped (pose_set" in str(app.query_one("#alert-lines").content)

    run_app(client, scenario)


def test_once_and_json_without_a_terminal(lab, tmp_path):
    # --json through an explicit --connect: a lab file with no endpoint of its own
    data = yaml.safe_load(lab.lab_path.read_text(encoding="utf-8"))
    data["zenoh"]["connect"] = []
    bare = tmp_path / "bare.yaml"
    bare.write_text(yaml.safe_dump(data), encoding="utf-8")
    base = [sys.executable, "-m", "nsblab", "monitor"]
    once = subprocess.Popen(
        [*base, "--config", str(lab.lab_path), "--once"], stdout=subprocess.PIPE, text=True
    )
    lines = subprocess.Popen(
        [*base, "--config", str(bare), "--connect", lab.endpoint, "--json", "--duration", "3"],
        stdout=subprocess.PIPE,
        text=True,
    )
    once_out, _ = once.communicate(timeout=60)
    json_out, _ = lines.communicate(timeout=60)
    assert once.returncode == 0 and lines.returncode == 0
    rows = [line for line in once_out.splitlines() if line.startswith("│ ")]
    assert [r.split("│")[1].strip() for r in rows[:6]] == [str(i) for i in IDS]
    assert all("up" in r and "/14.3" in r for r in rows[:6])
    assert "nodes:" in once_out and "controller" in once_out and "cameras" in once_out
    records = [json.loads(line) for line in json_out.splitlines()]
    assert len(records) >= 2
    last = records[-1]
    assert last["header"]["lab"] == "paper" and "controller" in last["header"]["nodes"]
    assert [r["id"] for r in last["robots"]] == list(IDS)
    assert all(r["pose"] is not None and r["rate_hz"] > 5 for r in last["robots"])


def test_a_dropped_link_turns_to_an_alert(lab, client):
    async def scenario(app: MonitorApp, pilot) -> None:
        fault = SimFault(robot=DROPPED, disconnect_for_s=600.0, by="test")
        lab.bus.request(lab.bus.keys.sim_fault, fault, SimFault)
        await until(
            pilot,
            lambda: cell(app, DROPPED, "link") == "down",
            f"robot {DROPPED}'s link shown down",
        )
        await until(
            pilot,
            lambda: f"robot {DROPPED}: link down" in str(app.query_one("#alert-lines").content),
            "the alert shown",
        )

        def only_dropped_down() -> bool:
            down = {a.subject for a in app.snapshot.alerts if a.kind == "link_down"}
            others_up = all(cell(app, i, "link") == "up" for i in IDS if i != DROPPED)
            return down == {f"robot {DROPPED}"} and others_up

        # another link may blink under load (a missed reply); robot 3's stays down
        await until(pilot, only_dropped_down, f"only robot {DROPPED} alerted")

    run_app(client, scenario)


def test_bad_arguments_are_one_line_errors(capsys):
    from nsblab.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["monitor", "--stale-frames", "0"])
    assert exit_info.value.code == 2
    assert "--stale-frames: must be >= 1, got 0" in capsys.readouterr().err
    assert main(["monitor", "--config", str(Path("/nonexistent/lab.yaml")), "--once"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nsblab monitor: error:") and "\n" not in err
    assert main(["monitor", "--config", "paper"]) == 2  # captured: no terminal to draw on
    assert "use --once or --json" in capsys.readouterr().err
