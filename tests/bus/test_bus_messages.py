"""Message schemas: round trips, validation errors that name the field, fuzzing (only
MessageError ever comes out), and the JSON Schemas."""

from __future__ import annotations

import base64
import json
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsblab.bus.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    EStop,
    LastCommand,
    Message,
    MessageError,
    MissionCommand,
    MissionState,
    Odometry,
    Point2,
    PoseSet,
    RobotPose,
    RobotState,
    TargetEstimate,
    Telemetry,
    WheelCommand,
    decode,
    json_schema,
)

PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(256))
JPEG = b"\xff\xd8\xff\xe0" + b"\x00\x10JFIF" + bytes(100)
STAMP = 1_700_000_000.25


def examples() -> list[Message]:
    """One fully populated message of every kind."""
    return [
        PoseSet(
            seq=12,
            stamp=STAMP,
            robots=[
                RobotPose(id=0, x=0.1, y=0.2, theta=-3.1, cameras=["left", "right"], quality=0.8),
                RobotPose(id=5, x=1.5, y=1.4, theta=0.0, cameras=[], quality=0.0),
            ],
            target=TargetEstimate(x=0.8, y=1.1, vx=-0.02, vy=0.0),
        ),
        PoseSet(seq=0, stamp=0.0, robots=[], target=None),
        WheelCommand(
            robot=3, seq=12, stamp=STAMP + 0.01, capture_stamp=STAMP, left=-0.15, right=0.1
        ),
        RobotState(
            robot=3,
            stamp=STAMP,
            link="up",
            rtt_s=0.012,
            retries=2,
            failures=1,
            odometry=Odometry(left=-120000, right=5),
            ir=[0, 10, 1023, 4, 5, 6, 7, 8],
            last_command=LastCommand(seq=12, left=0.1, right=0.1, stamp=STAMP),
            stopped="",
        ),
        RobotState(robot=1, stamp=STAMP, link="down", stopped="estop"),
        Telemetry(
            seq=12,
            stamp=STAMP,
            cycle_s=0.0021,
            tasks=["obstacle_avoidance", "circumference"],
            task_errors=[0.0, 0.03],
            alpha=[1.0, 0.4],
            beta=0.75,
            robots=[0, 1, 2],
            velocity_norms=[[0.0, 0.0, 0.0], [0.1, 0.05, 0.15]],
            mission="entrapping",
        ),
        EStop(engaged=True, by="operator@lab", stamp=STAMP, reason="test"),
        EStop(engaged=False, by="operator", stamp=STAMP),
        MissionCommand(action="move_target", target=Point2(x=0.7, y=0.6), by="op", stamp=STAMP),
        MissionCommand(action="state"),
        MissionState(
            state="escorting", stamp=STAMP, elapsed_s=12.5, goal=Point2(x=0.76, y=0.7), detail=""
        ),
        MissionState(state="waiting", stamp=STAMP, accepted=False, detail="not paused"),
        CameraFrame(camera="left", seq=7, stamp=STAMP, encoding="png", data=PNG),
        CameraFrame(camera="right-2", seq=2**40, stamp=STAMP, encoding="jpeg", data=JPEG),
    ]


@pytest.mark.parametrize("message", examples(), ids=lambda m: m.KIND)
def test_round_trip_of_every_kind(message: Message) -> None:
    payload = message.encode()
    assert decode(payload) == message
    assert decode(payload, type(message)) == message
    assert isinstance(payload, bytes)


def test_the_examples_cover_the_kinds_of_the_design() -> None:
    design = {"pose_set", "wheel_command", "robot_state", "telemetry", "estop", "camera_frame"}
    design |= {"mission_command", "mission_state"}
    assert design <= {m.KIND for m in examples()} <= set(MESSAGE_TYPES)


