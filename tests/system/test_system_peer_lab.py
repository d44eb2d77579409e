"""The emulated six-robot lab as real processes over Zenoh (peers meshed through a hub): the
mission, e-stop, a killed controller, a lost robot link and malformed traffic on every key.

One lab serves the whole module (starting Python processes costs seconds); the tests run in
file order and each leaves the lab running for the next.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from nsblab.bus.messages import (
    EStop,
    MissionCommand,
    PoseSet,
    RobotPose,
    SimFault,
    WheelCommand,
)
from nsblab.experiments.live import STAGES
from nsblab.system.demo import loop_line
from nsblab.system.lab import EmulatedLab
from tests.support.probe import SHORT_MISSION, Observer, kill, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

LOST = 6  # the robot whose link is cut


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedLab]:
    run = tmp_path_factory.mktemp("peer-lab")
    with EmulatedLab(run, "paper", SHORT_MISSION) as lab:  # the cameras' JPEG, as the demo
        yield lab


@pytest.fixture(scope="module")
def seen(lab: EmulatedLab) -> Observer:
    return Observer(lab.bus)


def _pid(lab: EmulatedLab, kind: str) -> int:
    child = next(c for c in lab.supervisor.children if c.spec.kind == kind)
    assert child.process is not None and child.process.poll() is None, f"{kind} not running"
    return child.process.pid


def test_six_robots_entrap_and_escort_within_v_max(lab: EmulatedLab, seen: Observer) -> None:
    v_max = min(r.v_max_m_s for r in lab.lab.robots)
    start = time.time()
    assert lab.mission("start").state == "entrapping"
    wait_until(lambda: lab.recorder.mission == "done", 90, "the mission to be done")
    telemetry = seen.telemetry_since(start)
    assert any(t.entrapped for t in telemetry), "the target was never entrapped"
    assert telemetry[-1].robots == seen.ids  # the whole team to the end
    truth = seen.truth_since(start)
    assert any(t.target_moving for t in truth), "the target was never escorted"
    goal = lab.lab.mission.waypoints[-1]
    x, y = truth[-1].target
    assert abs(x - goal.x) < 0.02 and abs(y - goal.y) < 0.02  # taken to its destination
    speeds = [s for t in truth for s in t.p_speeds]
    assert len(truth) > 100 and max(speeds) > 0.5 * v_max  # it really drove
    assert max(speeds) <= v_max + 1e-9, f"a robot went {max(speeds):.4f} m/s > v_max"


def test_the_run_reports_its_loop_figures(lab: EmulatedLab) -> None:
    """summary.json's ``loop``: the delay, late commands, every stage and the write jitter."""
    loop = lab.recorder.loop_figures()
    assert loop["actuation_delay_ms"] == pytest.approx(1e3 * lab.lab.controller.actuation_delay_s)
    late = loop["late_commands"]
    assert late["count"] >= 0 and 0 <= late["fraction"] <= 1 and late["expired"] >= 0
    stages = loop["stages_ms"]
    assert set(stages) == set(STAGES)
    assert all(s["median"] is not None and s["p99"] >= s["median"] for s in stages.values())
    # The pipeline fits inside the delay L: commands reach the driver ahead of their instant
    # and are held there, and only a small fraction arrive after it.
    assert stages["held"]["median"] > 10, stages["held"]
    assert late["written"] > 0 and late["fraction"] <= 0.02, late
    assert loop["jitter_ms"]["median"] is not None  # on-time writes against their instants
    line = loop_line(loop)
    assert line.startswith(f"delay {loop['actuation_delay_ms']:.0f} ms ({loop['compensation']}); ")
    assert f"late {late['count']} of {late['written']} " in line and "held" in line


def test_the_run_reports_the_cpu_of_every_node(lab: EmulatedLab) -> None:
    """summary.json's ``loop.cpu_cores``: every budget part of the lab, and their total."""
    cores = lab.measure_cpu()
    assert cores is not None, "no CPU figures after a mission"
    parts = {"cameras", "vision", "emulator", "driver", "controller", "supervisor"}
    assert set(cores["nodes"]) == parts, cores
    assert all(value > 0 for value in cores["nodes"].values()), cores  # each did some work
    assert cores["total"] == pytest.approx(sum(cores["nodes"].values()), abs=0.005)
    assert cores["total"] <= (os.cpu_count() or 1)  # CPU per wall second: never above the cores


def test_a_paused_mission_is_reported_paused_and_resumes(lab: EmulatedLab, seen: Observer) -> None:
    before = lab.mission("state").state
    assert before != "paused"
    paused_at = time.time()
    assert lab.mission("pause").state == "paused"
    wait_until(
        lambda: any(t.mission == "paused" for t in seen.telemetry_since(paused_at)),
        10,
        "telemetry saying paused",
    )
    assert lab.mission("resume").state == before
    resumed_at = time.time()
    wait_until(
        lambda: any(t.mission == before for t in seen.telemetry_since(resumed_at)),
        10,
        f"telemetry saying {before} again",
    )


