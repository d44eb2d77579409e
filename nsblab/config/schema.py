"""The typed schema of a lab file.

One YAML file describes a lab: its robots, arena, cameras, vision, controller, mission and Zenoh
settings. Every quantity is SI (metres, seconds, radians, m/s at the wheel rim). Models forbid
unknown fields so a typo fails at load instead of being silently ignored.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    field_validator,
    model_validator,
)

from nsblab.config.mission import Condition as ConditionSpec
from nsblab.config.mission import parse_condition
from nsblab.config.tasks import (
    CentroidParams,
    CircumferenceParams,
    ObstacleAvoidanceParams,
    PolygonParams,
    TaskConfig,
)

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True)


class Point(Strict):
    x: float
    y: float


class Pose(Strict):
    """A floor pose: the wheel-axle centre C and the heading θ (rad, from the x-axis)."""

    x: float
    y: float
    theta: float = 0.0


# --- robots ---------------------------------------------------------------------------------


class LatencyModel(Strict):
    """Bluetooth SPP latency added to every reply: mean and uniform jitter (s)."""

    mean_s: NonNegativeFloat = 0.0
    jitter_s: NonNegativeFloat = 0.0


class Faults(Strict):
    """Faults the emulator injects on one robot's link."""

    drop_reply: Probability = 0.0
    corrupt_byte: Probability = 0.0
    stall_probability: Probability = 0.0
    stall_s: NonNegativeFloat = 0.0
    disconnect_at_s: NonNegativeFloat | None = None
    disconnect_for_s: NonNegativeFloat = 0.0
    reboot_at_s: NonNegativeFloat | None = None
    reboot_for_s: NonNegativeFloat = 0.3  # boot time: deaf and stopped, then the banner


class Emulation(Strict):
    """Realism of an emulated robot's serial link (ignored for real robots)."""

    baud: Literal[0, 9600, 19200, 38400, 57600, 115200] = 0  # 0: no byte timing
    latency: LatencyModel = LatencyModel()
    faults: Faults = Faults()
    ir_noise: NonNegativeFloat = 5.0  # std of the IR reading noise, in sensor units
    seed: int | None = None


#: The firmware clamps D arguments to −127..127 speed units: a real robot drives that fast.
PHYSICAL_MAX_UNITS = 127


