"""The lab bus over Eclipse Zenoh: sessions from the config, key expressions, message schemas.

Typical node::

    with Bus(lab, "driver-1") as bus:          # opens the session, declares alive/driver-1
        bus.subscribe(bus.keys.cmd_all, WheelCommand, on_command)
        state = bus.publisher(bus.keys.state(3), RobotState)
        state.put(RobotState(robot=3, stamp=time.time(), link="up"))
"""

from nsblab.bus.connection import (
    ENV_PASSWORD,
    ENV_USER,
    BusError,
    build_config,
    open_session,
    zenoh_config,
)
from nsblab.bus.keys import Keys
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
from nsblab.bus.session import Bus, DropStats, Publisher, Subscriber

__all__ = [
    "ENV_PASSWORD",
    "ENV_USER",
    "MESSAGE_TYPES",
    "Bus",
    "BusError",
    "CameraFrame",
    "DropStats",
    "EStop",
    "Keys",
    "LastCommand",
    "Message",
    "MessageError",
    "MissionCommand",
    "MissionState",
    "Odometry",
    "Point2",
    "PoseSet",
    "Publisher",
    "RobotPose",
    "RobotState",
    "Subscriber",
    "TargetEstimate",
    "Telemetry",
    "WheelCommand",
    "build_config",
    "decode",
    "json_schema",
    "open_session",
    "zenoh_config",
]