def test_estop_stops_every_robot_at_once_and_latches(lab: EmulatedLab, seen: Observer) -> None:
    lab.mission("move_target", target={"x": 0.80, "y": 1.10})  # the team drives again
    seen.wait_moving()
    pressed = time.time()
    lab.bus.put(lab.bus.keys.estop, EStop(engaged=True, by="test", stamp=pressed))
    first_still = wait_until(
        lambda: next((t for t in seen.truth_since(pressed) if t.still(seen.ids, seen.ids)), None),
        5,
        "every robot at 0 after the e-stop",
    )
    latency = first_still.stamp - pressed
    print(f"e-stop → all wheels 0 in the emulator's world: {latency * 1e3:.0f} ms")
    assert latency <= 0.1
    # Latched: the controller keeps commanding, the robots stay at 0 until the reset.
    time.sleep(1.0)
    assert len(seen.commands_since(first_still.stamp)) > 6
    held = seen.truth_since(first_still.stamp)
    assert len(held) > 10 and all(t.still(seen.ids, seen.ids) for t in held)
    assert all(seen.last_state(i).stopped == "e-stop" for i in seen.ids)
    # A driver restarted during the e-stop never heard it: the controller holds the robots.
    restarted = time.time()
    kill(_pid(lab, "driver"))
    wait_until(lambda: (lab.supervisor.poll(), lab.recorder.links_up() == set(seen.ids))[1]
               and all(s.stamp > restarted + 1 for s in map(seen.last_state, seen.ids)),
               30, "the restarted driver with every link up")  # fmt: skip
    wait_until(lambda: len(seen.truth_since(time.time() - 0.5)) > 10, 5, "truth")
    assert all(t.still(seen.ids, seen.ids) for t in seen.truth_since(restarted))
    reset = time.time()
    lab.bus.put(lab.bus.keys.estop, EStop(engaged=False, by="test", stamp=reset))
    wait_until(lambda: seen.any_moving(reset), 10, "the robots to drive again after the reset")


def test_killed_controller_leaves_no_robot_moving(lab: EmulatedLab, seen: Observer) -> None:
    seen.wait_moving()
    killed = time.time()
    kill(_pid(lab, "controller"))
    timeout = lab.lab.controller.command_timeout_periods * lab.lab.period_s
    wait_until(
        lambda: all(seen.last_state(i).stopped == "command timeout" for i in seen.ids),
        10,
        "every driver to stop its robot on the command timeout",
    )
    # The last command's instant (up to L after the kill), the timeout, the stop's round trip,
    # one truth period.
    settle = killed + lab.lab.controller.actuation_delay_s + timeout + 0.2
    wait_until(lambda: len(seen.truth_since(settle + 0.5)) > 0, 5, "truth after the timeout")
    after = seen.truth_since(settle)
    assert after and all(t.still(seen.ids, seen.ids) for t in after)
    assert "controller" not in lab.alive


def test_restarted_controller_rejoins_and_resumes_the_mission(
    lab: EmulatedLab, seen: Observer
) -> None:
    wait_until(
        lambda: (lab.supervisor.poll(), "controller" in lab.alive)[1], 30, "a new controller"
    )
    since = time.time()
    wait_until(
        lambda: len(seen.commands_since(since)) >= 12, 10, "commands from the new controller"
    )
    # The mission the killed controller ran (done by now, or still escorting) goes on.
    assert lab.mission("state").state in ("entrapping", "escorting", "done")
    assert lab.mission("move_target", target={"x": 0.80, "y": 1.10}).accepted
    seen.wait_moving()


def test_lost_link_is_reported_and_the_others_carry_on(lab: EmulatedLab, seen: Observer) -> None:
    others = [i for i in seen.ids if i != LOST]
    cut = time.time()
    reply = lab.bus.request(
        lab.bus.keys.sim_fault, SimFault(robot=LOST, disconnect_for_s=4.0, by="test"), SimFault
    )
    assert reply.robot == LOST
    wait_until(lambda: seen.last_state(LOST).link == "down", 10, f"robot {LOST} reported down")
    dropped = wait_until(
        lambda: next(
            (t for t in seen.telemetry_since(cut) if any(h.id == LOST for h in t.excluded)), None
        ),
        5,
        f"the controller to leave robot {LOST} out",
    )
    assert dropped.robots == others
    assert [h.reason for h in dropped.excluded if h.id == LOST] == ["link down"]
    later = time.time()
    wait_until(lambda: seen.any_moving(later, others), 10, "the other five to keep driving")
    assert all(seen.last_state(i).link == "up" for i in others)
    wait_until(
        lambda: set(others) <= {c.robot for c in seen.commands_since(later)},
        5,
        "commands for the other five",
    )
    wait_until(
        lambda: seen.last_state(LOST).link == "up", 20, f"robot {LOST} back (stop delivered)"
    )


