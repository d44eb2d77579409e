"""The monitor's model and alert rules, fed with bus messages at chosen times (no UI, no bus)."""

from __future__ import annotations

import io
import json
import threading

import pytest
from rich.console import Console

from nsblab.bus.messages import (
    CameraStatus,
    EStop,
    LastCommand,
    MissionState,
    NodeStats,
    Odometry,
    PoseSet,
    RobotPose,
    RobotState,
    Telemetry,
    VisionStatus,
    WheelCommand,
)
from nsblab.monitor.model import LabModel, Snapshot
from nsblab.monitor.render import header_text, robot_cells, snapshot_renderable, spark

T0 = 1_800_000_000.0
LATENCY = 0.03


def poses(seq: int, stamp: float, ids=(1, 2, 3, 4, 5, 6)) -> PoseSet:
    robots = [RobotPose(id=i, x=0.1 * i + 0.001 * seq, y=0.5, theta=0.0) for i in ids]
    return PoseSet(seq=seq, stamp=stamp, robots=robots)


def feed_poses(model: LabModel, n: int, period: float, start_seq: int = 0, ids=(1, 2, 3, 4, 5, 6)):
    """n pose sets ``period`` apart, each arriving LATENCY after its capture; the last stamp."""
    stamp = T0
    for k in range(n):
        stamp = T0 + k * period
        model.on_poses(poses(start_seq + k, stamp, ids), now=stamp + LATENCY)
    return stamp


def state(
    robot: int, link: str = "up", stopped: str = "", ir=None, stamp: float = T0
) -> RobotState:
    return RobotState(
        robot=robot,
        stamp=stamp,
        link=link,
        rtt_s=0.004,
        retries=2,
        failures=1,
        odometry=Odometry(left=10, right=-4),
        ir=ir if ir is not None else [10, 20, 900, 30, 0, 0, 5, 7],
        last_command=LastCommand(seq=1, left=0.05, right=0.06, stamp=stamp),
        stopped=stopped,
    )


def telemetry(stamp: float, cycle_s: float = 0.002, mission: str = "entrapping") -> Telemetry:
    return Telemetry(
        seq=1,
        stamp=stamp,
        cycle_s=cycle_s,
        tasks=["obstacle_avoidance", "circumference"],
        task_errors=[0.0, 0.12],
        alpha=[1.0, 0.4],
        beta=0.8,
        robots=[1, 2],
        velocity_norms=[[0.0, 0.0], [0.01, 0.02]],
        mission=mission,
    )


def kinds(snapshot: Snapshot, subject: str | None = None) -> set[str]:
    return {a.kind for a in snapshot.alerts if subject is None or a.subject == subject}


@pytest.fixture
def model(paper_lab) -> LabModel:
    return LabModel(paper_lab)


def test_rate_and_age_of_a_steady_stream(model):
    last = feed_poses(model, 30, 0.07)
    snap = model.snapshot(now=last + LATENCY)
    assert snap.header.expected_rate_hz == pytest.approx(1 / 0.07)
    for robot in snap.robots:
        assert robot.rate_hz == pytest.approx(1 / 0.07, rel=1e-6)
        assert robot.age_s == pytest.approx(LATENCY)
        assert not robot.stale
        assert robot.pose[0] == pytest.approx(0.1 * robot.id + 0.029)
        # ‖ṗ‖ from successive poses: 1 mm per 70 ms
        assert robot.speed_history[-1] == pytest.approx(0.001 / 0.07)
    assert "stale_pose" not in kinds(snap)
    assert snap.vision.pose_interval_s == pytest.approx(0.07)


def test_pose_goes_stale_after_the_configured_frames(model, paper_lab):
    last = feed_poses(model, 10, 0.07)
    frames = paper_lab.vision.missing_after_frames
    fresh = model.snapshot(now=last + frames * 0.07 - 0.001)
    stale = model.snapshot(now=last + frames * 0.07 + 0.001)
    assert not fresh.robot(1).stale and "stale_pose" not in kinds(fresh, "robot 1")
    assert stale.robot(1).stale and "stale_pose" in kinds(stale, "robot 1")
    # long after, no stamps are left in the window: the rate falls to zero
    assert model.snapshot(now=last + 5.0).robot(1).rate_hz == 0.0


