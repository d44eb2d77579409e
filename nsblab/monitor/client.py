"""The monitor's bus side: one session that feeds a :class:`LabModel` and sends operator acts.

``MonitorClient(lab, connect=[…])`` opens a Zenoh session to the lab: the one ``nsblab run`` or
``nsblab demo`` runs on this machine, else the lab file's ``zenoh`` section (peer mode, or client
through the router); given ``connect`` endpoints are added to the file's instead (see
:mod:`nsblab.bus.address`). It subscribes to everything the model reads, watches liveliness and
asks the controller for the mission state every ``MISSION_POLL_S`` (telemetry carries the
phase too, but not while the controller is idle), and every node for its stats every
``CPU_POLL_S`` (the CPU each process used; a slow poll, so the monitor stays cheap).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Sequence

from nsblab.bus.address import reach_overrides
from nsblab.bus.connection import BusError
from nsblab.bus.estop import send_estop
from nsblab.bus.messages import (
    EStop,
    MissionCommand,
    MissionState,
    PoseSet,
    RobotState,
    Telemetry,
    VisionStatus,
    WheelCommand,
)
from nsblab.bus.session import Bus, DropStats
from nsblab.config.schema import Lab
from nsblab.monitor.model import LabModel

MISSION_POLL_S = 2.0
CPU_POLL_S = 5.0  # the nodes' CPU: a round of stats queries, a few ms of this process's CPU
STATS_TIMEOUT_S = 1.0
MISSION_TIMEOUT_S = 2.0


def drop_counts(stats: DropStats) -> dict[str, int]:
    """Invalid and handler-failed messages per kind (the latter as ``kind (handler)``)."""
    for _ in range(3):  # a Zenoh thread may add a key while we copy
        try:
            counts = {k: n for k, n in dict(stats.dropped).items() if n}
            counts |= {f"{k} (handler)": n for k, n in dict(stats.handler_errors).items() if n}
            return counts
        except RuntimeError:
            continue
    return {}


class MonitorClient:
    """The monitor's session on the lab's bus and its model; ``close()`` ends both."""

    def __init__(
        self,
        lab: Lab,
        connect: Sequence[str] = (),
        stale_frames: int | None = None,
        node: str | None = None,
        poll_mission: bool = True,
    ) -> None:
        self.lab = lab
        self.bus = Bus(lab, node or f"monitor-{os.getpid()}", **reach_overrides(lab, connect))
        self.model = LabModel(lab, stale_frames, drop_counts=lambda: drop_counts(self.bus.stats))
        keys, model = self.bus.keys, self.model
        self.bus.subscribe(keys.poses, PoseSet, model.on_poses)
        self.bus.subscribe(keys.cmd_all, WheelCommand, model.on_command)
        self.bus.subscribe(keys.state_all, RobotState, model.on_state)
        self.bus.subscribe(keys.telemetry, Telemetry, model.on_telemetry)
        self.bus.subscribe(keys.vision_status, VisionStatus, model.on_vision)
        self.bus.subscribe(keys.estop, EStop, model.on_estop)
        self.bus.watch_alive(model.on_alive)
        self._estop = self.bus.publisher(keys.estop, EStop)
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        if poll_mission:
            self._poller = threading.Thread(target=self._poll, name="mission-poll", daemon=True)
            self._poller.start()

    def other_nodes(self) -> list[str]:
        """The lab's nodes whose liveliness this client sees, itself left out."""
        return [n for n in self.model.snapshot().header.nodes if n != self.bus.node]

    def _poll(self) -> None:
        next_cpu = time.monotonic()
        while not self._stop.is_set():
            # No controller (yet): telemetry or the next poll will tell.
            with contextlib.suppress(BusError):
                self.mission("state")
            if time.monotonic() >= next_cpu:
                self.poll_cpu()
                next_cpu = time.monotonic() + CPU_POLL_S
            self._stop.wait(min(MISSION_POLL_S, max(next_cpu - time.monotonic(), 0.0)))

    def poll_cpu(self) -> None:
        """Ask every node for its stats (its CPU) and hand them to the model."""
        self.model.on_stats(self.bus.all_stats(STATS_TIMEOUT_S))

    def mission(self, action: str) -> MissionState:
        """Send ``action`` (start, pause, resume, state) to the controller; its reply.

        BusError when no controller answers or the reply is an error.
        """
        reply = self.bus.request(
            self.bus.keys.mission,
            MissionCommand(action=action, by="monitor", stamp=time.time()),
            MissionState,
            timeout_s=MISSION_TIMEOUT_S,
        )
        self.model.on_mission(reply, action)
        return reply

    def estop(self, engaged: bool, reason: str = "") -> bool:
        """Publish an e-stop (engaged) or its reset, several times; False if nobody listened."""
        # Shown at once (a local echo is harmless).
        return send_estop(self._estop, engaged, "monitor", reason, on_sent=self.model.on_estop)

    def close(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(MISSION_TIMEOUT_S + 1)
        self.bus.close()

    def __enter__(self) -> MonitorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
