"""Recording, replay and plots against one live emulated mission.

One emulated lab (emulator, vision, controller, driver as processes over Zenoh) for the module.
While its mission starts and runs, four things listen at once: the test's own counter (every
sample's digest, per key, on the hub's session), the in-process ``Recorder`` on that session,
a second ``Recorder`` keeping camera frames for a moment, and ``nsblab record`` as a separate
process (its own session, stopped by SIGTERM). The files are then read back with the ``mcap``
library itself, replayed on a fresh Zenoh network, and plotted; every expected series is
computed here from the recorded messages with plain JSON, not with the code under test.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from nsblab import cli
from nsblab.bus.messages import MessageError, Telemetry, decode
from nsblab.bus.session import Bus
from nsblab.errors import UserError
from nsblab.experiments.figures import fig_alpha, fig_errors, fig_speed
from nsblab.experiments.plots import fig_summary, plot_recording, recorded_trace
from nsblab.recording.fileformat import frame_from_record, open_recording
from nsblab.recording.record import Recorder
from nsblab.recording.replay import COMMAND_KINDS, Replayer
from nsblab.system.lab import EmulatedLab, free_port

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

RECORD_S = 7.0
FRAMES_S = 1.5
JUNK_KEY = "nsblab/paper/test/junk"  # no node listens here
JUNK = [b"not json", b"{}", b'{"v":1,"kind":"estop"}', b"\xff\xfe", b'{"v":2,"kind":"estop"}']
SPEED = 4.0
ROBOT = 4
NSBLAB = [sys.executable, "-m", "nsblab"]
STREAM_KINDS = {"pose_set", "wheel_command", "robot_state", "telemetry", "sim_truth"}


def isolated(lab, name: str | None = None):
    """The lab without the stopped run's hub (its port may be another test's lab's by now),
    listening on a loopback port of its own (peers mesh through gossip; a router does not relay
    between peers), optionally renamed."""
    zenoh = lab.zenoh.model_copy(update={"listen": ["tcp/127.0.0.1:0"], "connect": []})
    return lab.model_copy(update={"zenoh": zenoh, "lab": name or lab.lab})


def digest(payload: bytes) -> str:
    return hashlib.sha1(payload).hexdigest()


class Counter:
    """The test's own subscriber: per key, the digests of the valid messages, in order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.valid: dict[str, list[str]] = defaultdict(list)
        self.kinds: dict[str, str] = {}

    def __call__(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            kind = decode(payload).KIND
        except MessageError:
            return
        key = str(sample.key_expr)
        with self.lock:
            self.valid[key].append(digest(payload))
            self.kinds[key] = kind


def read_mcap(path: Path):
    """Summary and (topic, kind, schema name, message) of every message, by the mcap library."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [
            (channel.topic, channel.metadata["kind"], schema.name, message)
            for schema, channel, message in reader.iter_messages(log_time_order=True)
        ]
    return summary, metadata, messages


def wait_line(stream, timeout_s: float) -> str:
    ready, _, _ = select.select([stream], [], [], timeout_s)
    assert ready, "no output from the recorder process"
    return stream.readline()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recording")
    main, frames, by_cli = folder / "main.mcap", folder / "frames.mcap", folder / "cli.mcap"
    with EmulatedLab(folder / "lab") as lab:
        counter = Counter()
        watcher = lab.bus.session.declare_subscriber(lab.bus.keys.everything, counter)
        process = subprocess.Popen(
            [*NSBLAB, "record", "--config", str(lab.lab_path), "--out", str(by_cli)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            assert "recording nsblab/paper/**" in wait_line(process.stderr, 30)
            recorder = Recorder(lab.lab, lab.bus, main).start()
            framer = Recorder(lab.lab, lab.bus, frames, frames=True).start()
            time.sleep(0.5)  # a little "waiting" before the start
            assert lab.mission("start").accepted
            for junk in JUNK:
                lab.bus.session.put(JUNK_KEY, junk)
            time.sleep(FRAMES_S)
            frame_counts = framer.close()
            time.sleep(RECORD_S - FRAMES_S)
            counts = recorder.close()
            process.send_signal(signal.SIGTERM)
            out, err = process.communicate(timeout=20)
            watcher.undeclare()
            live_rows = list(lab.recorder.rows)  # the demo's LiveRecorder on the same session
        finally:
            if process.poll() is None:  # a failed step above: never leave it running
                process.kill()
    # The lab is stopped: what follows sees only the files (and nothing live on the bus).
    yield {
        "lab": lab.lab,
        "main": main,
        "frames": frames,
        "cli": by_cli,
        "counts": counts,
        "frame_counts": frame_counts,
        "recorder": recorder,
        "counter": counter,
        "cli_result": (process.returncode, out, err),
        "folder": folder,
        "live_rows": live_rows,
    }


# --- recording --------------------------------------------------------------------------------


def test_every_kind_recorded_with_the_counts_the_bus_carried(run):
    summary, metadata, messages = read_mcap(run["main"])
    recorded: dict[str, list[str]] = defaultdict(list)
    per_kind: dict[str, int] = defaultdict(int)
    for topic, kind, _schema, message in messages:
        recorded[topic].append(digest(message.data))
        per_kind[kind] += 1
    assert STREAM_KINDS | {"vision_status"} <= set(per_kind)
    assert "camera_frame" not in per_kind  # only with frames=True
    assert per_kind == run["counts"]
    assert summary.statistics.message_count == sum(run["counts"].values())
    counter = run["counter"]
    for topic, digests in recorded.items():
        # Same session, same samples: the recording is one unbroken stretch of what the counter
        # saw on that key (nothing lost, added or reordered), between the start/stop edges.
        seen = counter.valid[topic]
        first = seen.index(digests[0])
        assert seen[first : first + len(digests)] == digests, topic
    for kind in STREAM_KINDS:
        assert per_kind[kind] >= 20, (kind, per_kind)
    assert {c.topic for c in summary.channels.values()} == set(recorded)
    written = json.loads(metadata["nsblab.counts"]["written"])
    assert written == run["counts"]


def test_invalid_payloads_are_counted_not_written(run):
    _summary, metadata, messages = read_mcap(run["main"])
    assert JUNK_KEY not in {topic for topic, *_ in messages}
    assert run["recorder"].invalid == {JUNK_KEY: len(JUNK)}
    invalid = json.loads(metadata["nsblab.counts"]["invalid"])
    assert invalid == {JUNK_KEY: len(JUNK)}
    first_error = json.loads(metadata["nsblab.counts"]["first_errors"])[JUNK_KEY]
    assert first_error.startswith("message:")  # the bus's MessageError text


def validators(summary) -> dict:
    """Per channel, a JSON Schema validator of its stored schema (checked as a schema first)."""
    # jsonschema belongs in the test extras; until it is there, say so rather than fail.
    validator = pytest.importorskip("jsonschema").Draft202012Validator
    out = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        assert b"$ref" not in schema.data  # self-contained, for viewers that do not follow refs
        document = json.loads(schema.data)
        validator.check_schema(document)
        out[channel.id] = validator(document)
    return out


@pytest.mark.parametrize("recording", ["main", "frames"])
def test_every_message_validates_against_its_stored_schema(run, recording):
    summary, _metadata, messages = read_mcap(run[recording])
    check = validators(summary)
    for *_, message in messages:
        check[message.channel_id].validate(json.loads(message.data))


def test_times_schemas_and_lab_in_the_file(run):
    summary, _metadata, messages = read_mcap(run["main"])
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
        assert json.loads(schema.data)["type"] == "object"
    assert {s.name for s in summary.schemas.values()} >= {"nsblab.PoseSet", "nsblab.Telemetry"}
    log_times = [m.log_time for *_, m in messages]
    assert log_times == sorted(log_times)
    for _topic, _kind, _schema_name, message in messages:
        record = json.loads(message.data)
        stamp = record.get("stamp", 0)  # publish time: the message's stamp, else its log time
        assert message.publish_time == (round(stamp * 1e9) if stamp > 0 else message.log_time)
        assert message.log_time >= message.publish_time - int(0.5e9)  # received after stamped
        assert message.sequence == record.get("seq", 0)
    with open_recording(run["main"]) as recording:
        assert recording.lab.model_dump(mode="json") == run["lab"].model_dump(mode="json")
        assert recording.lab_name == "paper"


def test_frames_are_foxglove_images_that_rebuild_the_wire_frames(run):
    _summary, _metadata, messages = read_mcap(run["frames"])
    cameras = [(topic, m) for topic, kind, name, m in messages if kind == "camera_frame"]
    assert len(cameras) == run["frame_counts"]["camera_frame"] > 0
    assert {name for _t, kind, name, _m in messages if kind == "camera_frame"} == {
        "foxglove.CompressedImage"
    }
    by_topic: dict[str, list[str]] = defaultdict(list)
    for topic, message in cameras:
        record = json.loads(message.data)
        assert record["frame_id"] == topic.rsplit("/", 1)[1]
        ns = record["timestamp"]["sec"] * 10**9 + record["timestamp"]["nsec"]
        assert abs(ns - record["stamp"] * 1e9) < 1e3
        by_topic[topic].append(digest(frame_from_record(message.data).encode()))
    seen = run["counter"].valid
    for topic, digests in by_topic.items():
        first = seen[topic].index(digests[0])
        assert seen[topic][first : first + len(digests)] == digests
    image = cv2.imdecode(
        np.frombuffer(base64.b64decode(json.loads(cameras[0][1].data)["data"]), np.uint8),
        cv2.IMREAD_UNCHANGED,
    )
    camera = next(
        c for c in run["lab"].cameras if c.id == json.loads(cameras[0][1].data)["frame_id"]
    )
    assert image.shape[:2] == (camera.height, camera.width)


def test_record_command_stops_on_sigterm_with_a_finished_file(run):
    code, out, err = run["cli_result"]
    assert code == 0, err
    summary, _metadata, messages = read_mcap(run["cli"])
    assert summary.statistics.message_count == len(messages) > 0
    assert f"{run['cli']}: {len(messages)} messages" in out
    recorded: dict[str, list[str]] = defaultdict(list)
    for topic, _kind, _schema, message in messages:
        recorded[topic].append(digest(message.data))
    assert {kind for _t, kind, _s, _m in messages} >= STREAM_KINDS
    counter = run["counter"].valid
    for topic, digests in recorded.items():
        # Its own session: what it has is what the bus carried, in order.
        it = iter(counter[topic])
        assert all(d in it for d in digests), topic
        start = counter[topic].index(digests[0])
        window = counter[topic][start : counter[topic].index(digests[-1]) + 1]
        assert len(digests) >= 0.9 * len(window), topic


# --- replay -----------------------------------------------------------------------------------


def sink(lab, port: int):
    """A router on a fresh port collecting (arrival time, key, payload) of everything."""
    bus = Bus(lab, "sink", mode="router", listen=[f"tcp/127.0.0.1:{port}"], replace_endpoints=True)
    got: list[tuple[float, str, bytes]] = []

    def on_sample(sample) -> None:
        got.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    bus.session.declare_subscriber(bus.keys.everything, on_sample)
    return bus, got


def wait_for(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)


def replay_into_sink(lab, path: Path, **options):
    """Replay ``path`` in-process into a fresh sink; (stats, what the sink received)."""
    port = free_port()
    bus, got = sink(lab, port)
    try:
        with (
            open_recording(path) as recording,
            Bus(lab, "replayer", connect=[f"tcp/127.0.0.1:{port}"], replace_endpoints=True) as src,
        ):
            replayer = Replayer(recording, src.session, **options)
            assert replayer.wait_subscribers(10.0)
            stats = replayer.run()
            replayer.close()
            wait_for(lambda: len(got) >= stats.total)
    finally:
        bus.close()
    return stats, got


def split_stamps(record: dict) -> tuple[dict, list[float]]:
    """A JSON message without its Unix stamps, and those stamps (0 = unset, left in)."""
    record = json.loads(json.dumps(record))
    stamps = [record.pop(name) for name in ("stamp", "capture_stamp") if record.get(name)]
    last = record.get("last_command")
    if last and last["stamp"]:
        stamps.append(last.pop("stamp"))
    return record, stamps


def test_replay_republishes_the_sequence_at_the_scaled_timing(run):
    _summary, _metadata, messages = read_mcap(run["main"])
    expected = [(t, m) for t, kind, _s, m in messages if kind not in COMMAND_KINDS]
    before = time.time()
    stats, got = replay_into_sink(run["lab"], run["main"], speed=SPEED)
    assert stats.total == len(expected)
    assert [k for _t, k, _p in got] == [t for t, _m in expected]  # same order, no commands
    # Same messages, every stamp moved by one affine map: t' = u_0 + (t - tau_0) / speed.
    first = expected[0][1].log_time / 1e9
    u_0 = None
    for (_a, _k, payload), (_t, message) in zip(got, expected, strict=True):
        replayed, new = split_stamps(json.loads(payload))
        recorded, old = split_stamps(json.loads(message.data))
        assert replayed == recorded
        u_0 = new[0] - (old[0] - first) / SPEED if u_0 is None else u_0
        assert new == pytest.approx([u_0 + (t - first) / SPEED for t in old], abs=1e-5)
    assert u_0 > before  # the replay looks live: stamped from its own start
    offsets = np.array([(m.log_time / 1e9 - first) for _t, m in expected])
    arrivals = np.array([a - got[0][0] for a, _k, _p in got])
    slope = np.polyfit(offsets, arrivals, 1)[0]
    assert slope * SPEED == pytest.approx(1.0, abs=0.15)  # gaps shrink by the speed factor


def test_replay_keeping_stamps_sends_the_recorded_bytes(run):
    _summary, _metadata, messages = read_mcap(run["main"])
    expected = [(t, digest(m.data)) for t, kind, _s, m in messages if kind not in COMMAND_KINDS]
    _stats, got = replay_into_sink(run["lab"], run["main"], speed=8.0, restamp=False)
    assert [(k, digest(p)) for _t, k, p in got] == expected


def test_replay_selection_commands_topics_and_lab_name(run):
    with open_recording(run["main"]) as recording, Bus(isolated(run["lab"]), "selector") as bus:
        everything = Replayer(recording, bus.session, include_commands=True).topics
        assert any(t.endswith("/cmd") for t in everything)
        vision = Replayer(recording, bus.session, topics=["vision/**"]).topics
        assert vision == ["nsblab/paper/vision/poses", "nsblab/paper/vision/status"]
        renamed = Replayer(recording, bus.session, lab_name="other")
        assert renamed.key("nsblab/paper/vision/poses") == "nsblab/other/vision/poses"
        with pytest.raises(UserError, match="matches none"):
            Replayer(recording, bus.session, topics=["nothing/here"])
        with pytest.raises(UserError, match="speed"):
            Replayer(recording, bus.session, speed=0)


def test_replay_command_feeds_a_monitor(run):
    from nsblab.monitor.client import MonitorClient

    lab = run["lab"]
    keys = ["nsblab/paper/vision/poses", "nsblab/paper/controller/telemetry"]
    options = ["--topics", "vision/poses", "controller/telemetry"]
    _summary, _metadata, messages = read_mcap(run["main"])
    expected = [t for t, _k, _s, m in messages if t in keys]
    per_kind = {
        kind: sum(1 for t, k, _s, _m in messages if t in keys and k == kind)
        for kind in ("pose_set", "telemetry")
    }
    port = free_port()
    options += ["--connect", f"tcp/127.0.0.1:{port}"]
    bus, got = sink(lab, port)
    try:
        with MonitorClient(
            isolated(lab), connect=[f"tcp/127.0.0.1:{port}"], poll_mission=False
        ) as monitor:
            launched = time.time()
            result = subprocess.run(
                [*NSBLAB, "replay", str(run["main"]), "--speed", "8", "--wait", "10", *options],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert result.returncode == 0, result.stderr
            wait_for(lambda: len(got) >= len(expected))
            wait_for(lambda: monitor.model.snapshot().received == per_kind)
            snapshot = monitor.model.snapshot()
    finally:
        bus.close()
    assert [k for _t, k, _p in got] == expected
    assert f"replayed {len(expected)} messages on 2 keys" in result.stdout
    last_poses = json.loads(next(m.data for t, _k, _s, m in reversed(messages) if t == keys[0]))
    last_pose = next(r for r in last_poses["robots"] if r["id"] == ROBOT)
    assert snapshot.robot(ROBOT).pose == pytest.approx(
        (last_pose["x"], last_pose["y"], last_pose["theta"])
    )
    last_telemetry = json.loads(next(m.data for t, _k, _s, m in reversed(messages) if t == keys[1]))
    assert snapshot.controller.task_errors == pytest.approx(last_telemetry["task_errors"])
    # Re-stamped: the monitor saw poses stamped after the replay began, not the recorded ones.
    assert snapshot.header.stamp - snapshot.robot(ROBOT).age_s > launched


# --- plots ------------------------------------------------------------------------------------


def expected_rows(lab, messages, source: str = "truth"):
    """The rows the trace should have, from the recorded JSON (in receive order): per running
    cycle of the whole team, what the controller said beside its world once that is final —
    the truth stamped last before the telemetry once a later one was received, or the poses of
    the pose set it answered (seq) once that was received, with the drivers' last writes then;
    cycles still waiting at the end with what was received by then."""
    ids = [r.id for r in lab.robots]
    truths = []
    poses: dict[int, list[float]] = {}
    seen: dict[int, tuple[dict, list[float] | None]] = {}
    wheels: dict[int, list[float]] = {}
    target = None
    waiting, rows = [], []

    def final(record) -> bool:
        if source == "truth":
            return any(t["stamp"] > record["stamp"] for t in truths)
        return any(seq >= record["seq"] for seq in seen)

    def add_row(record) -> None:
        if source == "truth":
            before = [t for t in truths if t["stamp"] <= record["stamp"]]
            if not before:
                return
            truth = max(before, key=lambda t: t["stamp"])
            world = (truth["poses"], truth["wheel_speeds"], truth["p_speeds"], truth["target"])
        else:
            cycle_poses, cycle_target = seen.get(record["seq"], (poses, target))
            if cycle_target is None or not set(ids) <= set(cycle_poses):
                return
            written = [wheels.get(i, [0.0, 0.0]) for i in ids]
            world = ([cycle_poses[i] for i in ids], written, None, cycle_target)
        rows.append(
            {"telemetry": record, "poses": world[0], "wheels": world[1], "p_speeds": world[2]}
            | {"target": world[3]}
        )

    for _topic, kind, _schema, message in messages:
        record = json.loads(message.data)
        if kind == "sim_truth":
            truths.append(record)
        elif kind == "pose_set":
            poses.update({r["id"]: [r["x"], r["y"], r["theta"]] for r in record["robots"]})
            if record["target"] is not None:
                target = [record["target"]["x"], record["target"]["y"]]
            seen[record["seq"]] = (dict(poses), target)
        elif kind == "robot_state" and record["last_command"]:
            wheels[record["robot"]] = [record["last_command"][s] for s in ("left", "right")]
        elif kind == "telemetry" and record["mission"] != "waiting" and record["robots"] == ids:
            waiting.append(record)
        while waiting and final(waiting[0]):
            add_row(waiting.pop(0))
    for record in waiting:
        add_row(record)
    return rows


def test_plots_draw_the_recorded_series(run):
    lab = run["lab"]
    _summary, _metadata, messages = read_mcap(run["main"])
    rows = expected_rows(lab, messages)
    assert len(rows) > 10
    out = run["folder"] / "plots"
    result = plot_recording(run["main"], out, robot_id=ROBOT)
    i = [r.id for r in lab.robots].index(ROBOT)
    t = np.array([r["telemetry"]["stamp"] for r in rows])
    t -= t[0]
    v_d = np.array([np.hypot(*r["telemetry"]["p_velocity"][i]) for r in rows])
    p_speed = np.array([r["p_speeds"][i] for r in rows])
    errors = np.array([r["telemetry"]["task_errors"] for r in rows])
    alpha = np.array([r["telemetry"]["alpha"] for r in rows])
    trace = result.trace
    np.testing.assert_allclose(trace["t"], t)
    np.testing.assert_allclose(trace["poses"], [r["poses"] for r in rows])
    # The paper's figures from that trace draw exactly these series.
    speed = fig_speed(trace, ROBOT).axes[0].lines
    np.testing.assert_allclose(speed[0].get_xdata(), t)
    np.testing.assert_allclose(speed[0].get_ydata(), v_d)
    np.testing.assert_allclose(speed[1].get_ydata(), p_speed)
    assert speed[2].get_ydata()[0] == lab.robot(ROBOT).v_max_m_s
    for k, ax in enumerate(fig_errors(trace).axes):
        np.testing.assert_allclose(ax.lines[0].get_ydata(), errors[:, k])
    alpha_axes = fig_alpha(trace, ROBOT).axes
    for k in range(alpha.shape[1]):
        np.testing.assert_allclose(alpha_axes[3 * k + 1].lines[0].get_ydata(), alpha[:, k])
    page = fig_summary(trace, result.summary, ROBOT).axes
    for k in range(errors.shape[1]):
        np.testing.assert_allclose(page[2].lines[k].get_ydata(), errors[:, k])
        np.testing.assert_allclose(page[3].lines[k].get_ydata(), alpha[:, k])
    np.testing.assert_allclose(page[4].lines[0].get_ydata(), v_d)
    # The files: the figures as images, the trace as plotted and the summary of its metrics.
    names = {p.name for p in result.paths}
    assert {"fig1_snapshots.png", "fig3_speed.png", "summary.png", "trace.npz"} <= names
    for path in result.paths:
        if path.suffix == ".png":
            assert cv2.imread(str(path)).shape[0] > 200
    with np.load(out / "trace.npz") as saved:
        np.testing.assert_allclose(saved["p_velocity"][:, i], trace["p_velocity"][:, i])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == len(rows)
    assert summary["config"]["source"] == "truth"
    assert summary["max_command_speed_m_s"] == pytest.approx(
        max(np.hypot(*v) for r in rows for v in r["telemetry"]["p_velocity"])
    )
    assert summary["recording"]["written"] == run["counts"]


def test_the_recorded_trace_is_the_live_recorders(run):
    with open_recording(run["main"]) as recording:
        trace, builder = recorded_trace(recording, run["lab"])
    live = run["live_rows"][: len(trace["t"])]
    assert len(live) == len(trace["t"])
    for key in ("t", "p_velocity", "task_velocities", "alpha", "errors", "wheel_cmd", "state"):
        np.testing.assert_allclose(trace[key], [row[key] for row in live], err_msg=key)
    # Both pair each cycle with the truth stamped last before it, once that is final: the same
    # truth, however the two processes heard the streams interleave (the recording's last
    # cycles may have been cut off before the truth after them).
    settled = len(live) - builder.unsettled
    assert settled > 0.9 * len(live)
    for key in ("poses", "target", "wheel_applied", "p_speed"):
        np.testing.assert_array_equal(
            trace[key][:settled], [row[key] for row in live[:settled]], err_msg=key
        )


def without_truth(source: Path, target: Path) -> None:
    """A copy of a recording without sim/truth: what a real lab records."""
    with source.open("rb") as stream, target.open("wb") as out:
        reader = make_reader(stream)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start()
        for attachment in reader.iter_attachments():
            writer.add_attachment(
                attachment.create_time,
                attachment.log_time,
                attachment.name,
                attachment.media_type,
                attachment.data,
            )
        schemas = {
            i: writer.register_schema(s.name, s.encoding, s.data)
            for i, s in summary.schemas.items()
        }
        channels = {
            c.id: writer.register_channel(
                c.topic, c.message_encoding, schemas[c.schema_id], c.metadata
            )
            for c in summary.channels.values()
            if c.metadata["kind"] != "sim_truth"
        }
        for _schema, channel, m in reader.iter_messages():
            if channel.id in channels:
                writer.add_message(
                    channels[channel.id], m.log_time, m.data, m.publish_time, m.sequence
                )
        writer.finish()


def test_without_truth_the_trace_comes_from_vision_and_the_links(run, tmp_path):
    lab = run["lab"]
    copy = tmp_path / "real-lab.mcap"
    without_truth(run["main"], copy)
    _summary, _metadata, messages = read_mcap(copy)
    rows = expected_rows(lab, messages, source="vision")
    assert len(rows) > 10
    with open_recording(copy) as recording:
        trace, builder = recorded_trace(recording, lab)
    assert builder.source == "vision"
    np.testing.assert_allclose(trace["poses"], [r["poses"] for r in rows])
    np.testing.assert_allclose(trace["target"], [r["target"] for r in rows])
    wheels = np.array([r["wheels"] for r in rows])
    np.testing.assert_allclose(trace["wheel_applied"], wheels)
    # ‖v_P‖ of a unicycle from its rim speeds: forward (l + r)/2, lateral (Δ/b)(r − l)/2.
    ratio = np.array([r.half_axle_m / r.delta_p_m for r in lab.robots])
    forward = wheels.sum(axis=-1) / 2
    lateral = (wheels[..., 1] - wheels[..., 0]) / 2 / ratio
    np.testing.assert_allclose(trace["p_speed"], np.hypot(forward, lateral))
    assert np.abs(wheels).max() > 0.01  # the robots did move


# --- bad files ------------------------------------------------------------------------------


@pytest.fixture
def own_signals():
    """The commands run in-process install SIGINT/SIGTERM handlers: give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "flipped", "missing", "empty"])
