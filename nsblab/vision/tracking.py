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

A window is *decisive* when the predicted marker lies inside the image by u + 3 px: then not
finding it there means the prediction failed (or the robot is covered), and the camera's
whole frame is searched. Otherwise (the marker at the image's edge, leaving or entering the
view) the window is searched and a miss means nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.camera_model import camera_matrix, marker_corners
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


def robot_window(
    calibration: CameraCalibration,
    robot: Robot,
    pose: tuple[float, float, float],
    dt: float,
) -> Window | None:
    """Where to search the robot's marker in this camera (module docstring); None when the
    prediction is out of its view."""
    x, y, theta = pose
    side_m = robot.marker_size_m
    corners = marker_corners(x, y, robot.marker_height_m, theta + robot.yaw_offset_rad, side_m)
    px = to_pixels(calibration, corners)
    if px is None:
        return None
    side_px = float(np.linalg.norm(px[0] - px[2])) / math.sqrt(2)
    top = max(-robot.wheel_speed_min_m_s, robot.wheel_speed_max_m_s)
    uncertainty = (top * abs(dt) + PREDICTION_SLACK_M) * side_px / side_m
    half = (math.sqrt(0.5) + FINE_MARGIN) * side_px + uncertainty
    return _window(calibration, px, half, uncertainty + EDGE_PX)


def target_window(
    calibration: CameraCalibration,
    centre: tuple[float, float],
    radius_m: float,
    height_m: float,
    dt: float,
) -> Window | None:
    """Where to search the target's disc in this camera; None when out of its view."""
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    rim = np.column_stack(
        [
            centre[0] + radius_m * np.cos(angles),
            centre[1] + radius_m * np.sin(angles),
            np.full(8, height_m),
        ]
    )
    px = to_pixels(calibration, rim)
    if px is None:
        return None
    radius_px = float(np.ptp(px, axis=0).max()) / 2
    uncertainty = (TARGET_SPEED_M_S * abs(dt) + PREDICTION_SLACK_M) * radius_px / radius_m
    half = (1 + TARGET_MARGIN) * radius_px + uncertainty
    return _window(calibration, px, half, uncertainty + EDGE_PX)


def _window(
    calibration: CameraCalibration, px: np.ndarray, half: float, inside_px: float
) -> Window | None:
    """The square of half-side ``half`` about the points' centre, clipped to the image; None if
    it misses the image. Decisive when all points lie ``inside_px`` within the image."""
    width, height = calibration.image_size
    cx, cy = px.mean(axis=0)
    x0, y0 = math.floor(cx - half), math.floor(cy - half)
    x1, y1 = math.ceil(cx + half) + 1, math.ceil(cy + half) + 1
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        return None
    lo, hi = px.min(axis=0), px.max(axis=0)
    decisive = bool(
        lo[0] >= inside_px
        and lo[1] >= inside_px
        and hi[0] <= width - 1 - inside_px
        and hi[1] <= height - 1 - inside_px
    )
    box = (max(x0, 0), max(y0, 0), min(x1, width), min(y1, height))
    return Window(box, decisive)


def to_pixels(calibration: CameraCalibration, xyz: np.ndarray) -> np.ndarray | None:
    """Floor points (n, 3) → the camera's pixels (n, 2), through its lens; None if any is
    behind the camera or the projection is not finite."""
    h = np.column_stack([xyz, np.ones(len(xyz))]) @ calibration.projection.T
    if not (np.all(h[:, 2] > 0) or np.all(h[:, 2] < 0)):  # P is known up to its sign
        return None
    ideal = h[:, :2] / h[:, 2:]
    intrinsics = calibration.intrinsics
    if intrinsics is not None and np.any(intrinsics.dist):
        k, dist = camera_matrix(intrinsics)
        rays = np.column_stack([(ideal - k[:2, 2]) / np.diag(k)[:2], np.ones(len(ideal))])
        ideal, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, dist)
        ideal = ideal.reshape(-1, 2)
    return ideal if np.all(np.isfinite(ideal)) else None
