"""Camera calibration from one image of reference markers at known floor positions.

What is estimated, and why
--------------------------
A pinhole camera maps a floor-frame point X = (x, y, z) to the image through a 3×4 projection
matrix P:  λ (u, v, 1)ᵀ = P (x, y, z, 1)ᵀ.  Restricted to the horizontal plane at height h, this
is a homography  G_h = [p₁  p₂  h·p₃ + p₄]  from (x, y, 1) to the image, so the image→plane
mapping H_h = G_h⁻¹ *depends on h*: a marker 5 cm above the floor, mapped with the floor's
homography, lands up to ~2 cm off (the parallax h/Z_cam · its distance from the nadir). So we
estimate the whole P, and map every feature with the homography of its own height — robot
markers at ``marker_height_m``, the target disc at ``target.height_m``.

Method (one image; the reference markers' heights z must vary, e.g. some on the floor and
some on blocks at the robots' marker height):

1. Detect the reference markers; each gives 4 corner correspondences (corner floor positions
   from the marker's centre, size and direction).
2. RANSAC over markers: the DLT (Hartley-normalised) of P from three markers at a time, a marker
   an inlier if all its corners reproject within ``inlier_px``. A misplaced or misread reference
   marker is thus rejected as a whole.
3. Levenberg–Marquardt refinement of the reprojection error over all inlier corners.

When the camera's intrinsics are known (config ``intrinsics`` or ChArUco images), P = K [R | t]
is found instead by ``solvePnPRansac`` + LM on the undistorted corners; that also works when all
reference markers lie in one plane. Without intrinsics, coplanar references are refused: one
plane's homography says nothing about other heights.

The reported error: corner reprojection (px, rms and max) and the corners mapped back onto their
own plane against their known positions (mm, rms and max).

Marker direction convention (``nsblab.camera_model``, shared with the virtual cameras): a
marker's *direction* φ is the floor angle of its "up" vector, from the middle of its bottom edge
to the middle of its top edge; ArUco's corner order is top-left, top-right, bottom-right,
bottom-left of the marker.

Here: ``CameraCalibration`` (P, its plane homographies, its YAML file). The fit is
``nsblab.vision.fitting``, the reference markers and REF files ``nsblab.vision.reference``, lens
intrinsics from a ChArUco board ``nsblab.vision.charuco``.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from nsblab.config.schema import Intrinsics
from nsblab.errors import UserError
from nsblab.vision.detect import CONTOUR_EDGE_BIAS_PX

FORMAT = "nsblab-camera-calibration/1"


@dataclass
class CameraCalibration:
    """A camera's projection P (floor metres → undistorted pixels) and how well it fits."""

    camera_id: str
    image_size: tuple[int, int]  # (width, height) px
    projection: np.ndarray  # P, (3, 4)
    intrinsics: Intrinsics | None = None  # corners are undistorted with these before P applies
    method: str = "dlt"
    rms_px: float = 0.0
    max_px: float = 0.0
    rms_mm: float = 0.0
    max_mm: float = 0.0
    markers_used: list[int] = field(default_factory=list)
    outliers: list[int] = field(default_factory=list)
    not_seen: list[int] = field(default_factory=list)
    source: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # e.g. a lens kept with --force
    residuals: dict = field(default_factory=dict)  # by image region (fitting.residual_regions)
    edge_bias_px: float = CONTOUR_EDGE_BIAS_PX  # the refined corners' measured inward offset
    corner_refinement: str = "contour"  # the refinement edge_bias_px was measured with
    _plane_cache: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

    def plane_to_image(self, z: float) -> np.ndarray:
        """G_z: (x, y, 1) on the plane at height z → image, G_z = [p₁ p₂ z·p₃ + p₄]."""
        p = self.projection
        return np.column_stack([p[:, 0], p[:, 1], z * p[:, 2] + p[:, 3]])

    def image_to_plane(self, z: float) -> np.ndarray:
        """H_z = G_z⁻¹: undistorted image points → floor (x, y) on the plane at height z."""
        key = round(float(z), 9)
        h = self._plane_cache.get(key)
        if h is None:
            h = np.linalg.inv(self.plane_to_image(key))
            self._plane_cache[key] = h
        return h

    def to_plane(self, points_px: np.ndarray, z: float) -> np.ndarray:
        """Image points (n, 2) → their floor positions (n, 2) on the plane at height z (m)."""
        return apply_homography(self.image_to_plane(z), points_px)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (n, 3) → undistorted image points (n, 2)."""
        xyz = np.atleast_2d(xyz)
        h = np.column_stack([xyz, np.ones(len(xyz))]) @ self.projection.T
        return h[:, :2] / h[:, 2:]

    @property
    def camera_centre(self) -> np.ndarray:
        """The optical centre (m): the null vector of P."""
        _, _, vt = np.linalg.svd(self.projection)
        c = vt[-1]
        return c[:3] / c[3]

    def metres_per_pixel(self, z: float, at: tuple[float, float] | None = None) -> float:
        """Floor size of one pixel at image point ``at`` (default: the centre), on the plane at
        height z (m/px; the square root of the pixel's floor area)."""
        w, h = self.image_size
        u, v = at if at is not None else (w / 2, h / 2)
        xy = self.to_plane(np.array([[u, v], [u + 1, v], [u, v + 1]]), z)
        (ax, ay), (bx, by) = xy[1] - xy[0], xy[2] - xy[0]
        return float(np.sqrt(abs(ax * by - ay * bx)))

    # --- file ------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        h0 = self.image_to_plane(0.0)
        return {
            "format": FORMAT,
            "camera": self.camera_id,
            "image_size": list(self.image_size),
            "method": self.method,
            "projection": _rows(self.projection / np.linalg.norm(self.projection)),
            "homography_floor": _rows(h0 / h0[2, 2]),
            "camera_centre_m": [round(float(v), 6) for v in self.camera_centre],
            "intrinsics": None if self.intrinsics is None else self.intrinsics.model_dump(),
            "reprojection_error": {
                "rms_px": round(self.rms_px, 4),
                "max_px": round(self.max_px, 4),
                "rms_mm": round(self.rms_mm, 4),
                "max_mm": round(self.max_mm, 4),
            },
            "markers": {
                "used": self.markers_used,
                "outliers": self.outliers,
                "not_seen": self.not_seen,
            },
            "corner_refinement": {
                "method": self.corner_refinement,
                "edge_bias_px": round(self.edge_bias_px, 4),
            },
            "residuals": self.residuals,
            "warnings": self.warnings,
            "source": self.source,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = "# Written by `nsblab calibrate`: P maps floor (x, y, z, 1) in metres to pixels.\n"
        path.write_text(
            text + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None),
            encoding="utf-8",
        )

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise UserError(f"{path}: cannot read the calibration: {exc.strerror or exc}") from exc
        except yaml.YAMLError:
            raise UserError(f"{path}: the calibration is not valid YAML") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise UserError(f"{path}: not an nsblab camera calibration (format: {FORMAT})")
        return cls._from_dict(path, data)

    @classmethod
    def _from_dict(cls, path: Path, data: dict) -> CameraCalibration:
        def need(key: str) -> object:
            if key not in data:
                raise UserError(f"{path}: missing field {key}")
            return data[key]

        try:
            projection = np.array(need("projection"), dtype=float)
            size = tuple(int(v) for v in need("image_size"))  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise UserError(f"{path}: projection and image_size must be numbers") from None
        if projection.shape != (3, 4) or not np.all(np.isfinite(projection)):
            raise UserError(f"{path}: projection must be a finite 3×4 matrix")
        if len(size) != 2 or min(size) <= 0:
            raise UserError(f"{path}: image_size must be [width, height]")
        if abs(np.linalg.det(projection[:, [0, 1, 3]])) < 1e-15:
            raise UserError(f"{path}: projection is singular (the floor would not map)")
        intrinsics = data.get("intrinsics")
        try:
            intr = None if intrinsics is None else Intrinsics.model_validate(intrinsics)
        except ValueError as exc:
            raise UserError(f"{path}: intrinsics: {exc}") from None
        error = data.get("reprojection_error") or {}
        refinement = data.get("corner_refinement") or {}
        try:
            edge_bias = float(refinement.get("edge_bias_px", CONTOUR_EDGE_BIAS_PX))
        except (TypeError, ValueError, AttributeError):
            raise UserError(f"{path}: corner_refinement.edge_bias_px must be a number") from None
        # files from before the method was recorded: only the contour's bias was measured
        refined_with = str(refinement.get("method", "contour"))
        markers = data.get("markers") or {}
        return cls(
            camera_id=str(need("camera")),
            image_size=(size[0], size[1]),
            projection=projection,
            intrinsics=intr,
            method=str(data.get("method", "")),
            rms_px=float(error.get("rms_px", 0.0)),
            max_px=float(error.get("max_px", 0.0)),
            rms_mm=float(error.get("rms_mm", 0.0)),
            max_mm=float(error.get("max_mm", 0.0)),
            markers_used=list(markers.get("used", [])),
            outliers=list(markers.get("outliers", [])),
            not_seen=list(markers.get("not_seen", [])),
            source=dict(data.get("source") or {}),
            warnings=[str(w) for w in data.get("warnings") or []],
            residuals=dict(data.get("residuals") or {}),
            edge_bias_px=edge_bias,
            corner_refinement=refined_with,
        )


def _rows(m: np.ndarray) -> list[list[float]]:
    return [[float(f"{v:.12g}") for v in row] for row in m]


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 2) points through a 3×3 homography."""
    points = np.atleast_2d(points)
    q = points @ h[:, :2].T + h[:, 2]
    return q[:, :2] / q[:, 2:]


class CalibrationError(UserError):
    """The reference image does not determine the camera (too few markers, coplanar, …)."""


class LensError(CalibrationError):
    """The reference markers show a lens and the camera has no intrinsics to undistort it."""