def test_a_bad_file_is_a_one_line_error(run, tmp_path, capsys, damage, own_signals):
    data = run["main"].read_bytes()
    path = tmp_path / "bad.mcap"
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"this is not an MCAP file at all")
    elif damage == "flipped":  # the middle of a chunk: its CRC no longer matches
        middle = bytearray(data)
        for j in range(len(data) // 3, len(data) // 3 + 64):
            middle[j] ^= 0x5A
        path.write_bytes(bytes(middle))
    elif damage == "empty":
        path.write_bytes(b"")
    commands = [
        ["plot", str(path), "--out", str(tmp_path / "out")],
        ["replay", str(path), "--speed", "1000", "--wait", "0"],
    ]
    for argv in commands:
        capsys.readouterr()
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        # One error line, the last (a replay reports its plan first; damage inside a chunk
        # shows only when that chunk is read).
        lines = err.strip().splitlines()
        assert [line for line in lines if "error" in line] == lines[-1:], err
        assert lines[-1].startswith(f"nsblab {argv[0]}: error: {path}"), err


def test_record_into_an_unwritable_place_is_a_one_line_error(capsys, own_signals):
    # Listening: reachable, so no running lab is needed to get as far as the file.
    argv = ["record", "--out", "/proc/no-such-dir/run.mcap", "--duration", "1"]
    assert cli.main([*argv, "--listen", "tcp/127.0.0.1:0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nsblab record: error: /proc/no-such-dir/run.mcap: cannot write")
    assert cli.main(["record", "--out", "x.mcap", "--duration", "0"]) == 2
    assert "--duration must be > 0" in capsys.readouterr().err


def test_plot_errors_name_the_problem(run, tmp_path, capsys, own_signals):
    assert cli.main(["plot", str(run["main"]), "--out", str(tmp_path), "--robot", "99"]) == 2
    assert "--robot: robot 99 is not in this run" in capsys.readouterr().err
    # A recording of a lab whose mission never ran has no trace to plot.
    lab = isolated(run["lab"], "idle")
    path = tmp_path / "idle.mcap"
    with Bus(lab, "idle") as bus:
        recorder = Recorder(lab, bus, path).start()
        idle = Telemetry(
            seq=1,
            stamp=time.time(),
            cycle_s=0.0,
            tasks=["centroid"],
            task_errors=[0.1],
            alpha=[1.0],
            robots=[1],
            velocity_norms=[[0.0]],
            mission="waiting",
        )
        for _ in range(3):
            bus.put(bus.keys.telemetry, idle)
        wait_for(lambda: recorder.counts().get("telemetry") == 3)
        assert recorder.close() == {"telemetry": 3}
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "idle")]) == 2
    err = capsys.readouterr().err
    assert "no control cycle of the whole team with the mission running" in err
    assert "telemetry 3" in err