def test_stale_frames_override(paper_lab):
    model = LabModel(paper_lab, stale_frames=10)
    last = feed_poses(model, 10, 0.07)
    assert not model.snapshot(now=last + 0.5).robot(1).stale
    assert model.snapshot(now=last + 0.8).robot(1).stale
    with pytest.raises(ValueError, match="stale frames"):
        LabModel(paper_lab, stale_frames=0)


def test_a_robot_never_seen_and_a_stray_id(model):
    last = feed_poses(model, 10, 0.07, ids=(1, 2, 3, 4, 5, 99))
    snap = model.snapshot(now=last + LATENCY)
    assert snap.robot(6).age_s is None and snap.robot(6).rate_hz == 0.0
    assert any(a.subject == "robot 6" and "no pose" in a.text for a in snap.alerts)
    with pytest.raises(KeyError):
        snap.robot(99)  # not in the lab: not shown


def test_slow_pose_stream_is_an_overrun(model):
    last = feed_poses(model, 20, 0.1)
    snap = model.snapshot(now=last + LATENCY)
    assert snap.robot(1).rate_hz == pytest.approx(10.0)
    assert any(a.kind == "overrun" and a.subject == "poses" for a in snap.alerts)
    ok = LabModel(model.lab)
    last = feed_poses(ok, 20, 0.075)  # slightly slow is jitter, not an overrun
    assert "overrun" not in kinds(ok.snapshot(now=last + LATENCY))


def test_link_down_and_a_silent_driver(model):
    last = feed_poses(model, 5, 0.07)
    now = last + LATENCY
    for i in (1, 2, 3, 4, 5, 6):
        model.on_state(state(i, link="down" if i == 2 else "up"), now=now)
    snap = model.snapshot(now=now)
    assert snap.robot(2).link == "down" and "link_down" in kinds(snap, "robot 2")
    assert snap.robot(1).link == "up" and "link_down" not in kinds(snap, "robot 1")
    row = snap.robot(1)
    assert (row.rtt_ms, row.retries, row.failures) == (pytest.approx(4.0), 2, 1)
    assert row.ir_max == 900 and row.odometry == (10, -4) and row.written == (0.05, 0.06)
    later = model.snapshot(now=now + 2.0)  # no state for 2 s ≫ 15 periods
    assert later.robot(1).link == "unknown" and "link_down" in kinds(later, "robot 1")


def test_commands_and_held_stopped(model):
    model.on_command(WheelCommand(robot=3, seq=4, stamp=T0, capture_stamp=T0, left=0.1, right=-0.1))
    model.on_state(state(3, stopped="command timeout"), now=T0)
    snap = model.snapshot(now=T0)
    assert snap.robot(3).command == (0.1, -0.1)
    assert any(a.kind == "stopped" and "command timeout" in a.text for a in snap.alerts)


def test_estop_latches_until_a_newer_reset(model):
    model.on_estop(EStop(engaged=True, by="alice", stamp=T0 + 1))
    snap = model.snapshot(now=T0 + 1)
    assert snap.header.estop and snap.header.estop_by == "alice"
    assert snap.alerts[0].kind == "estop"  # errors first, the e-stop among them
    model.on_estop(EStop(engaged=False, by="bob", stamp=T0))  # older: a late duplicate
    assert model.snapshot(now=T0 + 2).header.estop
    model.on_estop(EStop(engaged=False, by="bob", stamp=T0 + 3))
    assert not model.snapshot(now=T0 + 3).header.estop
    assert "estop" not in kinds(model.snapshot(now=T0 + 3))


