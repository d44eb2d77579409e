"""Realistic camera frames for the localizer's tests, until the renderer models the sensor.

A sharp virtual-camera frame (blur, noise and vignetting off: true pixel coverage) goes through
what a camera does to light: display → linear (γ 2.2), vignetting, Gaussian blur σ in linear
light, RGGB mosaic, shot noise (full well 6000 e⁻) and read noise (4 e⁻), γ 1/2.2 in 8 bits,
bilinear demosaic, JPEG 90 (design 11, §0).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from nsblab.camera_model import marker_corners
from nsblab.config import load_config
from nsblab.config.schema import Lab
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.scene import QUIET_ZONE_CELLS, card_side
from nsblab.sim_backend.world import World, random_start_poses

GAMMA = 2.2


def lab20(n: int = 20) -> Lab:
    """The paper lab with ``n`` robots (marker ids 0…n−1)."""
    lab = load_config("paper")
    base = lab.robots[0]
    robots = [
        base.model_copy(
            update={"id": i + 1, "marker_id": i, "link": f"socket://x:{i}", "start": None}
        )
        for i in range(n)
    ]
    return lab.model_copy(update={"robots": robots}, deep=True)


def sharp_cameras(lab: Lab, seed: int = 0) -> list[VirtualCamera]:
    out = []
    for k, camera in enumerate(lab.cameras):
        sharp = camera.model_copy(update={"blur_px": 0.0, "noise_std": 0.0, "vignetting": 0.0})
        out.append(VirtualCamera(sharp, lab, seed=seed + k))
    return out


class Sensor:
    """Sharp display-space frame → what a real camera delivers (module docstring)."""

    def __init__(
        self,
        sigma: float,
        vignetting: float = 0.25,
        full_well: float = 6000.0,
        read_e: float = 4.0,
        jpeg: int = 90,
        seed: int = 0,
    ) -> None:
        self.sigma, self.vig, self.fw, self.read, self.jpeg = (
            sigma,
            vignetting,
            full_well,
            read_e,
            jpeg,
        )
        self.rng = np.random.default_rng(seed)
        self._lut = ((np.arange(256) / 255.0) ** GAMMA).astype(np.float32)

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        h, w = bgr.shape[:2]
        lin = self._lut[bgr]
        u = (np.arange(w) - (w - 1) / 2) / (w / 2)
        v = (np.arange(h) - (h - 1) / 2) / (h / 2)
        lin *= (1 - self.vig * (u[None, :] ** 2 + v[:, None] ** 2) / 2).astype(np.float32)[
            ..., None
        ]
        if self.sigma > 0:
            k = 2 * math.ceil(3 * self.sigma) + 1
            lin = cv2.GaussianBlur(lin, (k, k), self.sigma)
        mosaic = np.empty((h, w), np.float32)  # RGGB; BGR channels 2, 1 / 1, 0
        mosaic[0::2, 0::2] = lin[0::2, 0::2, 2]
        mosaic[0::2, 1::2] = lin[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = lin[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = lin[1::2, 1::2, 0]
        e = mosaic * self.fw
        e += self.rng.standard_normal(e.shape, dtype=np.float32) * np.sqrt(
            np.maximum(e, 0) + self.read**2
        )
        value = np.rint(np.clip(e / self.fw, 0, 1) ** (1 / GAMMA) * 255).astype(np.uint8)
        out = cv2.cvtColor(value, cv2.COLOR_BayerBG2BGR)
        _, encoded = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg])
        return cv2.imdecode(encoded, cv2.IMREAD_COLOR)


def random_world(lab: Lab, seed: int) -> World:
    """Random robots, and the target clear of them."""
    world = World(lab, random_start_poses(lab, seed=seed, margin_m=0.04))
    rng = np.random.default_rng(1000 + seed)
    clearance = lab.target.radius_m + lab.robots[0].body_radius_m + 0.01
    while True:
        p = rng.uniform([0.05, 0.05], [lab.arena.width_m - 0.05, lab.arena.height_m - 0.05])
        if np.min(np.hypot(*(world.poses[:, :2] - p).T)) > clearance:
            break
    world.target.position = p
    return world


def whole_cards(camera: VirtualCamera, lab: Lab, world: World, margin_px: float = 2.0) -> set[int]:
    """Marker ids whose whole card (marker and quiet zone) is in the camera's view."""
    out = set()
    for robot, (x, y, theta) in zip(lab.robots, world.poses, strict=True):
        side = card_side(lab.vision.aruco_dictionary, robot.marker_size_m, QUIET_ZONE_CELLS)
        corners = marker_corners(x, y, robot.marker_height_m, theta + robot.yaw_offset_rad, side)
        if camera.in_view(corners, margin_px).all():
            out.add(robot.marker_id)
    return out


def true_corners(camera: VirtualCamera, lab: Lab, world: World) -> dict[int, np.ndarray]:
    """Each robot marker's corners (px, ArUco order) as the camera projects them."""
    out = {}
    for robot, (x, y, theta) in zip(lab.robots, world.poses, strict=True):
        c = marker_corners(
            x, y, robot.marker_height_m, theta + robot.yaw_offset_rad, robot.marker_size_m
        )
        out[robot.marker_id] = camera.project(c)
    return out