class Robot(Strict):
    """One Khepera II: identity, link, geometry, units and limits.

    Two kinds of wheel limit, both rim speeds (m/s):

    * ``wheel_speed_min_m_s``/``wheel_speed_max_m_s`` — the controller's limits (may be
      asymmetric): the box the actuator-space saturation keeps every wheel inside and the clamp
      the driver applies to every command, for safety;
    * ``wheel_speed_physical_max_m_s`` — what the robot itself can do, symmetric: ±127 speed
      units (127 × ``speed_unit_m_s`` = 1.016 m/s by default). The simulated world and the
      emulator clamp to it, so an unmanaged command shows what a real robot would do with it.
    """

    id: Annotated[int, Field(ge=0)]
    marker_id: Annotated[int, Field(ge=0)]
    link: str = Field(min_length=1, description="pyserial URL, e.g. /dev/rfcomm0 or socket://")
    wheel_radius_m: PositiveFloat = 0.008
    half_axle_m: PositiveFloat = 0.0265
    delta_p_m: PositiveFloat = 0.0265
    speed_unit_m_s: PositiveFloat = 0.008  # rim speed of one unit (1 pulse / 10 ms)
    encoder_m_per_pulse: PositiveFloat = 0.00008
    wheel_speed_min_m_s: float = -0.15
    wheel_speed_max_m_s: float = 0.15
    # Default: PHYSICAL_MAX_UNITS × speed_unit_m_s, filled in by _physical_limit_from_units.
    wheel_speed_physical_max_m_s: PositiveFloat = PHYSICAL_MAX_UNITS * 0.008
    v_max_m_s: PositiveFloat = 0.15
    body_radius_m: PositiveFloat = 0.035
    marker_size_m: PositiveFloat = 0.04
    marker_height_m: NonNegativeFloat = 0.05
    yaw_offset_rad: float = 0.0
    start: Pose | None = None
    emulation: Emulation = Emulation()

    @model_validator(mode="before")
    @classmethod
    def _physical_limit_from_units(cls, data: object) -> object:
        if isinstance(data, dict) and data.get("wheel_speed_physical_max_m_s") is None:
            unit = data.get("speed_unit_m_s", cls.model_fields["speed_unit_m_s"].default)
            if isinstance(unit, int | float) and not isinstance(unit, bool):
                data = {**data, "wheel_speed_physical_max_m_s": PHYSICAL_MAX_UNITS * unit}
        return data

    @model_validator(mode="after")
    def _wheel_limits_bracket_zero(self) -> Robot:
        if not self.wheel_speed_min_m_s < 0 < self.wheel_speed_max_m_s:
            raise ValueError("wheel_speed_min_m_s < 0 < wheel_speed_max_m_s must hold")
        return self

    @model_validator(mode="after")
    def _physical_limit_covers_the_controller(self) -> Robot:
        """The controller may not ask for more than the robot can do, nor the robot be said to
        do more than the firmware's ±127 units."""
        physical = self.wheel_speed_physical_max_m_s
        widest = max(-self.wheel_speed_min_m_s, self.wheel_speed_max_m_s)
        if physical < widest - 1e-12:
            raise ValueError(
                f"wheel_speed_physical_max_m_s ({physical:g} m/s) must be >= the controller's"
                f" wheel limits (wheel_speed_min_m_s/wheel_speed_max_m_s reach {widest:g} m/s)"
            )
        ceiling = PHYSICAL_MAX_UNITS * self.speed_unit_m_s
        if physical > ceiling + 1e-12:
            raise ValueError(
                f"wheel_speed_physical_max_m_s ({physical:g} m/s) exceeds what the firmware"
                f" drives: {PHYSICAL_MAX_UNITS} units × speed_unit_m_s = {ceiling:g} m/s"
            )
        return self

    @property
    def physical_max_units(self) -> int:
        """The physical limit in speed units (pulses / 10 ms), at most 127."""
        units = math.floor(self.wheel_speed_physical_max_m_s / self.speed_unit_m_s + 1e-9)
        return min(units, PHYSICAL_MAX_UNITS)


class Obstacle(Strict):
    x: float
    y: float
    radius_m: NonNegativeFloat = 0.0


class Arena(Strict):
    width_m: PositiveFloat = 1.6
    height_m: PositiveFloat = 1.5
    obstacles: list[Obstacle] = []
    leave_margin_m: NonNegativeFloat = 0.0  # a robot whose C leaves the arena by more is stopped


class TargetDisc(Strict):
    radius_m: PositiveFloat = 0.04
    height_m: NonNegativeFloat = 0.002


# --- cameras and vision ---------------------------------------------------------------------


class CameraMount(Strict):
    """Pose of an overhead camera in the floor frame: position (m) and where it looks."""

    x: float
    y: float
    z: PositiveFloat
    look_at: Point
    roll_rad: float = 0.0


class Intrinsics(Strict):
    fx: PositiveFloat
    fy: PositiveFloat
    cx: float
    cy: float
    dist: list[float] = []


class SensorModel(Strict):
    """What the virtual camera's sensor and encoder do to the light (virtual cameras only).

    Linear light e = full_well_e · L (L ∈ [0, 1]) is mosaiced, gets shot noise √e and read noise
    read_noise_e (electrons, Gaussian), is encoded as L^(1/gamma) in 8 bits, demosaiced and JPEG
    compressed. Motion blur spreads each moving robot over exposure_s; a rolling shutter reads the
    rows top to bottom over rolling_shutter_s.
    """

    gamma: Annotated[float, Field(ge=1.0, le=3.0)] = 2.2  # output encoding; 1.0 = linear
    bayer: Literal["none", "RGGB", "BGGR", "GRBG", "GBRG"] = "RGGB"
    demosaic: Literal["bilinear", "edge_aware"] = "bilinear"
    full_well_e: PositiveFloat = 6000.0  # electrons at white
    read_noise_e: NonNegativeFloat = 4.0
    jpeg_quality: Annotated[int, Field(ge=0, le=100)] = 90  # 0: no compression
    exposure_s: NonNegativeFloat = 0.016
    rolling_shutter_s: NonNegativeFloat = 0.0  # readout time top to bottom; 0: global shutter


