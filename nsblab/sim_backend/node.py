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
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from nsblab.bus.messages import CameraFrame, SimFault, SimTruth, Telemetry, raw_frame_data
from nsblab.bus.session import Bus
from nsblab.config.schema import Camera, Lab
from nsblab.logs import event
from nsblab.sim_backend.emulator import Emulator
from nsblab.sim_backend.rig import VirtualCameraRig
from nsblab.sim_backend.world import World

log = logging.getLogger("nsblab.emulator")

TRUTH_PERIOD_S = 0.02
JPEG_QUALITY = 95  # for a camera without a sensor model (or one that does not compress)
FRAME_ENCODINGS = ("raw", "jpeg")


class EmulatorNode:
    def __init__(
        self,
        lab: Lab,
        bus: Bus,
        transport: str = "pty",
        base_port: int | None = None,
        seed: int | None = None,
        cameras: bool = True,
        frame_encoding: str = "jpeg",
    ) -> None:
        if frame_encoding not in FRAME_ENCODINGS:
            raise ValueError(f"frame encoding must be one of {FRAME_ENCODINGS}: {frame_encoding!r}")
        self.frame_encoding = frame_encoding
        self.lab = lab
        self.bus = bus
        self.emulator = Emulator(lab, transport=transport, base_port=base_port, seed=seed)
        mounted = [c for c in lab.cameras if c.mount is not None] if cameras else []
        # One rig per camera, so the cameras render in parallel threads (OpenCV releases the
        # GIL) and each frame leaves as soon as it is rendered, not after the other camera's.
        # Sent as JPEG, a sensor model's compression is the bus encoding (encoded once).
        self.rigs = [
            VirtualCameraRig(
                lab.model_copy(update={"cameras": [c]}),
                seed=None if seed is None else seed + k,
                compress=frame_encoding == "raw",
            )
            for k, c in enumerate(mounted)
        ]
        self._jpeg_quality = {c.id: _jpeg_quality(c) for c in mounted}
        self._pool = ThreadPoolExecutor(len(self.rigs), "camera") if self.rigs else None
        self._truth = bus.publisher(bus.keys.truth, SimTruth)
        self._frames = {
            c.camera.id: bus.publisher(bus.keys.camera(c.camera.id), CameraFrame)
            for rig in self.rigs
            for c in rig.cameras
        }
        self._unix_offset = 0.0
        self.frames_sent = 0
        last = lab.mission.waypoints[-1] if lab.mission.waypoints else None
        self._goal = (last.x, last.y) if last is not None else None  # the route the world has

    def start(self) -> None:
        self.emulator.start()
        self._unix_offset = time.time() - self.emulator.now()
        self.bus.subscribe(self.bus.keys.telemetry, Telemetry, self._on_telemetry)
        self.bus.serve(self.bus.keys.sim_fault, SimFault, self._on_fault)
        for robot_id, url in self.emulator.urls.items():
            event(log, "robot endpoint", robot=robot_id, url=url)

    def run(self, stop: threading.Event) -> None:
        """The truth every 20 ms in its own thread; here, each camera's frame when it is due.

        Rendering two 1280×960 frames takes longer than the truth period, so the two never
        share a loop (the truth would fall to the render rate).
        """
        truth = threading.Thread(target=self._truth_loop, args=(stop,), name="truth", daemon=True)
        truth.start()
        try:
            if self.rigs:
                self._camera_loop(stop)
            else:
                stop.wait()
        finally:
            truth.join(1.0)
            self._publish_truth(self._world_view())  # the state the drivers left, for observers

    def _truth_loop(self, stop: threading.Event) -> None:
        next_tick = time.monotonic()
        while not stop.is_set():
            self._publish_truth(self._world_view())
            next_tick = max(next_tick + TRUTH_PERIOD_S, time.monotonic())
            stop.wait(max(0.0, next_tick - time.monotonic()))

    def _camera_loop(self, stop: threading.Event) -> None:
        """Render when the next frame is due (never on a coarser fixed tick)."""
        assert self._pool is not None
        grids = [
            (c.camera.period_s, c.camera.capture_offset_s) for rig in self.rigs for c in rig.cameras
        ]
        start: float | None = None
        while not stop.is_set():
            view = self._world_view()
            start = view.t if start is None else start  # the rigs' capture grid starts here
            shots = [self._pool.submit(self._shoot, rig, view) for rig in self.rigs]
            for shot in shots:
                shot.result()
            now = self.emulator.now()
            due = next_capture(start, now, grids)
            stop.wait(max(0.0, due - now + 1e-4))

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

    def _shoot(self, rig: VirtualCameraRig, view: World) -> None:
        """One camera's due frames of ``view``: rendered, encoded and published (pool thread)."""
        try:
            for frame in rig.frames(view):
                self._publish_frame(frame)
        except Exception:  # a rendering bug must not end the camera loop
            log.exception("camera rendering failed")

    def _publish_frame(self, frame) -> None:
        if frame.image is None:
            return  # a dropped frame is simply not sent, as a camera would not send it
        if self.frame_encoding == "raw":
            data = raw_frame_data(frame.image)
        else:
            params = [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality[frame.camera_id]]
            ok, encoded = cv2.imencode(".jpg", frame.image, params)
            if not ok:
                log.error("camera %s: JPEG encoding failed", frame.camera_id)
                return
            data = encoded.tobytes()
        self._frames[frame.camera_id].put(
            CameraFrame(
                camera=frame.camera_id,
                seq=frame.seq,
                stamp=self._unix_offset + frame.stamp,
                encoding=self.frame_encoding,
                data=data,
            )
        )
        self.frames_sent += 1

    def _on_fault(self, fault: SimFault) -> SimFault:
        """Inject a fault into one emulated robot now (KeyError names an unknown robot)."""
        self.emulator.inject(
            fault.robot, disconnect_for_s=fault.disconnect_for_s, reboot=fault.reboot
        )
        event(
            log,
            "fault injected",
            logging.WARNING,
            robot=fault.robot,
            disconnect_for_s=fault.disconnect_for_s,
            reboot=fault.reboot,
            by=fault.by,
        )
        return fault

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

    def stats(self) -> dict[str, int]:
        return {"robots": len(self.emulator.urls), "frames": self.frames_sent}

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self.emulator.stop()


def _jpeg_quality(camera: Camera) -> int:
    """The quality a camera's frames are sent at: its sensor model's, if that compresses."""
    if camera.sensor is not None and camera.sensor.jpeg_quality > 0:
        return camera.sensor.jpeg_quality
    return JPEG_QUALITY


def next_capture(start: float, now: float, grids: list[tuple[float, float]]) -> float:
    """The next capture instant after ``now`` of any camera on its grid, start + offset + k·period
    (``grids``: (period, offset) per camera)."""
    return min(
        start + offset + (math.floor((now - start - offset) / period) + 1) * period
        for period, offset in grids
    )
