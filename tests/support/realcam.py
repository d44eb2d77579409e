"""Realistic camera frames for the localizer's tests: the virtual cameras with their sensor.

The paper lab's cameras with the sensor model on (RGGB mosaic, shot and read noise, γ 2.2,
JPEG 90; ``sim_backend.sensor``) and the optical blur σ applied in linear light; 20 robots.
"""

from __future__ import annotations

import numpy as np

from nsblab.camera_model import QUIET_ZONE_CELLS, card_side, marker_corners
from nsblab.config import load_config
from nsblab.config.schema import Lab, SensorModel
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World, random_start_poses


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


def realistic_cameras(lab: Lab, sigma: float, seed: int = 0) -> list[VirtualCamera]:
    """The lab's cameras with the sensor model and optical blur σ (px, in linear light)."""
    out = []
    for k, camera in enumerate(lab.cameras):
        real = camera.model_copy(
            update={"blur_px": sigma, "sensor": camera.sensor or SensorModel(), "noise_std": 0.0}
        )
        out.append(VirtualCamera(real, lab, seed=seed + k))
    return out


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