class CaptureSettings(Strict):
    """What ``nsblab capture`` asks of a real camera (OpenCV/V4L2); None leaves the camera's own.

    Each is set with ``cv2.VideoCapture.set`` and read back; a camera that ignores one is
    reported, not an error. Units are the driver's (V4L2 ``exposure``: 100 µs).
    """

    fourcc: str | None = Field(None, pattern=r"^[A-Z0-9]{4}$")  # MJPG: 1280×960 at 15 fps on USB 2
    fps: PositiveFloat | None = None
    auto_exposure: bool | None = None  # V4L2 CAP_PROP_AUTO_EXPOSURE: 1 manual, 3 auto
    exposure: float | None = None
    gain: NonNegativeFloat | None = None
    auto_white_balance: bool | None = None
    white_balance_k: Annotated[int, Field(ge=2000, le=10000)] | None = None
    autofocus: bool | None = None  # off for a fixed overhead camera
    focus: NonNegativeFloat | None = None


class Camera(Strict):
    """One camera: its source string and, for the virtual camera, how it is mounted."""

    id: str = Field(min_length=1)
    source: str = Field(min_length=1, description="device index, /dev/videoN, URL, file://, sim://")
    width: Annotated[int, Field(gt=0)] = 1280
    height: Annotated[int, Field(gt=0)] = 960
    period_s: PositiveFloat = 0.07
    fov_deg: Annotated[float, Field(gt=0, lt=180)] = 70.0  # horizontal field of view (virtual)
    mount: CameraMount | None = None
    intrinsics: Intrinsics | None = None
    calibration: str | None = None  # path of the homography file written by `nsblab calibrate`
    # Rendering realism for the virtual camera.
    blur_px: NonNegativeFloat = 0.6
    noise_std: NonNegativeFloat = 2.0
    vignetting: Probability = 0.25
    drop_frame: Probability = 0.0
    late_frame: Probability = 0.0
    # Exposure → grab of a live camera (a USB camera: 30–100 ms): taken off its frames' stamps, so a
    # pose set is stamped at the exposure and the controller's horizon covers the latency.
    latency_s: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    # None: the display-space renderer; set: blur and vignetting in linear light, then the
    # sensor model (which makes its own noise: noise_std is ignored, and refused if changed).
    sensor: SensorModel | None = None
    capture_offset_s: NonNegativeFloat = 0.0  # the virtual camera's grid starts this much later
    capture: CaptureSettings = CaptureSettings()  # real cameras: exposure, format (nsblab capture)

    @model_validator(mode="after")
    def _sensor_and_offset_consistent(self) -> Camera:
        # A dumped lab carries the default noise_std, so only another value is a contradiction.
        default_noise = type(self).model_fields["noise_std"].default
        if self.sensor is not None and self.noise_std not in (0.0, default_noise):
            raise ValueError(
                f"camera {self.id!r}: noise_std applies only without sensor "
                "(the sensor model makes its own shot and read noise): drop one of them"
            )
        if self.capture_offset_s >= self.period_s:
            raise ValueError(
                f"camera {self.id!r}: capture_offset_s {self.capture_offset_s} must be below "
                f"period_s {self.period_s}"
            )
        return self


class HsvRange(Strict):
    lower: tuple[int, int, int] = (20, 100, 100)
    upper: tuple[int, int, int] = (35, 255, 255)


class ArucoTuning(Strict):
    """ArUco detector parameters; the defaults read markers under real blur (design 11, §3)."""

    group_distance: Annotated[float, Field(ge=0, le=0.5)] = 0.05  # minGroupDistance
    cell_margin: Annotated[float, Field(ge=0, le=0.45)] = 0.35  # ...IgnoredMarginPerCell
    pixels_per_cell: Annotated[int, Field(ge=4, le=16)] = 10  # perspectiveRemovePixelPerCell
    threshold_windows: tuple[int, int, int] = (3, 23, 10)  # adaptive window min, max, step


