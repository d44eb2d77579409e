"""From image features to floor poses: per-camera marker poses, two-camera fusion, tracks.

Marker pose (one camera)
------------------------
The four corners are mapped to the plane of the marker's face, z = ``marker_height_m``, with that
plane's homography (``CameraCalibration.to_plane``), so parallax does not bias the result. The
pose is the least-squares fit of the ideal square of side s (corners q_k, ArUco order, at
direction 0) to the floor corners p_k (a 2-D Procrustes fit):

    centre c = mean p_k,   φ = atan2(Σ q_k × (p_k − c), Σ q_k · (p_k − c)),

where φ is the direction of the marker's "up" (see ``calibration`` for the convention). The robot
wears the marker centred on its axle centre C with up along θ + ``yaw_offset_rad``, so
C = c and θ = φ − ``yaw_offset_rad``. The fit residual (rms corner distance from the fitted
square) measures how much the view is to be trusted: ``quality = clip(1 − rms / (0.1 s), 0, 1)``.

Fusion (two cameras)
--------------------
A camera's position error scales with the floor size of a pixel, so its variance scales with
1 / (marker area in px²); the fused position is the mean weighted by the marker's image area,
the heading the weighted circular mean atan2(Σ w sin θ, Σ w cos θ). The disagreement — the
largest distance between two cameras' positions — flags calibration drift when it exceeds
``vision.disagreement_warn_m``; one beyond ``duplicate_m`` is two different markers with one id.

Velocities, and cameras that are not synchronised
-------------------------------------------------
``PoseTrack``: the least-squares slope of x(t), y(t) and of the unwrapped θ(t) over the last
few stamps (m/s, rad/s): the target's over ``target_velocity_frames`` sets (the centroid task's
feed-forward), each robot's over ``robot_velocity_frames`` (short, so an acceleration lags
little). A gap longer than ``max_gap_s`` or a jump starts a new track.

Two free-running cameras capture one set up to half a period apart. The set's stamp is the
*later* capture t*; a view from camera c, captured at t_c, is moved to t* with the track's
velocity before the views are fused: x += vx Δ, y += vy Δ, θ += ω Δ, Δ = t* − t_c
(``advance_view``). At 15 cm/s and 35 ms that removes 5 mm of apparent disagreement.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from nsblab.config.schema import Robot
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.detect import MarkerDetection

# Ideal corners of a unit square at direction 0 (up = +x, right = −y), ArUco order.
_UNIT_SQUARE = 0.5 * np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


def wrap(angle: float) -> float:
    """Angle wrapped to [−π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class MarkerView:
    """One robot as one camera sees it: axle centre (m), heading (rad), weight and quality."""

    robot_id: int
    camera_id: str
    x: float
    y: float
    theta: float
    weight: float  # marker image area (px²): inverse-variance proxy
    quality: float  # 0..1 from the square-fit residual


def marker_views(
    robots: Sequence[Robot],
    camera_id: str,
    detections: Sequence[MarkerDetection],
    calibration: CameraCalibration,
) -> list[MarkerView]:
    """Each robot's pose from its marker's corners in one camera (module docstring): all of a
    camera's markers at once (per-marker numpy calls were most of the fusion's cost)."""
    if not detections:
        return []
    corners = np.stack([d.corners for d in detections]).astype(float)  # (n, 4, 2) px
    floor = np.empty_like(corners)
    heights = np.array([r.marker_height_m for r in robots])
    for z in np.unique(heights):  # one plane per marker height
        on = heights == z
        floor[on] = calibration.to_plane(corners[on].reshape(-1, 2), float(z)).reshape(-1, 4, 2)
    size = np.array([r.marker_size_m for r in robots])
    centre, direction, rms = fit_squares(floor, size)
    quality = np.clip(1.0 - rms / (0.1 * size), 0.0, 1.0)
    x, y = corners[..., 0], corners[..., 1]
    area = 0.5 * np.abs((x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1))
    return [
        MarkerView(
            robot_id=robot.id,
            camera_id=camera_id,
            x=cx,
            y=cy,
            theta=wrap(phi - robot.yaw_offset_rad),
            weight=w,
            quality=q,
        )
        for robot, (cx, cy), phi, w, q in zip(
            robots,
            centre.tolist(),
            direction.tolist(),
            area.tolist(),
            quality.tolist(),
            strict=True,
        )
    ]


def fit_squares(corners: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares squares of sides ``size`` (n,) through corners (n, 4, 2) in ArUco order (the
    module docstring's Procrustes fit): centres (n, 2), directions φ (n,), rms residuals (n,)."""
    centre = corners.sum(axis=1) / 4
    p = corners - centre[:, None]
    q = size[:, None, None] * _UNIT_SQUARE
    cross = (q[..., 0] * p[..., 1] - q[..., 1] * p[..., 0]).sum(axis=1)
    dot = (q[..., 0] * p[..., 0] + q[..., 1] * p[..., 1]).sum(axis=1)
    phi = np.arctan2(cross, dot)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    # q @ [[c, s], [−s, c]], per quad
    rx = p[..., 0] - (q[..., 0] * c - q[..., 1] * s)
    ry = p[..., 1] - (q[..., 0] * s + q[..., 1] * c)
    rms = np.sqrt((rx * rx + ry * ry).sum(axis=1) / 4)
    return centre, phi, rms


@dataclass(frozen=True)
class FusedPose:
    """A robot's pose from all cameras that saw it, and how far they disagreed (m)."""

    robot_id: int
    x: float
    y: float
    theta: float
    cameras: list[str]
    quality: float
    disagreement_m: float


def fuse_views(views: Sequence[MarkerView], warn_m: float) -> FusedPose:
    """Area-weighted mean position, circular mean heading, max pairwise disagreement.

    quality: the weighted mean of the views' qualities, scaled by warn_m / disagreement when the
    cameras disagree by more than warn_m.
    """
    w = np.array([v.weight for v in views], dtype=float)
    w = w / w.sum() if w.sum() > 0 else np.full(len(views), 1.0 / len(views))
    xy = np.array([[v.x, v.y] for v in views])
    theta = np.array([v.theta for v in views])
    mean = w @ xy
    heading = math.atan2(float(w @ np.sin(theta)), float(w @ np.cos(theta)))
    gaps = [float(np.hypot(*(a - b))) for k, a in enumerate(xy) for b in xy[k + 1 :]]
    disagreement = max(gaps, default=0.0)
    quality = float(w @ np.array([v.quality for v in views]))
    if disagreement > warn_m:
        quality *= warn_m / disagreement
    return FusedPose(
        robot_id=views[0].robot_id,
        x=float(mean[0]),
        y=float(mean[1]),
        theta=heading,
        cameras=[v.camera_id for v in views],
        quality=quality,
        disagreement_m=disagreement,
    )


@dataclass(frozen=True)
class TargetView:
    """The target as one camera sees it: centre on its plane (m), weight, cut off by the border."""

    camera_id: str
    x: float
    y: float
    weight: float
    touches_border: bool


def fuse_target(views: Sequence[TargetView]) -> tuple[np.ndarray, list[str], float] | None:
    """Weighted mean of the cameras that see the disc whole (else of all): centre, cameras, gap."""
    if not views:
        return None
    whole = [v for v in views if not v.touches_border] or list(views)
    w = np.array([v.weight for v in whole], dtype=float)
    xy = np.array([[v.x, v.y] for v in whole])
    centre = (w / w.sum()) @ xy if w.sum() > 0 else xy.mean(axis=0)
    gaps = [float(np.hypot(*(a - b))) for k, a in enumerate(xy) for b in xy[k + 1 :]]
    return centre, [v.camera_id for v in whole], max(gaps, default=0.0)


def advance_view(view: MarkerView, velocity: tuple[float, float, float], dt: float) -> MarkerView:
    """The view moved ``dt`` seconds along ``velocity`` (vx, vy in m/s, ω in rad/s)."""
    if dt == 0 or not math.isfinite(dt):  # no stamp to go by: the view as seen
        return view
    vx, vy, omega = velocity
    return replace(
        view, x=view.x + vx * dt, y=view.y + vy * dt, theta=wrap(view.theta + omega * dt)
    )


class PoseTrack:
    """Velocity from the last poses: least-squares slopes of x, y and unwrapped θ over time."""

    def __init__(self, frames: int = 5, max_gap_s: float = 0.5, max_speed_m_s: float = 1.0) -> None:
        self.frames = max(2, frames)
        self.max_gap_s = max_gap_s
        self.max_speed_m_s = max_speed_m_s  # faster than this between samples: a jump, not motion
        self._samples: deque[tuple[float, float, float, float]] = deque(maxlen=self.frames)
        self._velocity: tuple[float, float, float] | None = None

    def update(self, stamp: float, x: float, y: float, theta: float = 0.0) -> None:
        """Add a sample (θ unwrapped against the previous one); one without a stamp is ignored."""
        if not math.isfinite(stamp):
            return
        if self._samples:
            t0, x0, y0, theta0 = self._samples[-1]
            dt = stamp - t0
            if dt <= 0:
                if dt < 0:
                    self._samples.clear()  # time went back: a replay restarted
                else:
                    return  # same instant again: nothing new
            elif dt > self.max_gap_s or math.hypot(x - x0, y - y0) > self.max_speed_m_s * dt + 0.01:
                self._samples.clear()
            else:
                theta = theta0 + wrap(theta - theta0)
        self._samples.append((stamp, x, y, theta))
        self._velocity = None

    def clear(self) -> None:
        """Forget the samples: the next one starts a new track."""
        self._samples.clear()
        self._velocity = None

    def last(self) -> tuple[float, float, float, float] | None:
        """The latest sample (stamp s, x m, y m, θ rad), None before the first."""
        return self._samples[-1] if self._samples else None

    @property
    def known(self) -> bool:
        """Whether there are two samples of one track, hence a velocity."""
        return len(self._samples) >= 2

    def velocity(self) -> tuple[float, float, float]:
        """(vx, vy, ω); zeros until two samples of one track (computed once per sample)."""
        if self._velocity is None:
            self._velocity = self._slopes()
        return self._velocity

    def _slopes(self) -> tuple[float, float, float]:
        if len(self._samples) < 2:
            return 0.0, 0.0, 0.0
        s = np.array(self._samples)
        s -= s.mean(axis=0)
        t = s[:, 0]
        denom = float(t @ t)
        if denom <= 0:
            return 0.0, 0.0, 0.0
        vx, vy, omega = (float(v) for v in (t @ s[:, 1:]) / denom)
        return vx, vy, omega


@dataclass
class Presence:
    """Counts the frames each robot has gone unseen; missing after ``missing_after`` of them."""

    robot_ids: Iterable[int]
    missing_after: int
    unseen: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.unseen = {i: 0 for i in self.robot_ids}

    def update(self, seen: Iterable[int]) -> tuple[list[int], list[tuple[int, int]]]:
        """Record one frame set → (robots now missing, [(robot found again, frames lost)])."""
        seen = set(seen)
        now_missing, found = [], []
        for robot_id, count in self.unseen.items():
            if robot_id in seen:
                if count >= self.missing_after:
                    found.append((robot_id, count))
                self.unseen[robot_id] = 0
            else:
                self.unseen[robot_id] = count + 1
                if count + 1 == self.missing_after:
                    now_missing.append(robot_id)
        return now_missing, found

    @property
    def missing(self) -> list[int]:
        return sorted(i for i, c in self.unseen.items() if c >= self.missing_after)
