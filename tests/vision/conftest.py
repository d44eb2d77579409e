"""Fixtures shared by the vision tests."""

from __future__ import annotations

import pytest

from nsblab.config import load_config
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.calibration import CameraCalibration


@pytest.fixture(scope="session")
def paper_calibrations() -> dict[str, CameraCalibration]:
    """The paper lab's virtual cameras calibrated from their reference images, once a session.

    Why shared: each fit renders and solves two 1280×960 reference images (about 2 s of CPU),
    and the tests only read it. A camera's capture offset does not enter the fit, so a lab
    with skewed cameras uses it as well.
    """
    return calibrate_virtual(load_config("paper"), seed=7)
