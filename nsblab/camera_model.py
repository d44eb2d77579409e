"""The camera model shared by the virtual cameras and the localizer: one pinhole camera per mount.

Camera model (pinhole, optionally with lens distortion)
-------------------------------------------------------
A floor point X = (x, y, z) (metres, floor frame: x right, y up, z up) maps to the pixel

    u ~ K (R X + t),   K = [[f, 0, c_x], [0, f, c_y], [0, 0, 1]],   f = (W / 2) / tan(fov / 2),

with c = ((W − 1) / 2, (H − 1) / 2): pixel centres sit at integer coordinates, as in OpenCV and
``cv2.aruco`` corner output. If the camera config gives ``intrinsics``, K is theirs (fx, fy, cx,
cy; ``fov_deg`` is then unused) and a non-zero ``intrinsics.dist`` bends the view through
OpenCV's lens model (as ``cv2.projectPoints``), so a localizer's undistortion can be tested; the
built-in labs have no distortion. The rows of R are the camera axes in the floor frame (OpenCV
camera frame: x right in the image, y down, z along the optical axis):

    z_c = (look_at − position) / ‖·‖            look_at is a point on the floor (z = 0)
    x_0 = z_c × e_y / ‖·‖,   y_0 = z_c × x_0     roll 0: image right = floor +x, image up = floor +y
    x_c = cos ρ x_0 + sin ρ y_0,   y_c = −sin ρ x_0 + cos ρ y_0      (roll ρ about the optical axis)

and t = −R · position. So with roll 0 a camera looking straight down shows the floor as a map
(x right, y up); with roll +90° image right is floor −y and image up is floor +x. A horizontal
plane z = h maps to the image by the homography H_h = K [r_1, r_2, h r_3 + t] (``homography``).

Marker convention (the renderer draws it, the localizer reads it)
-----------------------------------------------------------------
- A robot wears its ArUco marker (``vision.aruco_dictionary``, id ``marker_id``, black square of
  side ``marker_size_m``) horizontal, its face at height ``marker_height_m`` and the **marker
  centre exactly above C**, the robot's wheel-axle centre (no offset).
- Orientation: the marker's "up" — from its bottom edge to its top edge, where the top edge runs
  from corner 0 to corner 1 in OpenCV's corner order — points along the floor direction
  φ = θ + yaw_offset_rad. So the localizer recovers θ = atan2(up) − yaw_offset_rad, with
  up = (c0 + c1 − c2 − c3) / 2 in floor coordinates. Corners in floor coordinates are given by
  ``marker_corners``: c0 = C + s/2 (u − r), c1 = C + s/2 (u + r), c2 = C + s/2 (r − u),
  c3 = C − s/2 (u + r) with u = (cos φ, sin φ), r = (sin φ, −cos φ) (r: the marker's right).
- A reference marker for calibration has its "up" along floor +y (φ = 90°) unless its REF entry
  gives another ``direction``: it reads upright in a top view.
- Cards (printed by ``nsblab markers``, drawn by the virtual cameras): the marker's n+2 cells
  (black border included) span ``marker_size_m``; a white quiet zone of ``QUIET_ZONE_CELLS``
  cells surrounds a robot's marker, ``REFERENCE_QUIET_ZONE_CELLS`` a reference's, so the card
  side is s·(n + 2 + 2q)/(n + 2) (``card_side``). Reference ids start at ``REFERENCE_FIRST_ID``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from nsblab.config.schema import Camera, Intrinsics
from nsblab.errors import UserError

QUIET_ZONE_CELLS = 1  # white margin round a robot's marker, in marker cells
REFERENCE_QUIET_ZONE_CELLS = 2  # printed reference cards have room for a wider margin
REFERENCE_FIRST_ID = 20  # reference markers take ids from here up, skipping the robots'


def marker_corners(x: float, y: float, z: float, phi: float, size_m: float) -> np.ndarray:
    """Floor coordinates (4, 3) of a marker's corners in OpenCV order (see module docstring)."""
    c, s = math.cos(phi), math.sin(phi)  # up (c, s), right (s, −c); in floats: 6× cheaper
    half = size_m / 2
    return np.array(
        [
            [x + half * (c - s), y + half * (s + c), z],  # centre + half (up − right)
            [x + half * (c + s), y + half * (s - c), z],  # centre + half (up + right)
            [x + half * (s - c), y + half * (-c - s), z],  # centre + half (right − up)
            [x - half * (c + s), y - half * (s - c), z],  # centre − half (up + right)
        ]
    )


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """A predefined dictionary by its OpenCV name, e.g. ``DICT_4X4_50``."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise UserError(f"vision.aruco_dictionary: unknown dictionary {name!r} (known: {known})")
    return cv2.aruco.getPredefinedDictionary(code)


def card_side(dictionary: str, marker_size_m: float, quiet_cells: int) -> float:
    """Side (m) of a card: the marker's cells plus ``quiet_cells`` of white on every side."""
    cells = aruco_dictionary(dictionary).markerSize + 2
    return marker_size_m * (cells + 2 * quiet_cells) / cells


