"""Where to look: windows around a tracked robot's marker and the target's disc in a camera.

A robot last seen at (x, y, θ) at t₀ with velocity (vx, vy, ω) (``fusion.PoseTrack``) is
predicted at a frame's capture stamp t as (x + vx Δ, y + vy Δ, θ + ω Δ), Δ = t − t₀. Its
marker's corners at ``marker_height_m`` (``camera_model.marker_corners``) go through the
camera's calibration P (and its lens, when the intrinsics distort) to pixels. The window is the
square about their centre of half-side

    h = (√2/2 + m) s + u,   u = (v_top |Δ| + e) · s / side_m,

s the marker's side in px, √2/2 s the corners' reach at any heading, m = ``MarkerDetector
.FINE_MARGIN`` (the quiet zone and the margin the coarse-to-fine search gives a marker), v_top
the robot's top wheel speed (a velocity off by as much as the robot can change it) and
e = ``PREDICTION_SLACK_M``. The target's disc (radius r at its height) likewise, with
``TARGET_SPEED_M_S``.

A window is *decisive* when the predicted disc (or marker) lies inside the image by u + 3 px:
then not finding the target there means the prediction failed, and the camera's whole frame is
searched. Otherwise (at the image's edge, leaving or entering the view) a miss means nothing.
(A robot's marker is searched for whole when no camera finds it in its window: one camera
alone may fail to read a marker that is where predicted.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.camera_model import camera_matrix
from nsblab.config.schema import Robot
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.frames import Box

PREDICTION_SLACK_M = 0.004  # besides the speed term: calibration and velocity noise (m)
TARGET_SPEED_M_S = 0.15  # the target disc's top speed assumed (a robot's; the paper's is 0.02)
FINE_MARGIN = 0.6  # of the marker side around it (as the coarse-to-fine search's windows)
EDGE_PX = 3.0  # a marker closer to the image's edge may not be detected (ArUco's border)
TARGET_MARGIN = 0.5  # of the disc's radius in px, around its rim


@dataclass(frozen=True)
class Window:
    """A window (x0, y0, x1, y1) px to search, and whether a miss there is decisive."""

    box: Box
    decisive: bool


def predict(
    pose: tuple[float, float, float], velocity: tuple[float, float, float], dt: float
) -> tuple[float, float, float]:
    """The pose ``dt`` s on at constant velocity (m, m, rad)."""
    x, y, theta = pose
    vx, vy, omega = velocity
    return x + vx * dt, y + vy * dt, theta + omega * dt


# Corner k = centre + half (a_k up + b_k right), in OpenCV order (``camera_model.marker_corners``).
_UP = np.array([1.0, 1.0, -1.0, -1.0])
_RIGHT = np.array([-1.0, 1.0, 1.0, -1.0])


def robot_windows(
    calibration: CameraCalibration,
    robots: Sequence[Robot],
    poses: np.ndarray,
    dts: np.ndarray,
) -> list[Window | None]:
    """Where to search each robot's marker in this camera (module docstring), all robots in one
    projection (the planning is small arrays: per-robot numpy calls were most of its cost);
    None for a robot whose prediction is out of its view. ``poses`` (n, 3) predicted (x, y, θ),
    ``dts`` (n,) s since each was seen."""
    if not len(robots):
        return []
    side_m = np.array([r.marker_size_m for r in robots])
    height = np.array([r.marker_height_m for r in robots])
    phi = poses[:, 2] + np.array([r.yaw_offset_rad for r in robots])
    cos, sin = np.cos(phi)[:, None], np.sin(phi)[:, None]
    half_m = side_m[:, None] / 2
    x = poses[:, :1] + half_m * (_UP * cos + _RIGHT * sin)
    y = poses[:, 1:2] + half_m * (_UP * sin - _RIGHT * cos)
    xyz = np.stack([x, y, np.broadcast_to(height[:, None], x.shape)], axis=-1)  # (n, 4, 3)
    px, ok = project_groups(calibration, xyz)
    side_px = np.hypot(*(px[:, 0] - px[:, 2]).T) / math.sqrt(2)
    top = np.array([max(-r.wheel_speed_min_m_s, r.wheel_speed_max_m_s) for r in robots])
    uncertainty = (top * np.abs(dts) + PREDICTION_SLACK_M) * side_px / side_m
    half = (math.sqrt(0.5) + FINE_MARGIN) * side_px + uncertainty
    return _windows(calibration, px, ok, half, uncertainty + EDGE_PX)


def target_window(
    calibration: CameraCalibration,
    centre: tuple[float, float],
    radius_m: float,
    height_m: float,
    dt: float,
) -> Window | None:
    """Where to search the target's disc in this camera; None when out of its view."""
    rim = _RIM * radius_m + (centre[0], centre[1], height_m)
    px, ok = project_groups(calibration, rim[None])
    if not ok[0]:
        return None
    radius_px = float(np.ptp(px[0], axis=0).max()) / 2
    uncertainty = (TARGET_SPEED_M_S * abs(dt) + PREDICTION_SLACK_M) * radius_px / radius_m
    half = (1 + TARGET_MARGIN) * radius_px + uncertainty
    return _windows(calibration, px, ok, np.array([half]), np.array([uncertainty + EDGE_PX]))[0]


