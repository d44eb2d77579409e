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

A robot gone from view — missing for ``missing_after_frames`` sets and its track expired — can
only come back across a frame's edge: the other robots stay tracked in windows and each frame's
border strips are searched as whole frames are, a card's diagonal plus a top-speed period's
drive wide (``Localizer._border_px``); one put down inside the view is found by the periodic
whole-frame search.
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
_CORNERS = ((1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0))


def robot_windows(
    calibration: CameraCalibration,
    robots: Sequence[Robot],
    poses: Sequence[tuple[float, float, float]],
    dts: Sequence[float],
) -> list[Window | None]:
    """Where to search each robot's marker in this camera (module docstring), all robots' corners
    in one projection; None for a robot whose prediction is out of its view. ``poses``: the
    predicted (x, y, θ), ``dts``: s since each was seen. Plain floats but for the projection:
    for six robots a numpy call costs more than the arithmetic it does."""
    if not robots:
        return []
    xyz = []
    for robot, (x, y, theta) in zip(robots, poses, strict=True):
        phi = theta + robot.yaw_offset_rad
        c, s, h = math.cos(phi), math.sin(phi), robot.marker_size_m / 2
        for a, b in _CORNERS:  # up (c, s), right (s, −c)
            xyz.append((x + h * (a * c + b * s), y + h * (a * s - b * c), robot.marker_height_m))
    px, ok = project_groups(calibration, np.array(xyz).reshape(len(robots), 4, 3))
    halves, insides = [], []
    for robot, corners, dt in zip(robots, px.tolist(), dts, strict=True):
        (x0, y0), _, (x2, y2), _ = corners
        side_px = math.hypot(x0 - x2, y0 - y2) / math.sqrt(2)
        top = max(-robot.wheel_speed_min_m_s, robot.wheel_speed_max_m_s)
        uncertainty = (top * abs(dt) + PREDICTION_SLACK_M) * side_px / robot.marker_size_m
        halves.append((math.sqrt(0.5) + FINE_MARGIN) * side_px + uncertainty)
        insides.append(uncertainty + EDGE_PX)
    return _windows(calibration, px.tolist(), ok.tolist(), halves, insides)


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
    return _windows(calibration, px.tolist(), ok.tolist(), [half], [uncertainty + EDGE_PX])[0]


_ANGLES = np.linspace(0, 2 * np.pi, 8, endpoint=False)
_RIM = np.column_stack([np.cos(_ANGLES), np.sin(_ANGLES), np.zeros(8)])  # a unit disc's rim


def _windows(
    calibration: CameraCalibration,
    px: list[list[list[float]]],
    ok: list[bool],
    half: list[float],
    inside_px: list[float],
) -> list[Window | None]:
    """For each group of points (px) with ``ok``: the square of half-side ``half`` about its
    centre, clipped to the image; None if it misses the image (or not ``ok``). Decisive when
    all its points lie ``inside_px`` within the image."""
    width, height = calibration.image_size
    out: list[Window | None] = []
    for points, good, h, inside in zip(px, ok, half, inside_px, strict=True):
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        cx, cy = sum(xs) / len(xs), sum(ys) / len(ys)
        x0, y0 = math.floor(cx - h), math.floor(cy - h)
        x1, y1 = math.ceil(cx + h) + 1, math.ceil(cy + h) + 1
        if not good or x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
            out.append(None)
            continue
        decisive = (
            min(xs) >= inside
            and min(ys) >= inside
            and max(xs) <= width - 1 - inside
            and max(ys) <= height - 1 - inside
        )
        box = (max(x0, 0), max(y0, 0), min(x1, width), min(y1, height))
        out.append(Window(box, decisive))
    return out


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
