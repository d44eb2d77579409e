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
import queue
import threading
import time

import numpy as np

from nsblab.bus.cpu import pid_cpu_s
from nsblab.bus.messages import (
    CameraFrame,
    SimFault,
    SimScene,
    SimTruth,
    Telemetry,
)
from nsblab.bus.session import Bus
from nsblab.config.schema import Camera, Lab
from nsblab.lifecycle import thread_fifo
from nsblab.logs import event
from nsblab.sim_backend.camera_process import CameraProcess, CameraRenderer, Snapshot
from nsblab.sim_backend.emulator import Emulator
from nsblab.sim_backend.scene import Staging
from nsblab.sim_backend.staging import staging_of
from nsblab.sim_backend.world import World

log = logging.getLogger("nsblab.emulator")

TRUTH_PERIOD_S = 0.02
JPEG_QUALITY = 95  # for a camera without a sensor model (or one that does not compress)
FRAME_ENCODINGS = ("raw", "jpeg")
CAPTURE_QUEUE = 3  # world snapshots waiting to be rendered; beyond that an instant is lost
CAPTURE_FIFO = 5  # the capture thread only copies arrays: real-time where permitted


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
        camera_processes: bool = True,
    ) -> None:
        if frame_encoding not in FRAME_ENCODINGS:
            raise ValueError(f"frame encoding must be one of {FRAME_ENCODINGS}: {frame_encoding!r}")
        self.frame_encoding = frame_encoding
        self.lab = lab
        self.bus = bus
        self.emulator = Emulator(lab, transport=transport, base_port=base_port, seed=seed)
        mounted = [c for c in lab.cameras if c.mount is not None] if cameras else []
        # One renderer per camera, each in a process of its own (``camera_process``; in this
        # process with ``camera_processes`` False), so the cameras render side by side and each
        # frame leaves as soon as it is rendered. Sent as JPEG, a sensor model's compression is
        # the bus encoding (encoded once).
        renderer = CameraProcess if camera_processes else CameraRenderer
        self.cameras = [
            renderer(
                lab.model_copy(update={"cameras": [c]}),
                None if seed is None else seed + k,
                frame_encoding,
                _jpeg_quality(c),
            )
            for k, c in enumerate(mounted)
        ]
        self._grids = [(c.period_s, c.capture_offset_s) for c in mounted]
        bus.report_children(self.cameras_cpu)
        self._staging = Staging()  # what a test staged in the lab (sim/scene)
        self._truth = bus.publisher(bus.keys.truth, SimTruth)
        self._frames = {c.id: bus.publisher(bus.keys.camera(c.id), CameraFrame) for c in mounted}
        self._unix_offset = 0.0
        self.frames_sent = 0
        self.frames_skipped = 0  # capture instants lost: the render queue was full
        last = lab.mission.waypoints[-1] if lab.mission.waypoints else None
        self._goal = (last.x, last.y) if last is not None else None  # the route the world has

    def start(self) -> None:
        for camera in self.cameras:  # started in parallel by the constructor; built by now?
            camera.ready()
        self.emulator.start()
        self._unix_offset = time.time() - self.emulator.now()
        self.bus.subscribe(self.bus.keys.telemetry, Telemetry, self._on_telemetry)
        self.bus.serve(self.bus.keys.sim_fault, SimFault, self._on_fault)
        self.bus.serve(self.bus.keys.sim_scene, SimScene, self._on_scene)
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
            if self.cameras:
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
        """Each camera renders, in a thread of its own, the world snapshots the capture thread
        takes on its grid, in order.

        Rendering and encoding take a good part of a period, and longer on a busy machine;
        because the instant is taken by the capture thread, not here, a slow render delays a
        frame (as a real camera's read-out does) but never moves its capture instant, and one
        camera's slow frame never holds up the other camera.
        """
        queues: list[queue.Queue[Snapshot]] = [queue.Queue(CAPTURE_QUEUE) for _ in self.cameras]
        threads = [
            threading.Thread(
                target=self._render_loop,
                args=(stop, camera, snapshots),
                name=f"camera-{camera.camera_id}",
                daemon=True,
            )
            for camera, snapshots in zip(self.cameras, queues, strict=True)
        ]
        threads.append(
            threading.Thread(
                target=self._capture_loop, args=(stop, queues), name="capture", daemon=True
            )
        )
        for thread in threads:
            thread.start()
        stop.wait()
        for thread in threads:
            thread.join(2.0)  # a render in progress ends within a frame's time

    def _render_loop(
        self,
        stop: threading.Event,
        camera: CameraRenderer | CameraProcess,
        snapshots: queue.Queue[Snapshot],
    ) -> None:
        while not stop.is_set():
            try:
                snapshot = snapshots.get(timeout=0.1)
            except queue.Empty:
                continue
            self._shoot(camera, snapshot)

    def _capture_loop(self, stop: threading.Event, queues: list[queue.Queue[Snapshot]]) -> None:
        """A snapshot of the world at each capture instant ``start + offset + k·T`` of each
        camera's own grid, queued for that camera.

        A camera whose queue is full loses that instant (counted); it never captures at
        another camera's instant instead (off its grid).
        """
        thread_fifo(CAPTURE_FIFO)
        start = self.emulator.now()
        for camera in self.cameras:
            camera.start(start)
        instant = start
        streak = 0
        while not stop.is_set():
            while not stop.is_set() and (wait := instant - self.emulator.now()) > 0:
                stop.wait(wait)
            snapshot = self.emulator.with_world(Snapshot.of)
            for k in on_grid(start, instant, self._grids):
                try:
                    queues[k].put_nowait(snapshot)
                    streak = 0
                except queue.Full:
                    self._lost_instant(streak)
                    streak += 1
            following = next_capture(start, instant, self._grids)
            now = self.emulator.now()
            while following <= now:  # this thread itself was held up: instants passed
                self._lost_instant(streak)
                streak += 1
                following = next_capture(start, following, self._grids)
            instant = following

    def _lost_instant(self, streak: int) -> None:
        self.frames_skipped += 1
        if streak == 0:
            event(log, "camera capture instant lost: rendering is behind", logging.WARNING)

    def _world_view(self) -> World:
        """A consistent copy of the world at "now", so publishing never holds the serial lock."""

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

    def _shoot(self, camera: CameraRenderer | CameraProcess, snapshot: Snapshot) -> None:
        """One camera's due frames of the snapshot, rendered, encoded and published."""
        try:
            frames = camera.shoot(snapshot, self._staging)
        except Exception:  # a rendering bug must not end the camera loop
            log.exception("camera rendering failed")
            return
        for camera_id, stamp, seq, data in frames:
            if data is None:
                continue  # a dropped frame is simply not sent, as a camera would not send it
            self._frames[camera_id].put(
                CameraFrame(
                    camera=camera_id,
                    seq=seq,
                    stamp=self._unix_offset + stamp,
                    encoding=self.frame_encoding,
                    data=data,
                )
            )
            self.frames_sent += 1

    def _on_fault(self, fault: SimFault) -> SimFault:
        """Inject a fault into one emulated robot now (KeyError names an unknown robot)."""
        self.emulator.inject(
            fault.robot,
            disconnect_for_s=fault.disconnect_for_s,
            reboot=fault.reboot,
            reconnect=fault.reconnect,
        )
        event(
            log,
            "fault injected",
            logging.WARNING,
            robot=fault.robot,
            disconnect_for_s=fault.disconnect_for_s,
            reboot=fault.reboot,
            reconnect=fault.reconnect,
            by=fault.by,
        )
        return fault

    def _on_scene(self, scene: SimScene) -> SimScene:
        """Stage hardware steps for the virtual cameras (the whole staging, replaced)."""
        self._staging = staging_of(scene, self.lab)
        event(
            log,
            "scene staged",
            logging.WARNING,
            references=len(scene.references),
            covered=scene.covered,
            robots_visible=scene.robots_visible,
            dark=scene.dark,
            silent=scene.silent,
            by=scene.by,
        )
        return scene

    def _on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        """Move the target as the mission asks: off towards its goal once the escort begins."""
        goal = (telemetry.goal.x, telemetry.goal.y) if telemetry.goal is not None else None
        escorting = (  # an older controller's telemetry says only its phase
            telemetry.target_moving
            if telemetry.target_moving is not None
            else telemetry.mission == "escorting"
        )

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

    def cameras_cpu(self) -> dict[str, float | None]:
        """CPU seconds of each camera process (``camera-{id}``), for this node's stats."""
        return {
            f"camera-{camera.camera_id}": pid_cpu_s(camera.pid)
            for camera in self.cameras
            if isinstance(camera, CameraProcess) and camera.pid is not None
        }

    def stats(self) -> dict[str, int]:
        return {
            "robots": len(self.emulator.urls),
            "frames": self.frames_sent,
            "frames_skipped": self.frames_skipped,
        }

    def stop(self) -> None:
        for camera in self.cameras:
            camera.close()
        self.emulator.stop()


def _jpeg_quality(camera: Camera) -> int:
    """The quality a camera's frames are sent at: its sensor model's, if that compresses."""
    if camera.sensor is not None and camera.sensor.jpeg_quality > 0:
        return camera.sensor.jpeg_quality
    return JPEG_QUALITY


def next_capture(start: float, after: float, grids: list[tuple[float, float]]) -> float:
    """The first capture instant later than ``after`` on any grid ``start + offset + k·period``."""
    instants = []
    for period, offset in grids:
        k = math.floor((after - start - offset) / period + 1e-9) + 1
        instants.append(start + offset + max(k, 0) * period)
    return min(instants)


def on_grid(start: float, instant: float, grids: list[tuple[float, float]]) -> list[int]:
    """The grids ``start + offset + k·period`` (k ≥ 0) that hold ``instant`` (to 1 µs)."""
    due = []
    for index, (period, offset) in enumerate(grids):
        k = round((instant - start - offset) / period)
        if k >= 0 and abs(start + offset + k * period - instant) < 1e-6:
            due.append(index)
    return due