class Vision(Strict):
    aruco_dictionary: str = "DICT_4X4_50"
    corner_refinement: Literal["none", "subpix", "contour", "apriltag", "edges"] = "edges"
    # the cameras' encoding γ, undone across a marker's edge by the "edges" refinement
    edge_gamma: Annotated[float, Field(ge=1.0, le=3.0)] = 2.2
    target_hsv: HsvRange = HsvRange()
    target_min_area_px: PositiveFloat = 50
    target_max_area_px: PositiveFloat = 200000
    missing_after_frames: Annotated[int, Field(ge=1)] = 3
    pair_tolerance_s: PositiveFloat = 0.040
    disagreement_warn_m: PositiveFloat = 0.01
    target_velocity_frames: Annotated[int, Field(ge=2)] = 5  # least-squares window (frame sets)
    detector: ArucoTuning = ArucoTuning()
    robot_velocity_frames: Annotated[int, Field(ge=2)] = 3  # pose-track window (frame sets)
    full_search_period_s: Annotated[
        float,
        Field(
            ge=0,
            le=60,
            description="How often (s of capture time, 0…60) every camera's whole frame is "
            "searched while all robots and the target are tracked in windows around their "
            "predicted places; a tracked robot lost from its windows searches at once, one gone "
            "from view is looked for in the frames' border strips. 0: the whole frame every "
            "set (no tracking).",
        ),
    ] = 1.0


# --- controller -----------------------------------------------------------------------------


# Task entries, built-in types and plug-ins: their models and resolution in config/tasks.py.
ObstacleAvoidanceTask = ObstacleAvoidanceParams
CircumferenceTask = CircumferenceParams
CentroidTask = CentroidParams
PolygonTask = PolygonParams

SaturationMethod = Literal["none", "uniform", "worst_case", "sequential", "sequential_norm"]
SaturationSpace = Literal["operational", "actuator"]
Projection = Literal["nested", "augmented"]
# The one list of each, for the checks and help texts outside the schema.
SATURATION_METHODS: tuple[str, ...] = get_args(SaturationMethod)
SATURATION_SPACES: tuple[str, ...] = get_args(SaturationSpace)
PROJECTIONS: tuple[str, ...] = get_args(Projection)


class Saturation(Strict):
    method: SaturationMethod = "sequential"
    space: SaturationSpace = "operational"


def _paper_tasks() -> list:
    return [ObstacleAvoidanceTask(), CircumferenceTask(), CentroidTask(), PolygonTask()]


class Controller(Strict):
    """The NSB controller: tasks in priority order (highest first), projection and saturation."""

    tasks: list[TaskConfig] = Field(default_factory=_paper_tasks, min_length=1)
    projection: Projection = "nested"
    saturation: Saturation = Saturation()
    radius_m: PositiveFloat = 0.30  # radius of the escort circle (tasks 2 and 4)
    damping: NonNegativeFloat = 1e-3  # damped-least-squares λ of the singularity-robust inverse
    singular_threshold: NonNegativeFloat = 1e-6
    command_timeout_periods: Annotated[int, Field(ge=1)] = 3
    # L: capture stamp → the instant a command takes effect; 0 means "write at once".
    actuation_delay_s: Annotated[float, Field(ge=0, le=1.0)] = 0.14
    compensation: Literal["predict", "none"] = "predict"  # predict the state at that instant?

    @field_validator("tasks")
    @classmethod
    def _each_task_once(cls, tasks: list) -> list:
        kinds = [t.label for t in tasks]  # two entries of one type may differ by name
        duplicated = sorted({k for k in kinds if kinds.count(k) > 1})
        if duplicated:
            raise ValueError(f"task listed twice: {', '.join(duplicated)}")
        return tasks


# --- mission --------------------------------------------------------------------------------


# A phase's name is a trace state and a bus phase: short, and none of the machine's own states.
PhaseName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_-]{0,31}$")]
RESERVED_PHASES = ("waiting", "paused", "stopped")
Until = Annotated[
    ConditionSpec,
    PlainValidator(parse_condition),
    PlainSerializer(lambda c: c.to_data()),
]


class PhaseRoute(Strict):
    """A route of the phase's own (replacing the mission's), at its own speed if given."""

    waypoints: list[Point] = Field(min_length=1)
    speed_m_s: PositiveFloat | None = None


