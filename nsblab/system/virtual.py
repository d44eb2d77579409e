"""The emulated lab's stand-in for calibration files: its virtual cameras, calibrated from images.

Here because it joins two sides that never import each other: the virtual cameras of
``sim_backend`` render the reference images, the ``vision`` calibration fits them. The vision
node receives it as its ``fit_virtual``: ``cached_calibration``, the fit kept in the user's cache
(``$NSBLAB_CACHE_DIR``, else ``$XDG_CACHE_HOME/nsblab``, else ``~/.cache/nsblab``) under a key of
everything it depends on — the cameras, the arena, the markers, the vision settings and the code
that renders and fits — so a lab starts without refitting (≈ 2 s of CPU) what it fitted before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from nsblab.config.schema import Intrinsics, Lab
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.fitting import calibrate_image
from nsblab.vision.reference import ReferenceMarker

log = logging.getLogger(__name__)
ENV_CACHE_DIR = "NSBLAB_CACHE_DIR"
# The code a virtual camera's fit depends on: the renderer, the fit, and the schema they read.
FIT_SOURCES = ("sim_backend", "vision", "camera_model.py", "jpeg_tiles.py", "config/schema.py")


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


def cached_calibration(lab: Lab) -> dict[str, CameraCalibration]:
    """``calibrate_virtual(lab)``, from the cache when this setup was fitted before (see the
    module docstring); a cache that cannot be read or written is refitted, never an error."""
    path = cache_dir() / f"virtual-calibration-{fit_key(lab)}.json"
    try:
        return {c: _calibration_from(data) for c, data in json.loads(path.read_text()).items()}
    except (OSError, ValueError, TypeError, KeyError) as exc:
        if not isinstance(exc, FileNotFoundError):
            log.debug("virtual calibration cache %s not used: %s", path, exc)
    fitted = calibrate_virtual(lab)
    # NumPy scalars (residuals, errors) as floats: JSON floats round-trip exactly
    text = json.dumps({c: _calibration_data(cal) for c, cal in fitted.items()}, default=float)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        partial.write_text(text)
        partial.replace(path)  # whole or absent: two labs may start at once
    except OSError as exc:
        log.debug("virtual calibration not cached at %s: %s", path, exc)
    return fitted


def cache_dir() -> Path:
    explicit = os.environ.get(ENV_CACHE_DIR)
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "nsblab"


def fit_key(lab: Lab) -> str:
    """A digest of what the fit of the lab's virtual cameras depends on."""
    digest = hashlib.sha256()
    setup = {
        "cameras": [c.model_dump(mode="json") for c in lab.cameras],
        "arena": lab.arena.model_dump(mode="json"),
        "vision": lab.vision.model_dump(mode="json"),
        "markers": [(r.marker_id, r.marker_size_m, r.marker_height_m) for r in lab.robots],
    }
    digest.update(json.dumps(setup, sort_keys=True).encode())
    package = Path(__file__).resolve().parents[1]
    for name in FIT_SOURCES:
        where = package / name
        for source in sorted(where.rglob("*.py")) if where.is_dir() else [where]:
            digest.update(source.read_bytes())
    return digest.hexdigest()[:24]


def _calibration_data(calibration: CameraCalibration) -> dict:
    """Every field, as JSON takes it."""
    data = {
        f.name: getattr(calibration, f.name)
        for f in dataclasses.fields(calibration)
        if not f.name.startswith("_")
    }
    data["projection"] = calibration.projection.tolist()
    if calibration.intrinsics is not None:
        data["intrinsics"] = calibration.intrinsics.model_dump(mode="json")
    return data


def _calibration_from(data: dict) -> CameraCalibration:
    data = dict(data)
    data["projection"] = np.array(data["projection"], dtype=float)
    data["image_size"] = tuple(data["image_size"])
    if data.get("intrinsics") is not None:
        data["intrinsics"] = Intrinsics.model_validate(data["intrinsics"])
    return CameraCalibration(**data)