def test_camera_frame_is_binary_not_base64() -> None:
    frame = CameraFrame(camera="left", seq=1, stamp=STAMP, encoding="png", data=PNG)
    payload = frame.encode()
    assert payload.endswith(PNG)  # the image bytes travel as they are
    assert len(payload) == 24 + len("left") + len(PNG)


def test_decode_with_the_wrong_kind_is_an_error() -> None:
    payload = EStop(engaged=True, by="x", stamp=STAMP).encode()
    with pytest.raises(MessageError) as err:
        decode(payload, WheelCommand)
    assert err.value.kind == "wheel_command"
    assert err.value.field == "kind"
    assert "got estop" in err.value.problem


def _cmd(**changes: object) -> bytes:
    data = json.loads(examples()[2].encode())
    data.update(changes)
    return json.dumps({k: v for k, v in data.items() if v is not ...}).encode()


def _poses(**changes: object) -> bytes:
    data = json.loads(examples()[0].encode())
    data.update(changes)
    return json.dumps(data).encode()


@pytest.mark.parametrize(
    ("payload", "kind", "field", "problem"),
    [
        (_cmd(left=2.5), "wheel_command", "left", "less than or equal to 2"),
        (_cmd(right="0.1"), "wheel_command", "right", "valid number"),
        (_cmd(robot=True), "wheel_command", "robot", "valid integer"),
        (_cmd(seq=-1), "wheel_command", "seq", "greater than or equal to 0"),
        (_cmd(stamp=...), "wheel_command", "stamp", "Field required"),
        (_cmd(v=2), "wheel_command", "v", "unsupported schema version"),
        (_cmd(v=...), "wheel_command", "(message)", "missing schema version"),
        (_cmd(speed=1), "wheel_command", "speed", "unknown field"),
        (_cmd(kind="warp"), "message", "(message)", "unknown kind warp"),
        (_cmd(kind=...), "message", "(message)", "missing 'kind'"),
        (_cmd(left=float("nan")), "wheel_command", "left", "finite"),
        (b"\xff\xfe", "message", "(message)", "Invalid JSON"),
        (b"[1, 2]", "message", "(message)", "object"),
        (
            _poses(robots=[{"id": 1, "x": 0, "y": 0, "theta": 0, "quality": 1.5}]),
            "pose_set",
            "robots[0].quality",
            "less than or equal to 1",
        ),
        (
            _poses(robots=[{"id": 1, "x": 0, "y": 0, "theta": 0}] * 2),
            "pose_set",
            "(message)",
            "robot listed twice: [1]",
        ),
        (_poses(target={"x": 1}), "pose_set", "target.y", "Field required"),
    ],
)
def test_validation_error_names_kind_field_and_problem(
    payload: bytes, kind: str, field: str, problem: str
) -> None:
    with pytest.raises(MessageError) as err:
        decode(payload)
    assert (err.value.kind, err.value.field) == (kind, field), str(err.value)
    assert problem in err.value.problem
    assert str(err.value) == f"{kind}: {field}: {err.value.problem}"


def test_telemetry_lists_must_align_with_tasks_and_robots() -> None:
    data = json.loads(examples()[5].encode())
    data["alpha"] = [1.0]
    with pytest.raises(MessageError, match="alpha has 1 entries for 2 tasks"):
        decode(json.dumps(data).encode())
    data = json.loads(examples()[5].encode())
    data["velocity_norms"][1] = [0.1]
    with pytest.raises(MessageError, match=r"velocity_norms\[1\] has 1 entries for 3 robots"):
        decode(json.dumps(data).encode())


def test_move_target_needs_a_target() -> None:
    with pytest.raises(MessageError, match="target is required for move_target"):
        decode(b'{"v":1,"kind":"mission_command","action":"move_target"}')


def _frame(**fields: object) -> bytes:
    header = {"magic": b"NSBF", "v": 1, "code": 2, "cam": b"left", "stamp": STAMP, "seq": 1}
    header.update(fields)
    packed = struct.pack(
        "<4sBBBxdQ",
        header["magic"],
        header["v"],
        header["code"],
        len(header["cam"]),
        header["stamp"],
        header["seq"],
    )
    return packed + header["cam"] + header.get("data", PNG)


