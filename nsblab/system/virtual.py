"""The emulated lab's stand-in for calibration files: its virtual cameras, calibrated from images.

Here because it joins two sides that never import each other: the virtual cameras of
``sim_backend`` render the reference images, the ``vision`` calibration fits them. The vision
node receives it as its ``fit_virtual``.
"""

from __future__ import annotations

from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.fitting import calibrate_image
from nsblab.vision.reference import ReferenceMarker


def calibrate_virtual(lab: Lab, seed: int = 0) -> dict[str, CameraCalibration]:
    """Calibrations of the lab's virtual cameras, fitted from their rendered reference images.

    What an emulated lab's vision node uses in place of calibration files: each mounted camera
    renders the reference layout of ``sim_backend.layout`` (markers on the floor and at the
    robots' marker height), and the camera is calibrated from that image exactly as a real one
    would be — never from the renderer's true projection. A camera with configured
    ``intrinsics`` (a lens) is undistorted with them and fitted by PnP, as ``nsblab calibrate``
    does. A lens without intrinsics is refused here as by ``nsblab calibrate`` (``LensError``).
    """
    size = lab.robots[0].marker_size_m
    out = {}
    for camera in lab.cameras:
        if camera.mount is None:
            raise UserError(f"cameras[{camera.id}]: not a virtual camera (no mount) to calibrate")
        layout = reference_layout(lab, camera)
        virtual = VirtualCamera(camera, lab, seed=seed)
        image = virtual.render_reference(layout)
        reference = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in layout]
        out[camera.id] = calibrate_image(
            image, reference, lab.vision, camera.id, camera.intrinsics, force=False
        )
    return out
