"""Versioned message schemas of the bus, with encode/decode and validation.

Every JSON message is an object ``{"v": 1, "kind": "<kind>", …fields}``; the camera frame is
binary (a fixed little-endian header, the camera id, then the encoded image bytes) so an image
is never inflated by base64. Units are SI: metres, radians, seconds, m/s at the wheel rim; a
``stamp`` is Unix time in seconds (``time.time()``).

``decode(payload)`` returns the message or raises :class:`MessageError`, which names the message
kind, the field (``robots[2].x``) and the problem; it never raises anything else, whatever the
bytes. ``json_schema(kind)`` gives the JSON Schema of a kind (for MCAP recording).
"""

from __future__ import annotations

import base64
import struct
from collections import Counter
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_serializer,
    model_validator,
)

SCHEMA_VERSION = 1
MAX_WHEEL_SPEED_M_S = 2.0  # plausibility bound, far above any Khepera; drivers clamp to the robot
MAX_TEXT = 200

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Stamp = Annotated[float, Field(ge=0, allow_inf_nan=False, description="Unix time, s")]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Count = Annotated[int, Field(ge=0)]
WheelSpeed = Annotated[
    float, Field(ge=-MAX_WHEEL_SPEED_M_S, le=MAX_WHEEL_SPEED_M_S, allow_inf_nan=False)
]
Name = Annotated[str, Field(min_length=1, max_length=64)]
Vector2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]
Wheels = Annotated[list[WheelSpeed], Field(min_length=2, max_length=2)]
Pose3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Text = Annotated[str, Field(max_length=MAX_TEXT)]
ESTOP_PHASE = "stopped (e-stop)"  # the mission's phase while an e-stop is latched
# waiting, a phase of the lab's mission (the escort: entrapping, escorting, done), paused,
# stopped or stopped (e-stop); phase names are the lab file's, so any short name.
MissionPhase = Annotated[str, Field(min_length=1, max_length=64)]


class MessageError(ValueError):
    """A payload that is not a valid message: which kind, which field, what is wrong."""

    def __init__(self, kind: str, field: str, problem: str) -> None:
        super().__init__(f"{kind}: {field}: {problem}")
        self.kind = kind
        self.field = field
        self.problem = problem


