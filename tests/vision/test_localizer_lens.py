"""The target through a distorting lens: the yellow disc is undistorted like the markers.

The paper lab with a barrel lens (k1 = −0.045) whose intrinsics are configured; the cameras are
calibrated from their rendered reference images by PnP (``calibrate_virtual``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.config.schema import Intrinsics
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.localizer import Localizer
from nsblab.vision.sources import Frame
from tests.support.realcam import random_world


def lens_lab(k1: float):
    lab = load_config("paper")
    for camera in lab.cameras:
        f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
        camera.intrinsics = Intrinsics(
            fx=f, fy=f, cx=(camera.width - 1) / 2, cy=(camera.height - 1) / 2, dist=[k1, 0, 0, 0, 0]
        )
    return lab


@pytest.mark.slow
def test_target_through_a_distorting_lens():
    lab = lens_lab(-0.045)
    calibrations = calibrate_virtual(lab, seed=3)
    cameras = [VirtualCamera(c, lab, seed=10 + k) for k, c in enumerate(lab.cameras)]
    errors = []
    with Localizer(lab, calibrations) as localizer:
        for n in range(10):
            world = random_world(lab, seed=200 + n)
            try:
                frames = [Frame(c.camera.id, 0.07 * n, c.render(world, 0.07 * n)) for c in cameras]
            except cv2.error:
                continue  # the renderer's known empty-remap-box fault with a lens
            target = localizer.locate(frames).target
            assert target is not None
            errors.append(
                1000 * math.hypot(*(np.array([target.x, target.y]) - world.target.position))
            )
    errors = np.array(errors)
    print(f"target through k1 −0.045: median {np.median(errors):.2f} max {errors.max():.2f} mm")
    assert len(errors) >= 6
    assert np.median(errors) <= 0.5 and errors.max() <= 1.0