class Phase(Strict):
    """One phase of a mission: its task hierarchy, the target's motion and what ends it.

    ``target``: ``still`` (not moved), ``route`` (along the mission's waypoints), a route of
    its own, or ``free`` (not commanded: moved by hand in a lab, still offline). ``then``: the
    phase entered when ``until`` holds (default the next one; the last phase stays), or ``stop``.
    """

    name: PhaseName
    tasks: list[TaskConfig] | None = Field(default=None, min_length=1)  # None: controller.tasks
    target: Literal["still", "route", "free"] | PhaseRoute = "still"
    until: Until = Field(default_factory=lambda: parse_condition("never"))
    then: str | None = None

    @property
    def moves(self) -> bool:
        """Whether the target is driven along a route in this phase."""
        return self.target == "route" or isinstance(self.target, PhaseRoute)


class Mission(Strict):
    """The mission: where the target starts and goes, and its phases.

    Without ``phases`` it is the paper's escort, compiled by ``phase_list`` to the phases
    entrapping (until the start rule), escorting (the route, until arrived and entrapped) and
    done; a lab file may also write ``mission: {file: PATH}`` (read by the loader).
    """

    target_start: Point = Point(x=0.80, y=1.10)
    waypoints: list[Point] = [Point(x=0.76, y=0.70)]
    target_speed_m_s: PositiveFloat = 0.02
    start_moving: Literal["entrapped", "immediately", "after"] = "entrapped"
    start_after_s: NonNegativeFloat = 0.0
    entrapment_tolerance_m: PositiveFloat = 0.01
    arrival_tolerance_m: PositiveFloat = 0.01
    duration_s: PositiveFloat = 60.0
    phases: list[Phase] | None = Field(default=None, min_length=1)
    on_move: str | None = None  # where a move_target in the last phase goes (None: re-route only)

    def phase_list(self) -> list[Phase]:
        """The phases to run: ``phases``, or the escort the legacy fields describe."""
        if self.phases is not None:
            return list(self.phases)
        start = {"entrapped": "entrapped", "immediately": "always"}.get(
            self.start_moving, {"timeout_s": self.start_after_s}
        )
        if start == {"timeout_s": 0.0}:
            start = "always"
        return [
            Phase(name="entrapping", target="still", until=start),
            Phase(name="escorting", target="route", until={"all": ["arrived", "entrapped"]}),
            Phase(name="done", target="still", until="never"),
        ]

    def move_phase(self) -> str | None:
        """The phase a move request in the last phase enters (the escort: entrapping anew)."""
        return "entrapping" if self.phases is None else self.on_move

    @model_validator(mode="after")
    def _phases_consistent(self) -> Mission:
        legacy = [
            name
            for name, default in (("start_moving", "entrapped"), ("start_after_s", 0.0))
            if getattr(self, name) != default
        ]
        if self.phases is not None and legacy:
            raise ValueError(
                f"{legacy[0]}: only for a mission without phases (with phases, the first "
                "phase's until says when the target sets off; phases: null keeps the escort)"
            )
        names = [p.name for p in self.phase_list()]
        for i, name in enumerate(names):
            if name in RESERVED_PHASES:
                raise ValueError(f"phases[{i}].name: {name!r} is one of the machine's own states")
            if names.index(name) != i:
                raise ValueError(f"phases[{i}].name: phase {name!r} listed twice")
        for i, phase in enumerate(self.phase_list()):
            if phase.then not in (None, "stop", *names):
                raise ValueError(f"phases[{i}].then: no phase {phase.then!r} (phases: {names})")
        if self.on_move is not None and self.on_move not in names:
            raise ValueError(f"on_move: no phase {self.on_move!r} (phases: {names})")
        return self


# --- zenoh ----------------------------------------------------------------------------------


class ZenohAuth(Strict):
    """User/password authentication; user and password may instead come from the environment
    (NSBLAB_ZENOH_USER, NSBLAB_ZENOH_PASSWORD) so secrets need not live in the lab file."""

    user: str | None = Field(default=None, min_length=1)
    password: str | None = Field(default=None, min_length=1)
    dictionary_file: str | None = None  # router side: file of user:password lines