_ANGLES = np.linspace(0, 2 * np.pi, 8, endpoint=False)
_RIM = np.column_stack([np.cos(_ANGLES), np.sin(_ANGLES), np.zeros(8)])  # a unit disc's rim


def _windows(
    calibration: CameraCalibration,
    px: np.ndarray,
    ok: np.ndarray,
    half: np.ndarray,
    inside_px: np.ndarray,
) -> list[Window | None]:
    """For each group of points (n, k, 2) with ``ok``: the square of half-side ``half`` about
    its centre, clipped to the image; None if it misses the image (or not ``ok``). Decisive when
    all its points lie ``inside_px`` within the image."""
    width, height = calibration.image_size
    centre = px.mean(axis=1)
    lo_box = np.floor(centre - half[:, None]).astype(int)
    hi_box = np.ceil(centre + half[:, None]).astype(int) + 1
    lo, hi = px.min(axis=1), px.max(axis=1)
    size = np.array([width, height])
    decisive = np.all(lo >= inside_px[:, None], axis=1) & np.all(
        hi <= size - 1 - inside_px[:, None], axis=1
    )
    seen = ok & np.all(hi_box > 0, axis=1) & np.all(lo_box < size, axis=1)
    lo_box, hi_box = np.maximum(lo_box, 0).tolist(), np.minimum(hi_box, size).tolist()
    return [
        Window((a[0], a[1], b[0], b[1]), bool(d)) if s else None
        for a, b, d, s in zip(lo_box, hi_box, decisive.tolist(), seen.tolist(), strict=True)
    ]


def project_groups(
    calibration: CameraCalibration, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Groups of floor points (n, k, 3) → the camera's pixels (n, k, 2), through its lens, in
    one call; and whether each group lies wholly in front of the camera, finite (n,)."""
    n, k, _ = xyz.shape
    h = xyz.reshape(-1, 3) @ calibration.projection[:, :3].T + calibration.projection[:, 3]
    w = h[:, 2].reshape(n, k)
    ok = np.all(w > 0, axis=1) | np.all(w < 0, axis=1)  # P is known up to its sign
    with np.errstate(divide="ignore", invalid="ignore"):
        ideal = h[:, :2] / h[:, 2:]
    finite = np.isfinite(ideal)
    px = _through_lens(calibration, np.where(finite, ideal, 0.0)).reshape(n, k, 2)
    ok &= finite.reshape(n, -1).all(axis=1) & np.isfinite(px).reshape(n, -1).all(axis=1)
    return px, ok


def _through_lens(calibration: CameraCalibration, ideal: np.ndarray) -> np.ndarray:
    """Pinhole pixels (m, 2) → the lens's, when the intrinsics distort."""
    intrinsics = calibration.intrinsics
    if intrinsics is None or not np.any(intrinsics.dist):
        return ideal
    k, dist = camera_matrix(intrinsics)
    rays = np.column_stack([(ideal - k[:2, 2]) / np.diag(k)[:2], np.ones(len(ideal))])
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, dist)
    return out.reshape(-1, 2)
