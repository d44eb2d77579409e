"""The emulator node: the emulated team on its serial endpoints, and its virtual cameras on Zenoh.

For labs without robots: the drivers open the emulator's pseudo-terminals exactly as they would
open ``/dev/rfcommN``, the cameras' frames go out on ``sim/camera/{cam}`` at the camera period,
and the true state of the world goes out on ``sim/truth`` so a run can be judged on what really
happened rather than on what the controller believed. The target disc is moved the way a person
in the lab would move it: when the mission says the escort has begun, towards the mission's goal.
"""

from __future__ import annotations

import copy
import logging
import threading
import time

import cv2
import numpy as np

from nsblab.bus.messages import CameraFrame, SimTruth, Telemetry
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.logs import event
from nsblab.sim_backend.cameras import VirtualCameraRig
from nsblab.sim_backend.emulator import Emulator
from nsblab.sim_backend.world import World

log = logging.getLogger("nsblab.emulator")

TRUTH_PERIOD_S = 0.02
JPEG_QUALITY = 95


class EmulatorNode:
    def __init__(
        self,
        lab: Lab,
        bus: Bus,
        transport: str = "pty",
        base_port: int | None = None,
        seed: int | None = None,
        cameras: bool = True,
    ) -> None:
        self.lab = lab
        self.bus = bus
        self.emulator = Emulator(lab, transport=transport, base_port=base_port, seed=seed)
        self.rig = VirtualCameraRig(lab, seed=seed) if cameras and lab.cameras else None
        self._truth = bus.publisher(bus.keys.truth, SimTruth)
        self._frames = {
            c.camera.id: bus.publisher(bus.keys.camera(c.camera.id), CameraFrame)
            for c in (self.rig.cameras if self.rig else [])
        }
        self._unix_offset = 0.0
        last = lab.mission.waypoints[-1] if lab.mission.waypoints else None
        self._goal = (last.x, last.y) if last is not None else None  # the route the world has

    def start(self) -> dict[int, str]:
        self.emulator.start()
        self._unix_offset = time.time() - self.emulator.now()
        self.bus.subscribe(self.bus.keys.telemetry, Telemetry, self._on_telemetry)
        for robot_id, url in self.emulator.urls.items():
            event(log, "robot endpoint", robot=robot_id, url=url)
        return self.emulator.urls

    def run(self, stop: threading.Event) -> None:
        """Publish the truth every 20 ms and each camera's frame when it is due."""
        next_tick = time.monotonic()
        while not stop.is_set():
            view = self._world_view()
            self._publish_truth(view)
            if self.rig is not None:
                for frame in self.rig.frames(view):
                    self._publish_frame(frame)
            next_tick = max(next_tick + TRUTH_PERIOD_S, time.monotonic())
            stop.wait(max(0.0, next_tick - time.monotonic()))

    def _world_view(self) -> World:
        """A consistent copy of the world at "now", so rendering never holds the serial lock."""

        def copy_world(world: World) -> World:
            view = copy.copy(world)
            view.poses = world.poses.copy()
            view.wheel_speeds = world.wheel_speeds.copy()
            view.target = copy.copy(world.target)
            view.target.position = world.target.position.copy()
            return view

        return self.emulator.with_world(copy_world)

    def _publish_truth(self, world: World) -> None:
        self._truth.put(
            SimTruth(
                stamp=self._unix_offset + world.t,
                t=world.t,
                robots=[r.id for r in world.robots],
                poses=world.poses.tolist(),
                wheel_speeds=world.wheel_speeds.tolist(),
                p_speeds=world.control_point_speeds().tolist(),
                target=world.target.position.tolist(),
                target_moving=world.target.moving,
            )
        )

    def _publish_frame(self, frame) -> None:
        if frame.image is None:
            return  # a dropped frame is simply not sent, as a camera would not send it
        ok, data = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            log.error("camera %s: JPEG encoding failed", frame.camera_id)
            return
        self._frames[frame.camera_id].put(
            CameraFrame(
                camera=frame.camera_id,
                seq=frame.seq,
                stamp=self._unix_offset + frame.stamp,
                encoding="jpeg",
                data=data.tobytes(),
            )
        )

    def _on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        """Move the target as the mission asks: off towards its goal once the escort begins."""
        goal = (telemetry.goal.x, telemetry.goal.y) if telemetry.goal is not None else None
        escorting = telemetry.mission == "escorting"

        def steer(world: World) -> None:
            if goal is not None and goal != self._goal:
                world.target.waypoints = [np.array(goal, dtype=float)]
                self._goal = goal
            if escorting and not world.target.moving and world.target.waypoints:
                world.target.moving = True
                event(log, "target sets off", goal=goal)
            elif not escorting and world.target.moving:
                world.target.moving = False

        self.emulator.with_world(steer)

    def stop(self) -> None:
        self.emulator.stop()
