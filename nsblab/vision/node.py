"""The vision node: both cameras → one ``vision/poses`` message per paired frame set.

Real cameras are read by their sources; a ``sim://`` camera's frames arrive over Zenoh on
``sim/camera/{cam}`` from the emulator node and are pushed into its source, so the localizer
runs the same code on both. The Zenoh callback keeps a frame's bytes
(``frames.frame_from_bytes``: a JPEG is not decoded there); the localizer decodes the windows it
reads, in its threads. A virtual camera without a calibration file is calibrated at start by the
``fit_virtual`` the node is given (an emulated lab's: ``system.virtual.calibrate_virtual``, a
fit to the camera's rendered reference-marker image, never the renderer's truth).
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from nsblab.bus.messages import (
    RAW_HEADER,
    CameraFrame,
    CameraStatus,
    PoseSet,
    RobotPose,
    TargetEstimate,
    VisionStatus,
    raw_shape,
)
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.logs import event
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.frames import FrameError, frame_from_bytes
from nsblab.vision.localizer import Localization, Localizer
from nsblab.vision.pairing import FrameSetReader
from nsblab.vision.sources import SimSource, open_source

log = logging.getLogger("nsblab.vision")

VirtualFit = Callable[[Lab], dict[str, CameraCalibration]]  # the lab → its virtual cameras' fits


def load_calibrations(
    lab: Lab, config_dir: Path | None, fit_virtual: VirtualFit | None = None
) -> dict[str, CameraCalibration]:
    """Each camera's calibration file (relative to the config), or ``fit_virtual``'s fit of a
    virtual camera; without ``fit_virtual`` every camera needs its file."""
    calibrations: dict[str, CameraCalibration] = {}
    uncalibrated_virtual = False
    for camera in lab.cameras:
        if camera.calibration:
            path = Path(camera.calibration)
            if not path.is_absolute() and config_dir is not None:
                path = config_dir / path
            calibrations[camera.id] = CameraCalibration.load(path)
            for warning in calibrations[camera.id].warnings:
                event(log, "calibration kept with a warning", logging.WARNING, warning=warning)
        elif camera.source.startswith("sim://") and camera.mount is not None:
            if fit_virtual is None:
                raise UserError(
                    f"cameras[{camera.id}].calibration: required (this vision node is given "
                    "no fit for virtual cameras)"
                )
            uncalibrated_virtual = True
        else:
            raise UserError(f"cameras[{camera.id}].calibration: required for a real camera")
    if fit_virtual is not None and uncalibrated_virtual:
        fitted = fit_virtual(lab)
        for camera_id, calibration in fitted.items():
            calibrations.setdefault(camera_id, calibration)
            event(
                log,
                "virtual camera calibrated",
                camera=camera_id,
                reprojection_px=round(calibration.rms_px, 3),
            )
    return calibrations


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def warning_kind(warning: str) -> str:
    """A warning with its numbers blanked: one kind per message template."""
    return _NUMBER.sub("#", warning)


def frame_image(frame: CameraFrame) -> np.ndarray | None:
    """The whole BGR image of a received frame, decoded now; None if it cannot be decoded (the
    node itself hands the localizer ``frames.frame_from_bytes``, decoded as far as needed)."""
    if frame.encoding == "raw":
        height, width = raw_shape(frame.data)
        pixels = np.frombuffer(frame.data, np.uint8, offset=RAW_HEADER.size)
        return pixels.reshape(height, width, 3)
    return cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)


class VisionNode:
    def __init__(
        self,
        lab: Lab,
        bus: Bus,
        config_dir: Path | None = None,
        fit_virtual: VirtualFit | None = None,
    ) -> None:
        self.lab = lab
        self.bus = bus
        self.sources = [open_source(camera, config_dir) for camera in lab.cameras]
        self.localizer = Localizer(lab, load_calibrations(lab, config_dir, fit_virtual))
        self.reader = FrameSetReader(self.sources, lab.vision.pair_tolerance_s)
        self._poses = bus.publisher(bus.keys.poses, PoseSet)
        self._status = bus.publisher(bus.keys.vision_status, VisionStatus)
        self.seq = 0
        self.warnings_seen: Counter[str] = Counter()
        calibrations = self.localizer.calibrations
        self._window = StatusWindow(
            [c.id for c in lab.cameras],
            [w for cal in calibrations.values() for w in cal.warnings],
            {c: d.edge_bias_px for c, d in self.localizer.detectors.items()},
        )

    def start(self) -> None:
        for source in self.sources:
            if isinstance(source, SimSource):
                self.bus.subscribe(
                    self.bus.keys.camera(source.camera_id), CameraFrame, self._pusher(source)
                )
        self.reader.start()

    def _pusher(self, source: SimSource):
        def push(frame: CameraFrame, key: str) -> None:
            # Kept as bytes: the localizer decodes, in its own threads, only what it reads.
            try:
                image = frame_from_bytes(frame.encoding, frame.data)
            except FrameError as exc:
                source.push(frame.stamp, None, f"unreadable {frame.encoding} frame ({exc})")
                return
            source.push(frame.stamp, image)

        return push

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            frames = self.reader.next_set(timeout=0.5)
            if frames is None:
                continue
            frames_at = time.time()
            started = time.perf_counter()
            located = self.localizer.locate(frames)
            locate_s = time.perf_counter() - started
            self._report_warnings(located)
            self.seq += 1
            self._poses.put(self._message(located, frames_at, locate_s))
            self._window.add(frames, located, locate_s)
            if self._window.due():
                self._status.put(self._window.status())

    def _message(self, located: Localization, frames_at: float, locate_s: float) -> PoseSet:
        target = located.target
        return PoseSet(
            seq=self.seq,
            stamp=located.stamp,
            frames_at=frames_at,
            locate_s=locate_s,
            robots=[
                RobotPose(
                    id=r.id,
                    x=r.x,
                    y=r.y,
                    theta=r.theta,
                    cameras=r.cameras,
                    quality=min(max(r.quality, 0.0), 1.0),
                )
                for r in located.robots
            ],
            target=None
            if target is None
            else TargetEstimate(x=target.x, y=target.y, vx=target.vx, vy=target.vy),
        )

    def _report_warnings(self, located: Localization) -> None:
        """Log each kind of warning once, so a covered camera does not flood the log.

        Warnings carry changing numbers ("robot 3: cameras disagree by 1.3 cm"); their kind is
        the text with the numbers blanked. Repeats are counted in ``warnings_seen``.
        """
        for warning in located.warnings:
            kind = warning_kind(warning)
            self.warnings_seen[kind] += 1
            if self.warnings_seen[kind] == 1:
                event(
                    log,
                    "localizer warning (further ones counted)",
                    logging.WARNING,
                    warning=warning,
                )

    def stats(self) -> dict[str, int]:
        return {"pose_sets": self.seq, "warnings": sum(self.warnings_seen.values())}

    def stop(self) -> None:
        self.reader.stop()
        self.localizer.close()


class StatusWindow:
    """Per-camera frame rates and detections over about a second, for ``vision/status``;
    ``calibration_warnings`` (a calibration kept with ``--force``) go in every status."""

    PERIOD_S = 1.0

    def __init__(
        self,
        camera_ids: list[str],
        calibration_warnings: list[str] = (),
        edge_bias_px: dict[str, float] | None = None,
    ) -> None:
        self.camera_ids = camera_ids
        self.calibration_warnings = [w[:200] for w in calibration_warnings][:20]
        self.edge_bias_px = edge_bias_px or {}
        self._reset(time.monotonic())

    def _reset(self, now: float) -> None:
        self._start = now
        self._frames: Counter[str] = Counter()
        self._markers: Counter[str] = Counter()
        self._sets = 0
        self._both = 0
        self._disagreement = 0.0
        self._missing: list[int] = []
        self._warnings: list[str] = []
        self._times: list[float] = []
        self._skews: list[float] = []
        self._offsets: dict[str, list[float]] = {c: [] for c in self.camera_ids}

    def add(self, frames, located: Localization, seconds: float) -> None:
        for frame in frames:
            if getattr(frame, "image", None) is not None:
                self._frames[frame.camera_id] += 1
        for robot in located.robots:
            for camera in robot.cameras:
                self._markers[camera] += 1
        self._sets += 1
        self._both = sum(1 for r in located.robots if len(r.cameras) > 1)
        self._disagreement = max([self._disagreement, *(r.disagreement_m for r in located.robots)])
        self._missing = list(located.missing)
        self._warnings = [w[:200] for w in located.warnings][:20]
        self._times.append(seconds)
        self._skews.append(located.skew_s)
        for camera, offset in located.offsets_s.items():
            self._offsets.setdefault(camera, []).append(offset)

    def due(self) -> bool:
        return time.monotonic() - self._start >= self.PERIOD_S

    def status(self) -> VisionStatus:
        now = time.monotonic()
        span = max(now - self._start, 1e-6)
        sets = max(self._sets, 1)
        times = sorted(self._times)
        message = VisionStatus(
            stamp=time.time(),
            cameras=[
                CameraStatus(
                    camera=c,
                    fps=self._frames[c] / span,
                    markers=round(self._markers[c] / sets),
                    offset_ms=1e3 * _median(self._offsets.get(c, [])),
                    edge_bias_px=self.edge_bias_px.get(c, 0.0),
                )
                for c in self.camera_ids
            ],
            robots_seen_by_both=self._both,
            disagreement_m=self._disagreement,
            missing=self._missing,
            locate_ms=1e3 * times[len(times) // 2] if times else 0.0,
            warnings=self._warnings,
            calibration_warnings=self.calibration_warnings,
            skew_ms=1e3 * _median(self._skews),
        )
        self._reset(now)
        return message


def _median(values: list[float]) -> float:
    """The median of the finite values, 0 if there are none."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.median(finite)) if finite else 0.0