def camera_matrix(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """K (3×3) and the distortion vector of a camera's intrinsics."""
    k = np.array(
        [[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0, 0, 1.0]]
    )
    return k, np.array(intrinsics.dist, dtype=float)


class CameraGeometry:
    """The true pinhole model of a mounted camera: ``K``, ``R``, ``t``, ``position`` (floor frame).

    Ground truth for tests and layouts; a localizer must calibrate from images instead.
    """

    def __init__(self, camera: Camera) -> None:
        if camera.mount is None:
            raise UserError(f"cameras[{camera.id}].mount: a virtual camera needs a mount")
        self.camera = camera
        self.width, self.height = camera.width, camera.height
        self.K, self.R, self.t, self.position = _camera_model(camera)
        self.dist = distortion(camera)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (N, 3) → pixels (N, 2), lens distortion included (as cv2.projectPoints)."""
        ideal = self.project_ideal(xyz)
        return ideal if self.dist is None else self.distort(ideal)

    def project_ideal(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (N, 3) → undistorted pixels (N, 2): the pinhole K (R X + t)."""
        cam = np.asarray(xyz, dtype=float) @ self.R.T + self.t
        uvw = cam @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    def homography(self, z: float) -> np.ndarray:
        """Floor (x, y, 1) on the plane at height z → undistorted pixels: K [r1, r2, z r3 + t].

        Undistorted pixels are the pixels of a camera without lens distortion (the default).
        """
        m = np.column_stack([self.R[:, 0], self.R[:, 1], z * self.R[:, 2] + self.t])
        return self.K @ m

    def pixel_to_floor(self, uv: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Pixels (N, 2) → floor points (N, 2) on the plane at height z."""
        ideal = np.asarray(uv, dtype=float) if self.dist is None else self.undistort(uv)
        pts = np.column_stack([ideal, np.ones(len(ideal))])
        xyw = pts @ np.linalg.inv(self.homography(z)).T
        return xyw[:, :2] / xyw[:, 2:3]

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted pixels (N, 2) → pixels, through OpenCV's lens model (``intrinsics.dist``)."""
        uv = np.asarray(uv, dtype=float)
        rays = np.column_stack([(uv - self.K[:2, 2]) / np.diag(self.K)[:2], np.ones(len(uv))])
        out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) → undistorted pixels, iterated to 1e-9 px."""
        pts = np.asarray(uv, dtype=float).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
        out = cv2.undistortPoints(pts, self.K, self.dist, R=np.eye(3), P=self.K, criteria=criteria)
        return out.reshape(-1, 2)

    def in_view(self, xyz: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Whether each floor point projects inside the image, ``margin_px`` from its border."""
        uv = self.project(xyz)
        lo, hi = margin_px - 0.5, np.array([self.width, self.height]) - 0.5 - margin_px
        return np.all((uv >= lo) & (uv <= hi), axis=1)

    def pixels_per_metre(self, x: float, y: float, z: float) -> float:
        """Local image scale (px/m) of the horizontal plane at height z around (x, y)."""
        d = 0.005
        uv = self.project(np.array([[x - d, y, z], [x + d, y, z], [x, y - d, z], [x, y + d, z]]))
        a, b = uv[1] - uv[0], uv[3] - uv[2]
        return float(math.sqrt(abs(a[0] * b[1] - a[1] * b[0])) / (2 * d))


def _camera_model(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """K, R, t and the position of a mounted camera (see module docstring)."""
    mount = camera.mount
    position = np.array([mount.x, mount.y, mount.z])
    forward = np.array([mount.look_at.x, mount.look_at.y, 0.0]) - position
    forward /= np.linalg.norm(forward)
    right0 = np.cross(forward, [0.0, 1.0, 0.0])
    if np.linalg.norm(right0) < 1e-9:  # looking along ±y: keep x as the image's right
        right0 = np.array([1.0, 0.0, 0.0])
    right0 /= np.linalg.norm(right0)
    down0 = np.cross(forward, right0)
    c, s = math.cos(mount.roll_rad), math.sin(mount.roll_rad)
    R = np.stack([c * right0 + s * down0, -s * right0 + c * down0, forward])
    if camera.intrinsics is not None:
        K = camera_matrix(camera.intrinsics)[0]
    else:
        f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
        K = np.array(
            [[f, 0.0, (camera.width - 1) / 2], [0.0, f, (camera.height - 1) / 2], [0.0, 0.0, 1.0]]
        )
    return K, R, -R @ position, position


def distortion(camera: Camera) -> np.ndarray | None:
    """The lens's OpenCV distortion coefficients (``intrinsics.dist``), None if there are none."""
    dist = [] if camera.intrinsics is None else list(camera.intrinsics.dist)
    if not any(dist):
        return None
    if len(dist) not in (4, 5, 8, 12, 14):
        raise UserError(
            f"cameras[{camera.id}].intrinsics.dist: OpenCV takes 4, 5, 8, 12 or 14 "
            f"coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [τx τy]]]]), got {len(dist)}"
        )
    return np.array(dist, dtype=float)
