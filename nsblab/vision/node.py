"""The vision node: both cameras → one ``vision/poses`` message per paired frame set.

Real cameras are read by their sources; a ``sim://`` camera's frames arrive over Zenoh on
``sim/camera/{cam}`` from the emulator node and are pushed into its source, so the localizer
runs the same code on both. Cameras without a calibration file are calibrated at start from
their rendered reference-marker image when they are virtual (never from the renderer's truth).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import cv2
import numpy as np

from nsblab.bus.messages import CameraFrame, PoseSet, RobotPose, TargetEstimate
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.logs import event
from nsblab.vision.calibration import CameraCalibration, calibrate_virtual
from nsblab.vision.localizer import Localizer
from nsblab.vision.localizer import PoseSet as Localization
from nsblab.vision.sources import FrameSetReader, SimSource, open_source

log = logging.getLogger("nsblab.vision")


def load_calibrations(lab: Lab, config_dir: Path | None) -> dict[str, CameraCalibration]:
    """Each camera's calibration file (relative to the config), or a fit of a virtual camera."""
    calibrations: dict[str, CameraCalibration] = {}
    uncalibrated_virtual = False
    for camera in lab.cameras:
        if camera.calibration:
            path = Path(camera.calibration)
            if not path.is_absolute() and config_dir is not None:
                path = config_dir / path
            calibrations[camera.id] = CameraCalibration.load(path)
        elif camera.source.startswith("sim://") and camera.mount is not None:
            uncalibrated_virtual = True
        else:
            raise UserError(f"cameras[{camera.id}].calibration: required for a real camera")
    if uncalibrated_virtual:
        fitted = calibrate_virtual(lab)
        for camera_id, calibration in fitted.items():
            calibrations.setdefault(camera_id, calibration)
            event(
                log,
                "virtual camera calibrated",
                camera=camera_id,
                reprojection_px=getattr(calibration, "reprojection_error_px", None),
            )
    return calibrations


class VisionNode:
    def __init__(self, lab: Lab, bus: Bus, config_dir: Path | None = None) -> None:
        self.lab = lab
        self.bus = bus
        self.sources = [open_source(camera, config_dir) for camera in lab.cameras]
        self.localizer = Localizer(lab, load_calibrations(lab, config_dir))
        self.reader = FrameSetReader(self.sources, lab.vision.pair_tolerance_s)
        self._poses = bus.publisher(bus.keys.poses, PoseSet)
        self.seq = 0
        self._warned: set[str] = set()

    def start(self) -> None:
        for source in self.sources:
            if isinstance(source, SimSource):
                self.bus.subscribe(
                    self.bus.keys.camera(source.camera_id), CameraFrame, self._pusher(source)
                )
        self.reader.start()

    def _pusher(self, source: SimSource):
        def push(frame: CameraFrame, key: str) -> None:
            image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
            source.push(frame.stamp, image, None if image is not None else "undecodable image")

        return push

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            frames = self.reader.next_set(timeout=0.5)
            if frames is None:
                continue
            located = self.localizer.locate(frames)
            self._report_warnings(located)
            self.seq += 1
            self._poses.put(self._message(located))

    def _message(self, located: Localization) -> PoseSet:
        target = located.target
        return PoseSet(
            seq=self.seq,
            stamp=located.stamp,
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
        """Log each distinct warning once, so a covered camera does not flood the log."""
        for warning in located.warnings:
            if warning not in self._warned:
                self._warned.add(warning)
                event(log, "localizer warning", logging.WARNING, warning=warning)

    def close(self) -> None:
        self.reader.stop()
        self.localizer.close()
