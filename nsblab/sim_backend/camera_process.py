"""One virtual camera rendering in a process of its own, as a real camera has its own hardware.

The renderer spends much of a frame in Python between its OpenCV calls; two cameras, the
emulated robots' serial threads and the truth all in one process would share one interpreter
lock and, on a 2-core lab PC, take turns instead of running side by side. So each camera of the
emulator node is a child process (started with ``spawn``: it inherits none of the parent's
threads or Zenoh session) that owns the camera's ``VirtualCameraRig``:

    parent → child   ("start", t0) once; then per capture instant a ``Snapshot`` of the world
                     (its time, poses, wheel speeds, target) and the staging when it changed
    child → parent   the frames captured or delivered by then, encoded for the bus:
                     (camera, stamp, seq, bytes | None for a dropped frame)

The child ends when its pipe closes: when the node stops, and when the emulator process dies
however it dies (the kernel closes the parent's end), so it never outlives the emulator.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import signal
import traceback
from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.bus.messages import raw_frame_data
from nsblab.config.schema import Controller, Lab
from nsblab.errors import UserError
from nsblab.sim_backend.rig import RenderedFrame, VirtualCameraRig
from nsblab.sim_backend.scene import Staging
from nsblab.sim_backend.world import World

JOIN_S = 2.0
READY_S = 30.0  # a fresh interpreter, OpenCV and the static scene (≈ 1 s; more on a busy PC)


@dataclass(frozen=True)
class Snapshot:
    """What the renderer needs of the world at one capture instant."""

    t: float
    poses: np.ndarray
    wheel_speeds: np.ndarray
    target_position: np.ndarray
    target_velocity: np.ndarray

    @classmethod
    def of(cls, world: World) -> Snapshot:
        return cls(
            world.t,
            world.poses.copy(),
            world.wheel_speeds.copy(),
            world.target.position.copy(),
            world.target.velocity.copy(),
        )

    def apply_to(self, world: World) -> World:
        world.t = self.t
        world.poses, world.wheel_speeds = self.poses, self.wheel_speeds
        world.target.position, world.target.velocity = self.target_position, self.target_velocity
        return world


EncodedFrame = tuple[str, float, int, bytes | None]  # camera, stamp, seq, data (None: dropped)


class CameraRenderer:
    """A camera's rig and a world to show it, turning snapshots into encoded frames (in the
    emulator's process, or in a ``CameraProcess``). ``encoding``: "raw" (the sensor's JPEG
    round-tripped, sent as raw BGR) or "jpeg" (the sensor's JPEG itself, at ``jpeg_quality``).
    """

    def __init__(self, lab: Lab, seed: int | None, encoding: str, jpeg_quality: int) -> None:
        self.camera_id = lab.cameras[0].id
        quality = jpeg_quality if encoding == "jpeg" else None
        self.rig = VirtualCameraRig(lab, seed, compress=encoding == "raw", jpeg_quality=quality)
        self._world = World(lab)

    def ready(self) -> None:
        """Built already (in this process)."""

    def start(self, t0: float) -> None:
        self.rig.start(t0)

    def shoot(self, snapshot: Snapshot, staging: Staging | None) -> list[EncodedFrame]:
        """The frames the camera captures or delivers at the snapshot, encoded; ``staging``
        replaces the rig's when given."""
        if staging is not None:
            self.rig.staging = staging
        frames = self.rig.frames(snapshot.apply_to(self._world))
        return [encode(frame) for frame in frames]

    def close(self) -> None:
        """Nothing to release in this process."""


class CameraProcess:
    """A ``CameraRenderer`` in a child process of its own (module docstring); the same calls."""

    def __init__(self, lab: Lab, seed: int | None, encoding: str, jpeg_quality: int) -> None:
        self.camera_id = lab.cameras[0].id
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(
            target=serve,
            args=(child, renderable(lab), seed, encoding, jpeg_quality),
            name=f"camera-{self.camera_id}",
            daemon=True,
        )
        self._process.start()
        child.close()  # the child holds its end: EOF reaches it when ours closes
        self._staging: Staging | None = None
        self._ready = False

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def ready(self, timeout_s: float = READY_S) -> None:
        """Wait until the child has built its renderer; UserError if it does not."""
        if self._ready:
            return
        try:
            if self._conn.poll(timeout_s) and self._conn.recv() == "ready":
                self._ready = True
                return
        except (EOFError, OSError):
            pass
        self._process.join(0.1)
        raise UserError(
            f"camera {self.camera_id}: its renderer process did not start within {timeout_s:g} s "
            f"(exit code {self._process.exitcode}; its error is in the emulator's log)"
        )

    def start(self, t0: float) -> None:
        self.ready()
        self._conn.send(("start", t0))

    def shoot(self, snapshot: Snapshot, staging: Staging | None) -> list[EncodedFrame]:
        changed = staging if staging is not self._staging else None
        self._staging = staging
        self._conn.send(("shoot", snapshot, changed))
        reply = self._conn.recv()
        if isinstance(reply, str):  # the child's rendering failed: its traceback
            raise RuntimeError(f"camera {self.camera_id} (pid {self.pid}): {reply}")
        return reply

    def close(self) -> None:
        self._conn.close()
        self._process.join(JOIN_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(JOIN_S)


def renderable(lab: Lab) -> Lab:
    """The lab as a camera process needs it: without the controller's tasks and the mission's
    phases, whose plug-in task types may live in modules only the parent has loaded."""
    mission = lab.mission.model_copy(update={"phases": None})
    return lab.model_copy(update={"controller": Controller(), "mission": mission})


def serve(
    conn: multiprocessing.connection.Connection,
    lab: Lab,
    seed: int | None,
    encoding: str,
    jpeg_quality: int,
) -> None:
    """The child: render what the parent asks until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the node's to handle
    cv2.setNumThreads(1)  # one camera, one core: the other camera has the other
    renderer = CameraRenderer(lab, seed, encoding, jpeg_quality)
    conn.send("ready")
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message[0] == "start":
            renderer.start(message[1])
            continue
        _, snapshot, staging = message
        try:
            reply: list[EncodedFrame] | str = renderer.shoot(snapshot, staging)
        except Exception:  # reported to the parent, which logs it; the camera goes on
            reply = traceback.format_exc()
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


def encode(frame: RenderedFrame) -> EncodedFrame:
    """A rendered frame as the bus carries it: its JPEG, or its image raw (None: dropped)."""
    if frame.jpeg is not None:
        data: bytes | None = frame.jpeg
    else:
        data = None if frame.image is None else raw_frame_data(frame.image)
    return frame.camera_id, frame.stamp, frame.seq, data