@pytest.mark.parametrize(
    ("payload", "field", "problem"),
    [
        (b"NSBF\x01", "header", "shorter than the header"),
        (_frame(v=9), "v", "unsupported schema version 9"),
        (_frame(code=7), "encoding", "unknown encoding code 7"),
        (_frame(cam=b"\xff\xfe"), "camera", "not UTF-8"),
        (_frame(cam=b""), "camera", "at least 1 character"),
        (_frame(stamp=float("nan")), "stamp", "finite"),
        (_frame(data=JPEG), "(message)", "png signature"),
        (_frame(data=b""), "data", "at least 1 byte"),
    ],
)
def test_bad_camera_frames(payload: bytes, field: str, problem: str) -> None:
    with pytest.raises(MessageError) as err:
        decode(payload)
    assert (err.value.kind, err.value.field) == ("camera_frame", field), str(err.value)
    assert problem in err.value.problem


# --- fuzzing: whatever the bytes, decode returns a message or raises MessageError -----------


def _decodes_or_message_error(payload: bytes) -> bool:
    try:
        message = decode(payload)
    except MessageError:
        return False
    assert isinstance(message, Message)
    assert decode(message.encode()) == message  # what validates also round-trips
    return True


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(payload: bytes) -> None:
    _decodes_or_message_error(payload)
    _decodes_or_message_error(b"NSBF" + payload)


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(json_values)
def test_fuzz_random_json(value: object) -> None:
    _decodes_or_message_error(json.dumps(value).encode())


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from([m for m in examples() if not isinstance(m, CameraFrame)]),
    st.data(),
)
def test_fuzz_mutated_valid_messages(message: Message, data: st.DataObject) -> None:
    """Replace, drop or add one field of a valid message: valid or MessageError, never a crash."""
    fields = json.loads(message.encode())
    name = data.draw(st.sampled_from([*fields, "extra"]))
    if data.draw(st.booleans()) and name in fields:
        del fields[name]
    else:
        fields[name] = data.draw(json_values)
    _decodes_or_message_error(json.dumps(fields).encode())


def test_deeply_nested_json_is_a_message_error() -> None:
    with pytest.raises(MessageError, match="recursion limit"):
        decode(b"[" * 100_000)


# --- JSON Schemas ---------------------------------------------------------------------------


@pytest.mark.parametrize("message", examples(), ids=lambda m: m.KIND)
def test_json_schema_describes_the_record_form(message: Message) -> None:
    schema = json_schema(message.KIND)
    record = json.loads(message.model_dump_json())
    assert schema["type"] == "object"
    assert schema["additionalProperties"] is False
    assert schema["properties"]["kind"]["const"] == message.KIND
    assert set(record) <= set(schema["properties"])
    assert set(schema.get("required", [])) <= set(record)
    json.dumps(schema)  # plain JSON, ready for an MCAP schema record


def test_camera_frame_record_carries_base64_data() -> None:
    frame = examples()[-1]
    assert json_schema("camera_frame")["properties"]["data"]["contentEncoding"] == "base64"
    record = json.loads(frame.model_dump_json())
    assert base64.b64decode(record["data"]) == frame.data


def test_json_schema_of_an_unknown_kind() -> None:
    with pytest.raises(KeyError, match="unknown message kind 'nope'"):
        json_schema("nope")


def test_a_flood_of_duplicate_ids_is_rejected_with_a_short_error() -> None:
    robots = [{"id": i % 30, "x": 0.1, "y": 0.1, "theta": 0.0} for i in range(60_000)]
    with pytest.raises(MessageError) as caught:
        decode(_poses(robots=robots))
    assert caught.value.problem == "robot listed twice: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, …]"