class _Part(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Message(_Part):
    """Base of every message: the schema version ``v`` and the ``kind`` tag."""

    KIND: ClassVar[str]
    v: Literal[1] = SCHEMA_VERSION

    @model_validator(mode="before")
    @classmethod
    def _version_on_the_wire(cls, data: Any, info: ValidationInfo) -> Any:
        # Built in Python, ``v`` defaults; received, it must be present so old senders are caught.
        if info.context == _WIRE and isinstance(data, dict) and "v" not in data:
            raise ValueError("missing schema version 'v'")
        return data

    def encode(self) -> bytes:
        """The wire form: compact UTF-8 JSON."""
        return self.model_dump_json().encode()


# --- poses ------------------------------------------------------------------------------------


class RobotPose(_Part):
    """One robot as the cameras saw it: wheel-axle centre C (m), heading θ (rad)."""

    id: Count
    x: Finite
    y: Finite
    theta: Finite
    cameras: list[Name] = Field(default_factory=list, description="ids of the cameras that saw it")
    quality: Fraction = 1.0


class TargetEstimate(_Part):
    """The target disc: position (m) and velocity estimate (m/s)."""

    x: Finite
    y: Finite
    vx: Finite = 0.0
    vy: Finite = 0.0


class PoseSet(Message):
    """``vision/poses``: every robot seen in one capture, and the target (null when unseen)."""

    KIND: ClassVar[str] = "pose_set"
    kind: Literal["pose_set"] = "pose_set"
    seq: Count
    stamp: Stamp = Field(description="capture time of the frames, Unix s")
    robots: list[RobotPose]
    target: TargetEstimate | None = None
    frames_at: Stamp | None = Field(
        default=None, description="when the vision node held the decoded frame set, Unix s"
    )
    locate_s: NonNegative | None = Field(default=None, description="localizer time of the set, s")

    @model_validator(mode="after")
    def _robots_once(self) -> PoseSet:
        counts = Counter(r.id for r in self.robots)  # linear: a flood of duplicates stays cheap
        if len(counts) != len(self.robots):
            twice = sorted(i for i, n in counts.items() if n > 1)
            shown = ", ".join(map(str, twice[:10])) + (", …" if len(twice) > 10 else "")
            raise ValueError(f"robot listed twice: [{shown}]")
        return self


class CameraStatus(_Part):
    """One camera over the last second: frame rate and the robots' markers it detected."""

    camera: Name
    fps: NonNegative
    markers: Count = 0
    offset_ms: Finite = Field(default=0.0, description="median capture stamp − the set's, ms")
    edge_bias_px: Finite = Field(default=0.0, description="corner bias applied (calibration), px")


class VisionStatus(Message):
    """``vision/status``: the localizer's health, about once a second (for the monitor)."""

    KIND: ClassVar[str] = "vision_status"
    kind: Literal["vision_status"] = "vision_status"
    stamp: Stamp
    cameras: list[CameraStatus]
    robots_seen_by_both: Count = 0
    disagreement_m: NonNegative = Field(default=0.0, description="largest two-camera gap, m")
    missing: list[Count] = Field(default_factory=list, description="robots reported missing")
    locate_ms: NonNegative = Field(default=0.0, description="median localizer time per set")
    warnings: list[Text] = Field(default_factory=list, max_length=20)
    skew_ms: NonNegative = Field(default=0.0, description="median capture-stamp spread of a set")
    calibration_warnings: list[Text] = Field(default_factory=list, max_length=20)


# --- commands and robot state -----------------------------------------------------------------


class WheelCommand(Message):
    """``robot/{id}/cmd``: wheel rim speeds (m/s) answering pose set ``seq``."""

    KIND: ClassVar[str] = "wheel_command"
    kind: Literal["wheel_command"] = "wheel_command"
    robot: Count
    seq: Count = Field(description="seq of the pose set this command answers")
    stamp: Stamp = Field(description="when the controller sent it, Unix s")
    capture_stamp: Stamp = Field(description="capture stamp of that pose set, for latency")
    left: WheelSpeed
    right: WheelSpeed
    apply_at: Stamp | None = Field(
        default=None, description="Unix s at which the wheels must take these speeds; None: at once"
    )


class Odometry(_Part):
    """Wheel encoder counters (pulses, signed, as the robot reports them)."""

    left: int
    right: int


class LastCommand(_Part):
    """The last speeds written to the serial link, and when."""

    seq: Count
    left: WheelSpeed
    right: WheelSpeed
    stamp: Stamp = Field(description="when it was written to the serial link, Unix s")
    apply_at: Stamp | None = Field(default=None, description="its scheduled instant, Unix s")
    sent: Stamp | None = Field(default=None, description="when the controller sent it, Unix s")
    received: Stamp | None = Field(default=None, description="when the driver got it, Unix s")
    acked_s: NonNegative | None = Field(default=None, description="the write's round trip, s")


class RobotState(Message):
    """``robot/{id}/state``: a driver's view of one robot's link and sensors."""

    KIND: ClassVar[str] = "robot_state"
    kind: Literal["robot_state"] = "robot_state"
    robot: Count
    stamp: Stamp
    link: Literal["up", "down"]
    rtt_s: NonNegative | None = Field(default=None, description="last round-trip time, s")
    retries: Count = 0
    failures: Count = 0
    odometry: Odometry | None = None
    ir: list[Annotated[int, Field(ge=0, le=1023)]] | None = Field(default=None, max_length=8)
    last_command: LastCommand | None = None
    stopped: Text = Field(default="", description="why the driver holds it stopped, '' if not")
    written: Count = Field(default=0, description="commands written since the driver started")
    late: Count = Field(default=0, description="of those, written after their instant")
    expired: Count = Field(default=0, description="commands superseded or too old: never written")


class Point2(_Part):
    """A floor point (m)."""

    x: Finite
    y: Finite


# --- controller -------------------------------------------------------------------------------


class HeldRobot(_Part):
    """A robot the controller leaves out of the team this cycle (zero command) and why."""

    id: Count
    reason: Text


class Telemetry(Message):
    """``controller/telemetry``: one control cycle, aligned lists per task (priority order).

    ``task_errors[k]`` = ‖σ_{k,d} − σ_k‖, ``alpha[k]`` = ᾱ_k ∈ [0, 1] (paper eq. 10), ``beta``
    the operational-space factor, ``velocity_norms[k][j]`` = ‖ᾱ_k v̄_k‖ of robot ``robots[j]``.
    """

    KIND: ClassVar[str] = "telemetry"
    kind: Literal["telemetry"] = "telemetry"
    seq: Count = Field(description="seq of the pose set of this cycle")
    stamp: Stamp
    cycle_s: NonNegative = Field(description="compute time of the cycle, s")
    tasks: list[Name]
    task_errors: list[NonNegative]
    alpha: list[Fraction]
    beta: Fraction = 1.0
    robots: list[Count]
    velocity_norms: list[list[NonNegative]]
    mission: MissionPhase
    task_velocities: list[list[Vector2]] = Field(
        default_factory=list, description="v̄_k of each robot before scaling, m/s [task][robot]"
    )
    p_velocity: list[Vector2] = Field(
        default_factory=list, description="final commanded v_P per robot, m/s"
    )
    wheel_speeds: list[Wheels] = Field(
        default_factory=list, description="commanded rim speeds (left, right) per robot, m/s"
    )
    entrapped: bool = False
    target_arrived: bool = False
    goal: Point2 | None = Field(default=None, description="where the target is being taken (m)")
    excluded: list[HeldRobot] = Field(
        default_factory=list, description="robots held still this cycle, and why"
    )
    target_moving: bool | None = Field(
        default=None, description="the mission's phase moves the target (None: older node)"
    )
    entrapment_error: NonNegative | None = Field(
        default=None, description="the worst entrapment error of the cycle, m"
    )

    @model_validator(mode="after")
    def _aligned(self) -> Telemetry:
        n = len(self.tasks)
        for name in ("task_errors", "alpha", "velocity_norms"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} tasks")
        for k, row in enumerate(self.velocity_norms):
            if len(row) != len(self.robots):
                raise ValueError(
                    f"velocity_norms[{k}] has {len(row)} entries for {len(self.robots)} robots"
                )
        per_robot = [("p_velocity", self.p_velocity), ("wheel_speeds", self.wheel_speeds)]
        per_robot += [(f"task_velocities[{k}]", row) for k, row in enumerate(self.task_velocities)]
        for name, rows in per_robot:
            if rows and len(rows) != len(self.robots):
                raise ValueError(f"{name} has {len(rows)} entries for {len(self.robots)} robots")
        if self.task_velocities and len(self.task_velocities) != n:
            raise ValueError(f"task_velocities has {len(self.task_velocities)} rows for {n} tasks")
        return self


class MissionCommand(Message):
    """Query payload on ``controller/mission``; ``state`` only reads the mission state."""

    KIND: ClassVar[str] = "mission_command"
    kind: Literal["mission_command"] = "mission_command"
    action: Literal["start", "pause", "resume", "stop", "move_target", "state", "next"]
    target: Point2 | None = Field(default=None, description="new goal of move_target (m)")
    by: Name = "operator"
    stamp: Stamp = 0.0

    @model_validator(mode="after")
    def _target_for_move(self) -> MissionCommand:
        if (self.action == "move_target") != (self.target is not None):
            raise ValueError("target is required for move_target and only for it")
        return self


class MissionState(Message):
    """Reply of ``controller/mission``: the phase and, for a refused command, why."""

    KIND: ClassVar[str] = "mission_state"
    kind: Literal["mission_state"] = "mission_state"
    state: MissionPhase
    stamp: Stamp
    elapsed_s: NonNegative = 0.0
    goal: Point2 | None = Field(default=None, description="where the target is being taken (m)")
    accepted: bool = True
    detail: Text = ""
    phase_index: int | None = Field(default=None, description="index into phases, if in one")
    phases: list[Name] = Field(default_factory=list, description="the mission's phases")
    until: Text = Field(default="", description="what ends the current phase, in words")
    progress: Text = Field(default="", description="how far that condition is")


# --- safety -----------------------------------------------------------------------------------


class EStop(Message):
    """``control/estop``: ``engaged`` stops every robot, latched until a message with False."""

    KIND: ClassVar[str] = "estop"
    kind: Literal["estop"] = "estop"
    engaged: bool
    by: Name
    stamp: Stamp
    reason: Text = ""


class NodeStats(Message):
    """Reply of ``node/{name}/stats``: what a node's bus received, dropped as invalid, and the
    messages whose handler failed, per kind — so malformed traffic is observable, not silent —
    and the CPU the node's process (and its helper processes) used."""

    KIND: ClassVar[str] = "node_stats"
    kind: Literal["node_stats"] = "node_stats"
    node: Name
    stamp: Stamp
    received: dict[Name, Count] = Field(default_factory=dict)
    dropped: dict[Name, Count] = Field(default_factory=dict)
    handler_errors: dict[Name, Count] = Field(default_factory=dict)
    # Optional (an older node sends none): CPU seconds of all the node's threads and wall
    # seconds since it started, and the CPU seconds of helper processes it owns (nsblab.bus.cpu).
    cpu_s: NonNegative | None = None
    wall_s: NonNegative | None = None
    children: dict[Name, NonNegative] = Field(default_factory=dict)


# --- emulated lab ---------------------------------------------------------------------------


class SimFault(Message):
    """Query payload (and reply) of ``sim/fault``: inject a fault into one emulated robot now.

    ``disconnect_for_s`` unplugs its radio link for that long (the robot keeps its last speed,
    as a real one does); ``reboot`` power-cycles it; ``reconnect`` plugs the link back in now,
    ending a disconnect early. The reply echoes what was applied.
    """

    KIND: ClassVar[str] = "sim_fault"
    kind: Literal["sim_fault"] = "sim_fault"
    robot: Count
    disconnect_for_s: NonNegative | None = None
    reboot: bool = False
    by: Name = "operator"
    reconnect: bool = False


class RefCard(_Part):
    """A reference card staged in the emulated arena: marker id, centre and face height (m)."""

    id: Count
    x: Finite
    y: Finite
    z: NonNegative
    size: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = Field(
        description="marker side, m"
    )


class SimScene(Message):
    """Query payload (and reply) of ``sim/scene``: the hardware steps staged for the cameras.

    Each query replaces the whole staging (``SimScene()`` is the clean lab): reference cards
    laid out for calibration, robots whose marker is covered, robots lifted out of view, cameras
    that deliver near-black frames (``dark``) or none at all (``silent``).
    """

    KIND: ClassVar[str] = "sim_scene"
    kind: Literal["sim_scene"] = "sim_scene"
    references: list[RefCard] = Field([], max_length=200)
    covered: list[Count] = Field([], max_length=200)
    robots_visible: bool = True
    dark: list[Name] = Field([], max_length=32)
    silent: list[Name] = Field([], max_length=32)
    by: Name = "operator"


class SimTruth(Message):
    """``sim/truth``: the emulator's true world (emulated labs only), for judging a live run.

    Per robot (``robots`` order): the axle-centre pose (x, y, θ), the wheel rim speeds the world
    applies (left, right, m/s) and ‖v_P‖ (m/s); the target's true position (m).
    """

    KIND: ClassVar[str] = "sim_truth"
    kind: Literal["sim_truth"] = "sim_truth"
    stamp: Stamp
    t: NonNegative = Field(description="emulator time since start, s")
    robots: list[Count]
    poses: list[Pose3]
    wheel_speeds: list[Vector2]
    p_speeds: list[NonNegative]
    target: Vector2
    target_moving: bool = False

    @model_validator(mode="after")
    def _aligned(self) -> SimTruth:
        for name in ("poses", "wheel_speeds", "p_speeds"):
            if len(getattr(self, name)) != len(self.robots):
                raise ValueError(
                    f"{name} has {len(getattr(self, name))} entries for {len(self.robots)} robots"
                )
        return self


# --- camera frames (binary) -------------------------------------------------------------------

FRAME_MAGIC = b"NSBF"
# magic, version, encoding code, camera-id length, pad, stamp (s), seq
_FRAME_HEADER = struct.Struct("<4sBBBxdQ")
_ENCODINGS = {"jpeg": 1, "png": 2, "raw": 3}
_SIGNATURES = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
FRAME_HEADER = _FRAME_HEADER  # public: observers read a frame's stamp without decoding it
RAW_HEADER = struct.Struct("<HH")  # a raw image's width, height (px), then H·W·3 BGR bytes


class CameraFrame(Message):
    """``sim/camera/{cam}``: one encoded image and its capture stamp.

    Wire form: ``<4sBBBxdQ`` header (magic ``NSBF``, version, encoding 1=jpeg/2=png/3=raw,
    camera-id length, pad, stamp, seq), the UTF-8 camera id, then the image bytes. A raw image
    is ``<HH`` width, height, then the H·W·3 bytes of the BGR array: no encode or decode cost,
    for loopback labs where bandwidth is free.
    """

    KIND: ClassVar[str] = "camera_frame"
    kind: Literal["camera_frame"] = "camera_frame"
    camera: Name
    seq: Count
    stamp: Stamp
    encoding: Literal["jpeg", "png", "raw"]
    data: bytes = Field(min_length=1)

    @model_validator(mode="after")
    def _signature(self) -> CameraFrame:
        if self.encoding == "raw":
            raw_shape(self.data)
        elif not self.data.startswith(_SIGNATURES[self.encoding]):
            raise ValueError(f"data does not start with the {self.encoding} signature")
        return self

    @field_serializer("data", when_used="json")
    def _data_base64(self, data: bytes) -> str:
        return base64.b64encode(data).decode()  # the JSON record form (standard alphabet)

    def encode(self) -> bytes:
        camera = self.camera.encode()
        code = _ENCODINGS[self.encoding]
        header = _FRAME_HEADER.pack(
            FRAME_MAGIC, SCHEMA_VERSION, code, len(camera), self.stamp, self.seq
        )
        return header + camera + self.data


def raw_shape(data: bytes) -> tuple[int, int]:
    """(height, width) of a raw frame's data; ValueError unless it holds exactly H·W·3 bytes."""
    if len(data) < RAW_HEADER.size:
        raise ValueError("raw data shorter than its width/height header")
    width, height = RAW_HEADER.unpack_from(data)
    if width == 0 or height == 0 or len(data) - RAW_HEADER.size != width * height * 3:
        raise ValueError(
            f"raw data of {len(data) - RAW_HEADER.size} bytes is not {width}x{height}x3"
        )
    return height, width


def raw_frame_data(image: Any) -> bytes:
    """The raw frame data of an HxWx3 uint8 BGR array (numpy): header, then its bytes."""
    height, width = image.shape[:2]
    return RAW_HEADER.pack(width, height) + image.tobytes()


def _decode_frame(payload: bytes) -> CameraFrame:
    kind = CameraFrame.KIND
    if len(payload) < _FRAME_HEADER.size:
        raise MessageError(kind, "header", f"{len(payload)} bytes, shorter than the header")
    _magic, version, code, cam_len, stamp, seq = _FRAME_HEADER.unpack_from(payload)
    if version != SCHEMA_VERSION:
        raise MessageError(kind, "v", f"unsupported schema version {version}")
    names = {c: n for n, c in _ENCODINGS.items()}
    if code not in names:
        raise MessageError(kind, "encoding", f"unknown encoding code {code}")
    start = _FRAME_HEADER.size
    try:
        camera = payload[start : start + cam_len].decode()
    except UnicodeDecodeError:
        raise MessageError(kind, "camera", "not UTF-8") from None
    fields = {"v": version, "camera": camera, "seq": seq, "stamp": stamp, "encoding": names[code]}
    fields["data"] = payload[start + cam_len :]
    return _validate_python(CameraFrame, fields)


# --- decoding ---------------------------------------------------------------------------------

_WIRE = "wire"
JSON_KINDS: tuple[type[Message], ...] = (
    PoseSet,
    WheelCommand,
    RobotState,
    Telemetry,
    MissionCommand,
    MissionState,
    EStop,
    NodeStats,
    SimFault,
    SimTruth,
    VisionStatus,
    SimScene,
)
MESSAGE_TYPES: dict[str, type[Message]] = {m.KIND: m for m in (*JSON_KINDS, CameraFrame)}
_JSON_ADAPTER: TypeAdapter[Any] = TypeAdapter(
    Annotated[
        PoseSet
        | WheelCommand
        | RobotState
        | Telemetry
        | MissionCommand
        | MissionState
        | EStop
        | NodeStats
        | SimFault
        | SimTruth
        | VisionStatus
        | SimScene,
        Field(discriminator="kind"),
    ]
)
M = TypeVar("M", bound=Message)


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """The message in ``payload``; with ``expect``, it must be of that kind.

    Raises MessageError (and nothing else) for anything that is not a valid message.
    """
    data = bytes(payload)
    if data.startswith(FRAME_MAGIC):
        message: Message = _decode_frame(data)
    else:
        try:
            message = _JSON_ADAPTER.validate_json(data, strict=True, context=_WIRE)
        except ValidationError as exc:
            raise _message_error(exc, expect.KIND if expect else "message") from None
    if expect is not None and not isinstance(message, expect):
        raise MessageError(expect.KIND, "kind", f"expected {expect.KIND}, got {message.KIND}")
    return message  # type: ignore[return-value]


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of a message kind, for its JSON record form ``model_dump_json()``.

    A camera frame's record form carries ``data`` in base64 (its wire form is binary).
    """
    try:
        model = MESSAGE_TYPES[kind]
    except KeyError:
        raise KeyError(f"unknown message kind {kind!r}; known: {sorted(MESSAGE_TYPES)}") from None
    schema = model.model_json_schema(mode="serialization")
    if model is CameraFrame:
        schema["properties"]["data"] = {"type": "string", "contentEncoding": "base64"}
    return schema


def _validate_python(model: type[M], fields: dict[str, Any]) -> M:
    try:
        return model.model_validate(fields, strict=True, context=_WIRE)
    except ValidationError as exc:
        raise _message_error(exc, model.KIND) from None


def _message_error(exc: ValidationError, fallback_kind: str) -> MessageError:
    err = exc.errors(include_url=False, include_input=False)[0]
    loc = list(err["loc"])
    kind = fallback_kind
    if loc and isinstance(loc[0], str) and loc[0] in MESSAGE_TYPES:
        kind = str(loc.pop(0))  # the discriminated union names the member first
    return MessageError(kind, _field_path(loc), _problem(err))


def _field_path(loc: list[str | int]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(message)"


def _problem(err: Any) -> str:
    kind = err["type"]
    ctx = err.get("ctx") or {}
    if kind == "union_tag_invalid":
        return f"unknown kind {ctx.get('tag')}; expected one of {ctx.get('expected_tags')}"
    if kind == "union_tag_not_found":
        return "missing 'kind'"
    if kind == "literal_error" and err["loc"] and err["loc"][-1] == "v":
        return f"unsupported schema version (expected {SCHEMA_VERSION})"
    if kind == "extra_forbidden":
        return "unknown field"
    message = str(err["msg"]).removeprefix("Value error, ")
    return message[:MAX_TEXT]