def test_estop_seen_from_the_drivers(model):
    model.on_state(state(1, stopped="e-stop"), now=T0)
    snap = model.snapshot(now=T0)
    assert snap.header.estop and "drivers" in snap.header.estop_by
    # the e-stop alert says it; no second "held stopped" alert per robot
    assert "stopped" not in kinds(snap, "robot 1")


def test_controller_cycle_jitter_and_overruns(model):
    stamp = T0
    for k in range(21):
        stamp += 0.06 if k % 2 else 0.08
        model.on_telemetry(telemetry(stamp), now=stamp)
    snap = model.snapshot(now=stamp)
    c = snap.controller
    assert c.interval_s == pytest.approx(0.07, abs=1e-3)
    assert c.jitter_s == pytest.approx(0.01, abs=1e-3)
    assert c.alpha == [1.0, 0.4] and c.beta == 0.8 and c.task_errors == [0.0, 0.12]
    assert len(c.alpha_history) == 2 and len(c.error_history[1]) == 21
    assert c.overruns == 0 and "overrun" not in kinds(snap)
    model.on_telemetry(telemetry(stamp + 0.07, cycle_s=0.09), now=stamp + 0.07)
    snap = model.snapshot(now=stamp + 0.07)
    assert snap.controller.overruns == 1
    assert any(a.kind == "overrun" and a.subject == "controller" for a in snap.alerts)
    assert "silent" in kinds(model.snapshot(now=stamp + 5.0))


def test_dropped_messages_and_sequence_gaps(paper_lab):
    counts = {"pose_set": 0}
    model = LabModel(paper_lab, drop_counts=lambda: dict(counts))
    for seq in (1, 2, 5):
        model.on_poses(poses(seq, T0 + 0.07 * seq), now=T0 + 0.07 * seq)
    snap = model.snapshot(now=T0 + 0.4)
    assert snap.vision.seq_gaps == 2
    assert any(a.kind == "dropped" and "2 pose sets" in a.text for a in snap.alerts)
    assert not any(a.subject == "bus" for a in snap.alerts)
    counts["pose_set"] = 3
    snap = model.snapshot(now=T0 + 0.4)
    assert any(a.subject == "bus" and "3 messages dropped" in a.text for a in snap.alerts)


def test_mission_phase_and_pause(model):
    model.on_telemetry(telemetry(T0, mission="entrapping"), now=T0)
    assert model.snapshot(now=T0).header.mission == "entrapping"
    reply = MissionState(state="entrapping", stamp=T0 + 1, accepted=True)
    model.on_mission(reply, "pause")
    assert model.snapshot(now=T0 + 1).header.paused
    refused = MissionState(state="entrapping", stamp=T0 + 2, accepted=False, detail="no effect")
    model.on_mission(refused, "pause")
    snap = model.snapshot(now=T0 + 2)
    assert snap.header.paused and snap.header.mission_detail == "no effect"
    model.on_mission(MissionState(state="escorting", stamp=T0 + 3), "resume")
    snap = model.snapshot(now=T0 + 3)
    assert not snap.header.paused and snap.header.mission == "escorting"
    model.on_telemetry(telemetry(T0 + 2.5, mission="entrapping"), now=T0 + 4)  # older stamp
    assert model.snapshot(now=T0 + 4).header.mission == "escorting"
    model.on_mission(MissionState(state="paused", stamp=T0 + 5), "state")
    assert model.snapshot(now=T0 + 5).header.paused  # a controller that reports "paused"


def test_the_header_shows_the_phase_and_what_ends_it(model):
    reply = MissionState(
        state="escorting",
        stamp=T0,
        phase_index=1,
        phases=["entrapping", "escorting", "done"],
        until="until arrived and entrapped, then done",
        progress="arrived ✓, entrapped ✗ (0.018 m)",
    )
    model.on_mission(reply, "state")
    header = model.snapshot(now=T0).header
    note = "phase 2/3 — until arrived and entrapped, then done: arrived ✓, entrapped ✗ (0.018 m)"
    assert header.phase_note == note
    assert note in header_text(header).plain
    model.on_mission(MissionState(state="waiting", stamp=T0 + 1), "state")
    assert model.snapshot(now=T0 + 1).header.phase_note == ""


