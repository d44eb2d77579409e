"""Real Zenoh sessions on loopback: every kind over its key, queries, liveliness, and the
drop-and-count subscriber that survives malformed messages on every key."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from nsblab.bus import (
    Bus,
    BusError,
    CameraFrame,
    EStop,
    Message,
    MessageError,
    MissionCommand,
    MissionState,
    PoseSet,
    RobotPose,
    RobotState,
    Telemetry,
    WheelCommand,
)
from nsblab.config import Lab

PNG = b"\x89PNG\r\n\x1a\n" + bytes(64)
NOW = 1_700_000_000.0


def traffic(bus: Bus) -> list[tuple[str, Message]]:
    """One message of every published kind with the key it travels on."""
    keys = bus.keys
    return [
        (
            keys.poses,
            PoseSet(seq=1, stamp=NOW, robots=[RobotPose(id=3, x=0.5, y=0.6, theta=1.0)]),
        ),
        (
            keys.cmd(3),
            WheelCommand(robot=3, seq=1, stamp=NOW, capture_stamp=NOW, left=0.1, right=-0.1),
        ),
        (keys.state(3), RobotState(robot=3, stamp=NOW, link="up", rtt_s=0.01)),
        (
            keys.telemetry,
            Telemetry(
                seq=1,
                stamp=NOW,
                cycle_s=0.001,
                tasks=["centroid"],
                task_errors=[0.1],
                alpha=[1.0],
                robots=[3],
                velocity_norms=[[0.05]],
                mission="waiting",
            ),
        ),
        (keys.estop, EStop(engaged=True, by="test", stamp=NOW)),
        (
            keys.camera("left"),
            CameraFrame(camera="left", seq=1, stamp=NOW, encoding="png", data=PNG),
        ),
    ]


@pytest.fixture
def pair(make_lab: Callable[..., Lab], open_bus: Callable[..., Bus], endpoint) -> tuple[Bus, Bus]:
    """Two peers on loopback: ``a`` listens, ``b`` connects to it (scouting off)."""
    lab = make_lab()
    rendezvous = endpoint()
    a = open_bus(lab, "vision", listen=[rendezvous])
    b = open_bus(lab, "controller", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
    return a, b


def test_every_kind_travels_on_its_key(pair: tuple[Bus, Bus], wait_for) -> None:
    a, b = pair
    received: list[tuple[Message, str]] = []
    for key, message in traffic(a):
        b.subscribe(key, type(message), lambda m, k: received.append((m, k)))
    for key, message in traffic(a):
        publisher = a.publisher(key, type(message))
        assert publisher.wait_matching(5.0), key
        publisher.put(message)
    expected = [(m, k) for k, m in traffic(a)]
    assert wait_for(lambda: len(received) == len(expected))
    assert sorted(received, key=lambda r: r[1]) == sorted(expected, key=lambda r: r[1])
    assert b.stats.dropped == {} and sum(b.stats.received.values()) == len(expected)


def test_wildcard_subscription_reports_the_robot_key(pair: tuple[Bus, Bus], wait_for) -> None:
    a, b = pair
    seen: list[int] = []
    b.subscribe(b.keys.cmd_all, WheelCommand, lambda m, k: seen.append(b.keys.robot_id(k)))
    publisher = a.publisher(a.keys.cmd(7), WheelCommand)
    assert publisher.wait_matching(5.0)
    stop = {"seq": 0, "stamp": NOW, "capture_stamp": NOW, "left": 0.0, "right": 0.0}
    a.put(a.keys.cmd(2), WheelCommand(robot=2, **stop))
    publisher.put(WheelCommand(robot=7, **stop))
    assert wait_for(lambda: sorted(seen) == [2, 7])


def test_malformed_messages_on_every_key_are_dropped_and_counted(
    pair: tuple[Bus, Bus], wait_for
) -> None:
    a, b = pair
    got: dict[str, list[Message]] = {}
    for key, message in traffic(a):
        b.subscribe(key, type(message), lambda m, k: got.setdefault(k, []).append(m))
    estop_json = EStop(engaged=True, by="x", stamp=NOW).encode()
    garbage = [
        b"",
        b"\x00\xff garbage",
        b"NSBF\x01\x02",
        b'{"v": 1, "kind": "pose_set"}',
        json.dumps({"v": 99, "kind": "wheel_command"}).encode(),
        b"[" * 10_000,
    ]
    for key, message in traffic(a):  # every subscription has reached a before it puts
        assert a.publisher(key, type(message)).wait_matching(5.0), key
    # Blocking puts: the test is about the subscriber, so the transport must not drop a burst.
    block = zenoh.CongestionControl.BLOCK
    for key, message in traffic(a):
        for payload in garbage:
            a.session.put(key, payload, congestion_control=block)
        if not isinstance(message, EStop):
            a.session.put(key, estop_json, congestion_control=block)  # valid, but the wrong kind
    for key, message in traffic(a):
        # After all that, a valid one still gets through.
        a.session.put(key, message.encode(), congestion_control=block)
    assert wait_for(lambda: len(got) == len(traffic(a)))
    assert {k: ms for k, ms in got.items()} == {k: [m] for k, m in traffic(a)}
    for _key, message in traffic(a):
        expected = len(garbage) + (0 if isinstance(message, EStop) else 1)
        assert wait_for(lambda m=message, n=expected: b.stats.dropped[m.KIND] == n), message.KIND
    assert b.stats.handler_errors == {}


def test_a_failing_handler_is_counted_and_the_subscriber_goes_on(
    pair: tuple[Bus, Bus], wait_for
) -> None:
    a, b = pair
    seqs: list[int] = []

    def handler(message: PoseSet, key: str) -> None:
        if message.seq == 0:
            raise RuntimeError("a bug in a node")
        seqs.append(message.seq)

    b.subscribe(b.keys.poses, PoseSet, handler)
    publisher = a.publisher(a.keys.poses, PoseSet)
    assert publisher.wait_matching(5.0)
    for seq in (0, 1, 0, 2):
        publisher.put(PoseSet(seq=seq, stamp=NOW, robots=[]))
    assert wait_for(lambda: seqs == [1, 2]), (seqs, b.stats.received)
    assert b.stats.handler_errors["pose_set"] == 2
    assert b.stats.received["pose_set"] == 4


def test_mission_queryable_answers_commands(pair: tuple[Bus, Bus], wait_for) -> None:
    a, b = pair
    state = {"phase": "waiting"}
    lock = threading.Lock()

    def on_command(command: MissionCommand) -> MissionState:
        with lock:
            if command.action == "start":
                state["phase"] = "entrapping"
            return MissionState(state=state["phase"], stamp=time.time())

    b.serve(b.keys.mission, MissionCommand, on_command)
    assert wait_for(lambda: _answers(a))
    reply = a.request(a.keys.mission, MissionCommand(action="start"), MissionState)
    assert reply.state == "entrapping"
    assert a.request(a.keys.mission, MissionCommand(action="state"), MissionState).state == (
        "entrapping"
    )
    # A malformed request gets an error reply that names the problem, and is counted.
    replies = list(a.session.get(a.keys.mission, payload=b'{"v":1,"kind":"mission_command"}'))
    assert len(replies) == 1 and replies[0].ok is None
    assert "mission_command: action: Field required" in replies[0].err.payload.to_string()
    assert b.stats.dropped["mission_command"] == 1


def test_a_refused_request_is_answered_with_the_handler_s_reason(
    pair: tuple[Bus, Bus], wait_for
) -> None:
    a, b = pair

    def on_command(command: MissionCommand) -> MissionState:
        if command.action != "state":
            raise ValueError(f"{command.action} refused: no such robot 9")
        return MissionState(state="waiting", stamp=NOW)

    b.serve(b.keys.mission, MissionCommand, on_command)
    assert wait_for(lambda: _answers(a))
    with pytest.raises(BusError, match="mission_command: pause refused: no such robot 9"):
        a.request(a.keys.mission, MissionCommand(action="pause"), MissionState)
    assert b.stats.dropped["mission_command"] == 1
    assert b.stats.handler_errors == {}  # a refusal, not a bug


def test_a_payload_over_its_bound_is_dropped_undecoded_and_counted(
    pair: tuple[Bus, Bus], wait_for, caplog: pytest.LogCaptureFixture
) -> None:
    a, b = pair
    bounded: list[EStop] = []
    roomy: list[EStop] = []
    b.subscribe(b.keys.estop, EStop, lambda m, k: bounded.append(m))  # the kind's 4 KiB
    b.subscribe(b.keys.estop, EStop, lambda m, k: roomy.append(m), max_bytes=1 << 20)
    b.serve(b.keys.mission, MissionCommand, lambda c: MissionState(state="waiting", stamp=NOW))
    assert wait_for(lambda: _answers(a))
    # Valid JSON, padded with whitespace past the bound: only the length can reject it.
    estop = EStop(engaged=True, by="x", stamp=NOW)
    padded = estop.encode() + b" " * b.max_bytes["estop"]
    block = zenoh.CongestionControl.BLOCK
    a.session.put(a.keys.estop, padded, congestion_control=block)
    a.session.put(a.keys.estop, estop.encode(), congestion_control=block)
    assert wait_for(lambda: len(roomy) == 2 and len(bounded) == 1)
    assert b.stats.dropped == {"estop": 1} and b.stats.received["estop"] == 3
    assert f"{len(padded)} bytes, over its bound of {b.max_bytes['estop']} bytes" in caplog.text
    command = MissionCommand(action="state").encode() + b" " * b.max_bytes["mission_command"]
    replies = list(a.session.get(a.keys.mission, payload=command))
    assert len(replies) == 1 and "over its bound" in replies[0].err.payload.to_string()
    assert b.stats.dropped["mission_command"] == 1


def _answers(bus: Bus) -> bool:
    try:
        bus.request(bus.keys.mission, MissionCommand(action="state"), MissionState, 0.5)
    except (BusError, MessageError):
        return False
    return True


def test_request_without_a_replier_times_out(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    with pytest.raises(BusError, match=r"no reply within 0\.2 s"):
        a.request(a.keys.mission, MissionCommand(action="state"), MissionState, timeout_s=0.2)


def test_liveliness_token_seen_and_lost(
    make_lab: Callable[..., Lab], open_bus: Callable[..., Bus], endpoint, wait_for
) -> None:
    lab = make_lab()
    rendezvous = endpoint()
    monitor = open_bus(lab, "monitor", listen=[rendezvous])
    events: list[tuple[str, bool]] = []
    monitor.watch_alive(lambda node, alive: events.append((node, alive)))
    assert wait_for(lambda: ("monitor", True) in events)  # its own token, from history
    driver = Bus(lab, "driver-1", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
    try:
        assert wait_for(lambda: ("driver-1", True) in events)
    finally:
        driver.close()
    assert wait_for(lambda: ("driver-1", False) in events)
    assert events.index(("driver-1", True)) < events.index(("driver-1", False))


def test_late_watcher_sees_nodes_already_alive(
    make_lab: Callable[..., Lab], open_bus: Callable[..., Bus], endpoint, wait_for
) -> None:
    lab = make_lab()
    rendezvous = endpoint()
    open_bus(lab, "vision", listen=[rendezvous])
    late = open_bus(lab, "daemon", announce=False, listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
    alive: set[str] = set()
    late.watch_alive(lambda node, up: alive.add(node) if up else alive.discard(node))
    assert wait_for(lambda: alive == {"vision"})