def _garbage(lab: EmulatedLab) -> dict[str, list[bytes]]:
    """Per key: garbage bytes, a message of the wrong kind, out-of-range and broken values."""
    keys = lab.bus.keys
    wrong_kind = EStop(engaged=True, by="x", stamp=1.0).encode()  # never valid but on estop
    junk = [b"", b"\x00\xff\xfe garbage", b"{", b'{"v": 1, "kind": "nope"}', b"NSBF\x01"]
    far = json.loads(
        WheelCommand(robot=1, seq=1, stamp=1.0, capture_stamp=1.0, left=0, right=0).encode()
    )
    far.update(left=5.0, right=-1e308)
    poses = json.loads(
        PoseSet(seq=1, stamp=1.0, robots=[RobotPose(id=1, x=0, y=0, theta=0)]).encode()
    )
    bad_poses = [
        {**poses, "robots": [{**poses["robots"][0], "quality": 2.0}]},
        {**poses, "seq": -1},
    ]
    frame = b"NSBF\x01\x03\x04\x00" + b"\x00" * 16 + b"left" + b"\x10\x00\x10\x00" + b"\x00" * 5
    per_key = {
        keys.poses: [wrong_kind, *(json.dumps(p).encode() for p in bad_poses)],
        keys.estop: [b'{"v": 1, "kind": "estop", "engaged": "yes", "by": "x", "stamp": 1}'],
        keys.telemetry: [wrong_kind, b'{"v": 1, "kind": "telemetry"}'],
        keys.camera("left"): [wrong_kind, frame],
        keys.camera("right"): [b"NSBF\x01\x01\x05\x00" + b"\x00" * 16 + b"right" + b"notjpeg"],
        keys.truth: [wrong_kind],
        keys.vision_status: [wrong_kind],
        f"{keys.prefix}/robot/abc/cmd": [json.dumps(far).encode()],
    }
    for robot in (1, 2, 3):
        per_key[keys.cmd(robot)] = [wrong_kind, json.dumps({**far, "robot": robot}).encode()]
        per_key[keys.state(robot)] = [wrong_kind, b'{"v": 1, "kind": "robot_state", "link": 3}']
    return {key: junk + extra for key, extra in per_key.items()}


def test_malformed_messages_on_every_key_are_dropped_and_counted(
    lab: EmulatedLab, seen: Observer
) -> None:
    before = {n: lab.bus.stats_of(n) for n in ("driver", "controller", "vision", "emulator")}
    session: zenoh.Session = lab.bus.session
    for key, payloads in _garbage(lab).items():
        for payload in payloads:
            session.put(key, payload)
    for key in (lab.bus.keys.mission, lab.bus.keys.sim_fault):
        for payload in (b"\x00garbage", MissionCommand(action="state").encode()[:-3], b"{}"):
            replies = list(session.get(key, payload=payload, timeout=5.0))
            assert replies and all(r.err is not None for r in replies)  # refused, named
    expected = {
        "driver": ("wheel_command", "estop"),
        "controller": ("pose_set", "robot_state", "mission_command"),
        "vision": ("camera_frame",),
        "emulator": ("telemetry", "sim_fault"),
    }

    def counted() -> bool:
        after = {n: lab.bus.stats_of(n) for n in expected}
        return all(
            after[n].dropped.get(k, 0) > before[n].dropped.get(k, 0)
            for n, kinds in expected.items()
            for k in kinds
        )

    wait_until(counted, 10, "every node to count the malformed messages it dropped")
    # Nothing crashed: every node alive, poses flowing, every robot still commanded.
    assert {"driver", "controller", "vision", "emulator"} <= lab.alive
    assert all(c.process.poll() is None for c in lab.supervisor.children)
    assert all(lab.bus.stats_of(n).handler_errors == {} for n in expected)
    since = time.time()
    wait_until(
        lambda: {c.robot for c in seen.commands_since(since)} == set(seen.ids),
        10,
        "commands for every robot",
    )
    assert lab.recorder.poses_received > 0
    assert not any(seen.last_state(i).stopped == "e-stop" for i in seen.ids)
    log = Path(lab.run_dir / "nodes.log").read_text()
    assert "dropped invalid" in log and "Traceback" not in log


def test_killed_vision_starves_the_controller_and_the_drivers_stop(
    lab: EmulatedLab, seen: Observer
) -> None:
    """No poses → no commands → every driver's command timeout → every robot at 0."""
    seen.wait_moving()
    killed = time.time()
    kill(_pid(lab, "vision"))
    wait_until(
        lambda: all(seen.last_state(i).stopped == "command timeout" for i in seen.ids),
        10,
        "every driver to stop its robot without poses",
    )
    timeout = lab.lab.controller.command_timeout_periods * lab.lab.period_s
    settle = killed + timeout + 0.2
    wait_until(lambda: len(seen.truth_since(settle + 0.5)) > 0, 5, "truth after the timeout")
    assert all(t.still(seen.ids, seen.ids) for t in seen.truth_since(settle))
    assert not seen.commands_since(settle)  # the controller only answers pose sets