def test_vision_status_and_nodes(model):
    status = VisionStatus(
        stamp=T0,
        cameras=[CameraStatus(camera="left", fps=14.1, markers=5)],
        robots_seen_by_both=3,
        disagreement_m=0.004,
        missing=[6],
        warnings=["robot 6 seen by no camera"],
    )
    model.on_vision(status, now=T0)
    model.on_alive("vision", True)
    model.on_alive("driver", True)
    model.on_alive("driver", False)
    snap = model.snapshot(now=T0 + 0.5)
    v = snap.vision
    assert (v.cameras[0].fps, v.cameras[0].markers, v.robots_seen_by_both) == (14.1, 5, 3)
    assert v.missing == [6] and v.status_age_s == pytest.approx(0.5)
    assert any(a.kind == "vision" and "robot 6" in a.text for a in snap.alerts)
    assert snap.header.nodes == ["vision"]


def test_inputs_from_many_threads(model):
    """Zenoh calls handlers from its own threads: every message is counted, nothing breaks."""
    errors: list[BaseException] = []

    def pose_feeder(offset: int) -> None:
        try:
            for k in range(300):
                model.on_poses(poses(offset + k, T0 + k * 0.01), now=T0 + k * 0.01)
                model.on_state(state(1 + k % 6), now=T0 + k * 0.01)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=pose_feeder, args=(i * 1000,)) for i in range(4)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        json.dumps(model.snapshot(now=T0 + 3).to_dict())
    for t in threads:
        t.join()
    assert not errors
    assert model.snapshot(now=T0 + 3).received == {"pose_set": 1200, "robot_state": 1200}


def test_snapshot_is_json_and_renders(model):
    last = feed_poses(model, 10, 0.07)
    model.on_state(state(1, link="down"), now=last)
    model.on_telemetry(telemetry(last), now=last)
    snap = model.snapshot(now=last + 1.0)
    data = json.loads(json.dumps(snap.to_dict()))
    assert data["header"]["lab"] == "paper" and len(data["robots"]) == 6
    assert {"level", "kind", "subject", "text"} <= set(data["alerts"][0])
    cells = robot_cells(snap.robot(1), snap.header)
    assert cells[7].plain == "down" and "red" in str(cells[7].style)
    assert snap.robot(1).stale and "red" in str(cells[4].spans[0].style)  # the stale age
    console = Console(width=160, record=True, file=io.StringIO())
    console.print(snapshot_renderable(snap))
    text = console.export_text()
    assert "robot 1: link down" in text and "circumference" in text


def test_spark_scales_to_the_top():
    assert spark([0.0, 0.5, 1.0], top=1.0) == " ▄█"
    assert spark([2.0, 4.0]) == "▄█"
    assert spark([]) == "" and spark([0.0, 0.0]) == "  "


def test_a_latched_estop_reads_in_the_mission_cell_and_the_telemetry_goes_on(model):
    model.on_telemetry(telemetry(T0, mission="escorting"), now=T0)
    model.on_estop(EStop(engaged=True, by="alice", stamp=T0 + 0.5))
    # At once, before the controller's next cycle says so.
    assert model.snapshot(now=T0 + 0.5).header.mission == "stopped (e-stop)"
    for k in range(1, 50):  # the controller keeps publishing through the e-stop
        stamp = T0 + 0.07 * k
        model.on_telemetry(telemetry(stamp, mission="stopped (e-stop)"), now=stamp)
    snap = model.snapshot(now=T0 + 0.07 * 49)
    assert snap.header.mission == "stopped (e-stop)" and "silent" not in kinds(snap)
    console = Console(record=True, width=160, file=io.StringIO())
    console.print(snapshot_renderable(snap))
    assert "mission stopped (e-stop)" in console.export_text()
    model.on_estop(EStop(engaged=False, by="alice", stamp=T0 + 4))
    model.on_telemetry(telemetry(T0 + 4.07, mission="escorting"), now=T0 + 4.07)
    assert model.snapshot(now=T0 + 4.07).header.mission == "escorting"


