"""The Zenoh key expressions of a lab (DESIGN.md, "Data over Zenoh").

Every key lives under ``nsblab/{lab}/`` so two labs (or two test runs) on one network never mix:

| key (after ``nsblab/{lab}/``) | from → to                      | message                       |
|-------------------------------|--------------------------------|-------------------------------|
| ``vision/poses``              | vision → controller, monitor   | PoseSet                       |
| ``robot/{id}/cmd``            | controller → driver            | WheelCommand                  |
| ``robot/{id}/state``          | driver → monitor               | RobotState                    |
| ``controller/telemetry``      | controller → monitor, recorder | Telemetry                     |
| ``controller/mission`` (query)| operator ⇄ controller          | MissionCommand → MissionState |
| ``control/estop``             | operator → drivers             | EStop                         |
| ``sim/camera/{cam}``          | virtual cameras → vision       | CameraFrame                   |
| ``sim/truth``                 | emulator → tests, recorder     | SimTruth                      |
| ``sim/fault`` (query)         | tests ⇄ emulator               | SimFault → SimFault           |
| ``sim/scene`` (query)         | tests ⇄ emulator               | SimScene → SimScene           |
| ``node/{node}/stats`` (query) | anyone ⇄ every node            | (empty) → NodeStats           |
| ``alive/{node}`` (liveliness) | every node                     | (token only)                  |

``controller/mission`` is a *queryable* declared by the controller: an operator sends
``session.get(keys.mission, payload=MissionCommand(...).encode())`` and gets one reply whose
payload is the resulting MissionState (``action="state"`` only reads it).
"""

from __future__ import annotations

import re

ROOT = "nsblab"

# A chunk is one path segment of a key: no separators, wildcards or Zenoh's reserved characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_chunk(what: str, value: str) -> str:
    """``value`` if it is usable as one key segment, else ValueError naming ``what``."""
    if not _CHUNK.match(value) or value in {".", ".."}:
        raise ValueError(f"{what} {value!r} cannot be a Zenoh key segment (letters, digits, _-.)")
    return value


class Keys:
    """The key expressions of one lab; ``*_all`` members are wildcards for subscribers."""

    def __init__(self, lab: str) -> None:
        self.lab = check_chunk("lab name", lab)
        self.prefix = f"{ROOT}/{lab}"
        self.everything = f"{self.prefix}/**"
        self.poses = f"{self.prefix}/vision/poses"
        self.vision_status = f"{self.prefix}/vision/status"
        self.telemetry = f"{self.prefix}/controller/telemetry"
        self.mission = f"{self.prefix}/controller/mission"
        self.estop = f"{self.prefix}/control/estop"
        self.cmd_all = f"{self.prefix}/robot/*/cmd"
        self.state_all = f"{self.prefix}/robot/*/state"
        self.camera_all = f"{self.prefix}/sim/camera/*"
        self.truth = f"{self.prefix}/sim/truth"  # the emulator's true world (emulated labs)
        self.sim_fault = f"{self.prefix}/sim/fault"  # fault injection into the emulated robots
        self.sim_scene = f"{self.prefix}/sim/scene"  # hardware steps staged for the virtual cameras
        self.stats_all = f"{self.prefix}/node/*/stats"
        self.alive_all = f"{self.prefix}/alive/*"

    def cmd(self, robot_id: int) -> str:
        """Wheel commands for one robot."""
        return f"{self.prefix}/robot/{_robot(robot_id)}/cmd"

    def state(self, robot_id: int) -> str:
        """One robot's link and sensor state."""
        return f"{self.prefix}/robot/{_robot(robot_id)}/state"

    def camera(self, camera_id: str) -> str:
        """Frames of one virtual camera."""
        return f"{self.prefix}/sim/camera/{check_chunk('camera id', camera_id)}"

    def stats(self, node: str) -> str:
        """The queryable of one node's bus counters (received, dropped, handler errors)."""
        return f"{self.prefix}/node/{check_chunk('node name', node)}/stats"

    def alive(self, node: str) -> str:
        """The liveliness token of one node."""
        return f"{self.prefix}/alive/{check_chunk('node name', node)}"

    def robot_id(self, key: str) -> int:
        """The robot id in a ``robot/{id}/…`` key; ValueError if the key is not one."""
        parts = self._tail(key)
        if len(parts) != 3 or parts[0] != "robot" or not parts[1].isdigit():
            raise ValueError(f"{key!r} is not a robot key of lab {self.lab!r}")
        return int(parts[1])

    def node(self, key: str) -> str:
        """The node name in an ``alive/{node}`` key; ValueError if the key is not one."""
        parts = self._tail(key)
        if len(parts) != 2 or parts[0] != "alive":
            raise ValueError(f"{key!r} is not a liveliness key of lab {self.lab!r}")
        return parts[1]

    def camera_id(self, key: str) -> str:
        """The camera id in a ``sim/camera/{cam}`` key; ValueError if the key is not one."""
        parts = self._tail(key)
        if len(parts) != 3 or parts[:2] != ["sim", "camera"]:
            raise ValueError(f"{key!r} is not a camera key of lab {self.lab!r}")
        return parts[2]

    def _tail(self, key: str) -> list[str]:
        key = str(key)
        if not key.startswith(self.prefix + "/"):
            raise ValueError(f"{key!r} is not under {self.prefix}/")
        return key[len(self.prefix) + 1 :].split("/")


def _robot(robot_id: int) -> int:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) or robot_id < 0:
        raise ValueError(f"robot id must be an integer >= 0, got {robot_id!r}")
    return robot_id