class ZenohTls(Strict):
    root_ca_certificate: str
    listen_certificate: str | None = None
    listen_private_key: str | None = None
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    enable_mtls: bool = False


class AclRule(Strict):
    """Access-control rule: which users may do what on which key expressions."""

    id: str = Field(min_length=1)
    permission: Literal["allow", "deny"]
    messages: list[
        Literal[
            "put",
            "delete",
            "declare_subscriber",
            "query",
            "reply",
            "declare_queryable",
            "liveliness_token",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ]
    ]
    key_exprs: list[str] = Field(min_length=1)
    users: list[str] = Field(min_length=1)
    flows: list[Literal["ingress", "egress"]] = ["ingress", "egress"]


class ZenohAcl(Strict):
    enabled: bool = True
    default_permission: Literal["allow", "deny"] = "deny"
    rules: list[AclRule] = []


class Zenoh(Strict):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast_scouting: bool = False
    gossip_scouting: bool = True  # peers learn each other's listen endpoints through a neighbour
    auth: ZenohAuth | None = None
    tls: ZenohTls | None = None
    acl: ZenohAcl | None = None


# --- the lab --------------------------------------------------------------------------------


class Lab(Strict):
    """A whole lab file."""

    lab: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    period_s: PositiveFloat = 0.07
    robot_defaults: dict = Field(default_factory=dict, exclude=True)
    robots: list[Robot] = Field(min_length=1)
    arena: Arena = Arena()
    target: TargetDisc = TargetDisc()
    cameras: list[Camera] = []
    vision: Vision = Vision()
    controller: Controller = Controller()
    mission: Mission = Mission()
    zenoh: Zenoh = Zenoh()

    @model_validator(mode="before")
    @classmethod
    def _apply_robot_defaults(cls, data: object) -> object:
        if isinstance(data, dict) and isinstance(data.get("robot_defaults"), dict):
            defaults = data["robot_defaults"]
            robots = data.get("robots")
            if isinstance(robots, list):
                data = {
                    **data,
                    "robots": [{**defaults, **r} if isinstance(r, dict) else r for r in robots],
                }
        return data

    @model_validator(mode="after")
    def _ids_unique(self) -> Lab:
        for field, values in (
            ("robots[].id", [r.id for r in self.robots]),
            ("robots[].marker_id", [r.marker_id for r in self.robots]),
            ("cameras[].id", [c.id for c in self.cameras]),
        ):
            seen = sorted({v for v in values if values.count(v) > 1})
            if seen:
                raise ValueError(f"{field} must be unique, repeated: {seen}")
        return self

    @model_validator(mode="after")
    def _delay_covers_cameras(self) -> Lab:
        delay = self.controller.actuation_delay_s
        for camera in self.cameras:
            if 0 < delay < camera.latency_s + self.period_s:
                raise ValueError(
                    f"controller.actuation_delay_s {delay:.2f} s is shorter than camera "
                    f"{camera.id}'s latency {camera.latency_s:.2f} s + one period "
                    f"{self.period_s:.2f} s: every command would be late"
                )
        return self

    def robot(self, robot_id: int) -> Robot:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(f"no robot with id {robot_id} in lab {self.lab!r}")

    @model_validator(mode="after")
    def _phase_errors_name_their_tasks(self) -> Lab:
        for i, phase in enumerate(self.mission.phase_list()):
            labels = task_labels(phase.tasks or self.controller.tasks)
            for label in phase.until.task_labels():
                if label not in labels:
                    raise ValueError(
                        f"mission.phases[{i}].until.errors_below.{label}: no task {label!r} in "
                        f"this phase (tasks: {', '.join(labels)})"
                    )
        return self

    @property
    def polygon_edge_m(self) -> float:
        """Desired edge of the regular polygon inscribed in the escort circle: 2 r sin(π/l)."""
        return 2 * self.controller.radius_m * math.sin(math.pi / len(self.robots))


def task_labels(tasks: list) -> list[str]:
    """The labels a hierarchy's tasks carry in telemetry and traces (a name, else the type)."""
    return [t.label for t in tasks]