def test_an_accepted_reply_shows_why_the_mission_is_held(model):
    held = "mission state /var/lib/nsblab/mission.json unusable: not a JSON object"
    model.on_mission(MissionState(state="paused", stamp=T0, detail=held), "state")
    snap = model.snapshot(now=T0)
    assert snap.header.paused and snap.header.mission_detail == held
    model.on_mission(MissionState(state="entrapping", stamp=T0 + 1), "resume")
    assert model.snapshot(now=T0 + 1).header.mission_detail == ""


def test_late_commands_and_the_delay_are_shown(model):
    last = feed_poses(model, 5, 0.07)
    on_time = state(1).model_copy(update={"written": 1000, "late": 2})
    behind = state(2).model_copy(update={"written": 1000, "late": 40})
    model.on_state(on_time, now=last)
    model.on_state(behind, now=last)
    model.on_telemetry(telemetry(last), now=last)
    snap = model.snapshot(now=last + 0.01)
    assert (snap.robot(2).commands_written, snap.robot(2).late_commands) == (1000, 40)
    fine, alerted = robot_cells(snap.robot(1), snap.header), robot_cells(snap.robot(2), snap.header)
    assert fine[-1].plain == "0.2" and "yellow" not in str(fine[-1].style)
    assert alerted[-1].plain == "4.0" and "yellow" in str(alerted[-1].style)  # above 0.5 %
    assert robot_cells(snap.robot(3), snap.header)[-1].plain == "–"  # nothing written yet
    console = Console(width=200, record=True, file=io.StringIO())
    console.print(snapshot_renderable(snap))
    delay_ms = 1e3 * model.lab.controller.actuation_delay_s
    assert f"delay {delay_ms:.0f} ms {model.lab.controller.compensation}" in console.export_text()


def node_stats(node: str, cpu_s: float, wall_s: float, **children: float) -> NodeStats:
    return NodeStats(node=node, stamp=T0, cpu_s=cpu_s, wall_s=wall_s, children=children)


def test_cpu_per_budget_part_between_two_rounds_of_stats(model):
    model.on_stats([node_stats("emulator", 1.0, 10.0, **{"camera-left": 2.0})], now=T0)
    assert model.snapshot(now=T0).header.cpu.total is None  # one round: no rate yet
    model.on_stats(
        [
            node_stats("emulator", 1.2, 15.0, **{"camera-left": 3.0, "camera-right": 4.0}),
            node_stats("driver-2", 0.5, 5.0),
            NodeStats(node="old-node", stamp=T0),  # an older node reports no CPU
        ],
        now=T0 + 5,
    )
    cpu = model.snapshot(now=T0 + 5).header.cpu
    # camera-left 1 s over 5 s; camera-right (at its node's wall) and driver-2 are new: counted
    # from their start
    assert cpu.nodes == pytest.approx({"cameras": 0.2 + 4 / 15, "driver": 0.1, "emulator": 0.04})
    assert list(cpu.nodes) == ["cameras", "driver", "emulator"]  # largest first
    assert cpu.total == pytest.approx(0.2 + 4 / 15 + 0.14)
    assert cpu.span_s == pytest.approx(5.0)
    line = header_text(model.snapshot(now=T0 + 5).header).plain
    assert "cpu 0.61 core (goal ≤ 0.8): cameras 0.47, driver 0.10, emulator 0.04" in line


def test_a_restarted_node_counts_from_its_own_start(model):
    model.on_stats([node_stats("controller", 30.0, 100.0)], now=T0)
    model.on_stats([node_stats("controller", 0.3, 2.0)], now=T0 + 5)
    assert model.snapshot(now=T0 + 5).header.cpu.nodes == {"controller": pytest.approx(0.15)}
