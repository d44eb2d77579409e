"""The two-camera localizer: camera sources, ArUco detection, target blob, calibration, fusion.

``Localizer(lab, calibrations).locate(frames)`` → ``PoseSet``; ``open_source(camera)`` opens a
camera by its config string; ``CameraCalibration.load(path)`` reads what ``nsblab calibrate``
wrote.
"""

from nsblab.vision.calibration import CameraCalibration, ReferenceMarker, calibrate_virtual
from nsblab.vision.localizer import Localizer, PoseSet, RobotPose, TargetPose
from nsblab.vision.sources import Frame, FrameSetReader, open_source

__all__ = [
    "CameraCalibration",
    "Frame",
    "FrameSetReader",
    "Localizer",
    "PoseSet",
    "ReferenceMarker",
    "RobotPose",
    "TargetPose",
    "calibrate_virtual",
    "open_source",
]
