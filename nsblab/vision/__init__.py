"""The two-camera localizer: camera sources, ArUco detection, target blob, calibration, fusion.

``Localizer(lab, calibrations).locate(frames)`` → ``Localization``; ``open_source(camera)`` opens
a camera by its config string; ``CameraCalibration.load(path)`` reads what ``nsblab calibrate``
wrote.
"""

from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.localizer import Localization, Localizer, LocatedRobot, LocatedTarget
from nsblab.vision.pairing import FrameSetReader
from nsblab.vision.reference import ReferenceMarker
from nsblab.vision.sources import Frame, open_source

__all__ = [
    "CameraCalibration",
    "Frame",
    "FrameSetReader",
    "Localization",
    "Localizer",
    "LocatedRobot",
    "LocatedTarget",
    "ReferenceMarker",
    "open_source",
]
