"""The lab's virtual cameras together: captures at each camera's period, dropped or late frames."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.jpeg_tiles import encode
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.scene import Staging, darken
from nsblab.sim_backend.world import World


@dataclass(frozen=True)
class RenderedFrame:
    """One captured frame: ``image`` (or, from a rig that sends JPEG, ``jpeg``) is None if the
    frame was dropped; ``stamp`` is capture time."""

    camera_id: str
    stamp: float
    image: np.ndarray | None
    seq: int = 0
    late: bool = False
    jpeg: bytes | None = None

    @property
    def dropped(self) -> bool:
        return self.image is None and self.jpeg is None


class VirtualCameraRig:
    """All virtual cameras of a lab (those with a mount), capturing at their periods.

    ``frames(world)`` is called as the world advances. A camera captures when its next capture
    time has come — once per call, showing the world as it is, stamped with ``world.t`` (periods
    skipped by a caller that steps too coarsely are lost, as on a busy camera). With probability
    ``drop_frame`` a capture is lost (a RenderedFrame with image None, so the loss is visible)
    and with probability ``late_frame`` it is held back and delivered on a later call, between ½
    and 1½ periods after its capture, still with its true capture stamp. Camera k's capture grid
    starts ``capture_offset_s`` after the first call (or after ``start(t0)``), so unsynchronised
    cameras can be modelled.
    ``compress`` False leaves the camera's JPEG to the caller (see ``render``); with
    ``jpeg_quality`` set the frames carry the JPEG the camera sends instead of an image
    (``VirtualCamera.render_jpeg``: spliced, at that quality).
    """

    def __init__(
        self,
        lab: Lab,
        seed: int | None = None,
        compress: bool = True,
        jpeg_quality: int | None = None,
    ) -> None:
        mounted = [c for c in lab.cameras if c.mount is not None]
        if not mounted:
            raise UserError("cameras: no camera has a mount, so there is nothing to simulate")
        streams = np.random.SeedSequence(seed).spawn(len(mounted) + 1)
        self.cameras = [
            VirtualCamera(c, lab, seed=int(s.generate_state(1)[0]))
            for c, s in zip(mounted, streams, strict=False)
        ]
        self.compress = compress
        self.jpeg_quality = jpeg_quality
        for cam in self.cameras:
            if jpeg_quality is not None and cam.sensor is not None:
                cam.sensor.prepare_jpeg(jpeg_quality)
        self._rng = np.random.default_rng(streams[-1])
        self._next: list[float | None] = [None] * len(mounted)
        self._seq = [0] * len(mounted)
        self._late: list[tuple[float, RenderedFrame]] = []  # (delivery time, frame)
        self.staging = Staging()  # what a test staged in the lab (EmulatorNode's sim/scene)

    def camera(self, camera_id: str) -> VirtualCamera:
        for cam in self.cameras:
            if cam.camera.id == camera_id:
                return cam
        raise KeyError(f"no virtual camera {camera_id!r}")

    def start(self, t0: float) -> None:
        """Start every camera's capture grid at ``t0 + capture_offset_s``, before the first call
        (a caller that calls only at a camera's own instants must not start its grid late)."""
        self._next = [t0 + cam.camera.capture_offset_s for cam in self.cameras]

    def frames(self, world: World) -> list[RenderedFrame]:
        """Frames captured or delivered by now, in capture order."""
        now = world.t
        out = [frame for due, frame in self._late if due <= now + 1e-9]
        self._late = [(due, frame) for due, frame in self._late if due > now + 1e-9]
        for k, cam in enumerate(self.cameras):
            if not self._due(k, now):
                continue
            config = cam.camera
            self._seq[k] += 1
            if self._rng.random() < config.drop_frame:
                out.append(RenderedFrame(config.id, now, None, self._seq[k]))
                continue
            late = self._rng.random() < config.late_frame
            view = self._staged_view(cam, world, now)
            if view is None:
                continue
            if isinstance(view, bytes):
                frame = RenderedFrame(config.id, now, None, self._seq[k], late, jpeg=view)
            else:
                frame = RenderedFrame(config.id, now, view, self._seq[k], late)
            if late:
                self._late.append((now + self._rng.uniform(0.5, 1.5) * config.period_s, frame))
            else:
                out.append(frame)
        return sorted(out, key=lambda f: (f.stamp, f.camera_id))

    def _staged_view(
        self, cam: VirtualCamera, world: World, now: float
    ) -> np.ndarray | bytes | None:
        """The camera's frame (image, or JPEG with ``jpeg_quality``) with the staging applied;
        None when the camera is staged silent."""
        staging, camera_id = self.staging, cam.camera.id
        if camera_id in staging.silent:
            return None
        if camera_id in staging.dark:
            compress = self.compress and self.jpeg_quality is None
            image = darken(cam.render(world, now, compress=compress, staging=staging), self._rng)
            return image if self.jpeg_quality is None else encode(image, self.jpeg_quality)
        if self.jpeg_quality is not None:
            return cam.render_jpeg(world, self.jpeg_quality, now, staging=staging)
        return cam.render(world, now, compress=self.compress, staging=staging)

    def _due(self, k: int, now: float) -> bool:
        """Whether camera k captures at ``now``; advances its capture clock if so."""
        period = self.cameras[k].camera.period_s
        if self._next[k] is None:
            self._next[k] = now + self.cameras[k].camera.capture_offset_s
        if now + 1e-9 < self._next[k]:
            return False
        skipped = math.floor((now - self._next[k]) / period + 1e-9)
        self._next[k] += (skipped + 1) * period
        return True
