"""Localizer accuracy on rendered frames against the world's ground truth.

The calibration is fitted from rendered reference-marker images (``calibrate_virtual``), never
taken from the renderer's true projection; the frames are the virtual cameras' 1280×960 views
(perspective, marker height, blur, noise, vignetting) of many random team poses.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nsblab.camera_model import marker_corners
from nsblab.config import load_config
from nsblab.config.schema import Intrinsics
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World, random_start_poses
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.localizer import Localizer
from nsblab.vision.sources import Frame

SCENES = 40


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture(scope="module")
def cameras(lab):
    return [VirtualCamera(c, lab, seed=k) for k, c in enumerate(lab.cameras)]


@pytest.fixture(scope="module")
def calibrations(paper_calibrations):
    return paper_calibrations


def _fully_in_view(camera: VirtualCamera, corners: np.ndarray, margin_px: float) -> bool:
    uv = camera.project(corners)
    lo, hi = margin_px - 0.5, np.array([camera.width, camera.height]) - 0.5 - margin_px
    return bool(np.all((uv >= lo) & (uv <= hi)))


def _random_world(lab, seed: int) -> World:
    world = World(lab, random_start_poses(lab, seed=seed, margin_m=0.04))
    rng = np.random.default_rng(1000 + seed)
    clearance = lab.target.radius_m + lab.robots[0].body_radius_m + 0.01
    while True:  # the target clear of every robot, as in the lab
        p = rng.uniform([0.05, 0.05], [lab.arena.width_m - 0.05, lab.arena.height_m - 0.05])
        if np.min(np.hypot(*(world.poses[:, :2] - p).T)) > clearance:
            break
    world.target.position = p
    return world


@pytest.fixture(scope="module")
def results(lab, cameras, calibrations):
    """Per scene: the world and the pose set the localizer found in its rendered frames."""
    out = []
    with Localizer(lab, calibrations) as localizer:
        for k in range(SCENES):
            world = _random_world(lab, seed=k)
            stamp = 0.07 * k
            frames = [Frame(c.camera.id, stamp, c.render(world, stamp)) for c in cameras]
            out.append((world, localizer.locate(frames)))
    return out


def _errors(lab, results):
    position, heading, target = [], [], []
    for world, poses in results:
        for i, robot in enumerate(lab.robots):
            pose = poses.robot(robot.id)
            if pose is None:
                continue
            x, y, theta = world.poses[i]
            position.append(math.hypot(pose.x - x, pose.y - y))
            heading.append(abs((pose.theta - theta + math.pi) % (2 * math.pi) - math.pi))
        if poses.target is not None:
            tx, ty = world.target.position
            target.append(math.hypot(poses.target.x - tx, poses.target.y - ty))
    return np.array(position), np.degrees(heading), np.array(target)


def test_calibration_is_fitted_from_images_not_copied(lab, cameras, calibrations):
    for camera in cameras:
        cal = calibrations[camera.camera.id]
        assert cal.method.startswith("dlt")
        assert len(cal.markers_used) >= 8 and cal.rms_px < 0.2  # 0.10–0.11 px measured
        # the optical centre comes out of the fit within millimetres of the mount (the depth is
        # the weakest: 0.7–1.8 mm off with the edges refinement, 3–7 mm with the contour's)
        assert np.linalg.norm(cal.camera_centre - camera.position) < 0.005


def test_positions_and_headings_meet_the_accuracy_goals(lab, results):
    position, heading, target = _errors(lab, results)
    assert len(position) == SCENES * len(lab.robots)  # everyone found (see the next test)
    mm = 1000 * position
    print(
        f"\nposition mm: median {np.median(mm):.3f} p99 {np.percentile(mm, 99):.3f} "
        f"max {mm.max():.3f}; heading deg: median {np.median(heading):.3f} "
        f"p99 {np.percentile(heading, 99):.3f} max {heading.max():.3f}; target mm: median "
        f"{1000 * np.median(target):.3f} max {1000 * target.max():.3f}"
    )
    assert np.median(mm) <= 2.0
    assert np.percentile(mm, 99) <= 5.0
    assert np.median(heading) <= 0.5
    assert np.percentile(heading, 99) <= 2.0
    assert len(target) == SCENES
    assert 1000 * target.max() <= 3.0


def test_every_robot_fully_in_a_view_is_found_and_overlap_is_fused(lab, cameras, results):
    overlap = 0
    for world, poses in results:
        for i, robot in enumerate(lab.robots):
            x, y, theta = world.poses[i]
            corners = marker_corners(
                x, y, robot.marker_height_m, theta + robot.yaw_offset_rad, robot.marker_size_m
            )
            seen_by = {c.camera.id for c in cameras if _fully_in_view(c, corners, 1.0)}
            pose = poses.robot(robot.id)
            if seen_by:
                assert pose is not None, f"robot {robot.id} at {world.poses[i]} not found"
                assert seen_by <= set(pose.cameras), (robot.id, seen_by, pose.cameras)
            if len(seen_by) == 2:
                overlap += 1
                assert len(pose.cameras) == 2 and pose.disagreement_m < 0.003
    assert overlap >= SCENES  # the overlap strip is exercised, about a third of the robots


def test_no_warnings_on_clean_frames(results):
    for _, poses in results:
        assert poses.warnings == []
        assert poses.missing == []


def test_robots_at_the_edge_of_a_view_are_found(lab, cameras, calibrations):
    """Markers placed just inside the image border, all round both cameras' views."""
    rng = np.random.default_rng(5)
    robot = lab.robots[0]
    far = [[5.0 + k, 5.0, 0.0] for k in range(1, len(lab.robots))]  # the others off the arena
    checked = 0
    with Localizer(lab, calibrations) as localizer:
        for camera in cameras:
            w, h = camera.width, camera.height
            for k in range(40):
                d = rng.uniform(18.0, 40.0)  # the marker centre's distance from the border (px)
                u, v = [
                    (d, rng.uniform(0, h)),
                    (w - 1 - d, rng.uniform(0, h)),
                    (rng.uniform(0, w), d),
                    (rng.uniform(0, w), h - 1 - d),
                ][k % 4]
                x, y = camera.pixel_to_floor(np.array([[u, v]]), robot.marker_height_m)[0]
                theta = rng.uniform(-math.pi, math.pi)
                card = marker_corners(
                    x, y, robot.marker_height_m, theta, robot.marker_size_m * 8 / 6
                )
                if not _fully_in_view(camera, card, 0.0):
                    continue
                world = World(lab, np.array([[x, y, theta], *far]))
                world.target.position = np.array([5.0, 5.0])
                frame = Frame(camera.camera.id, 0.0, camera.render(world))
                poses = localizer.locate([frame])
                pose = poses.robot(robot.id)
                assert pose is not None, f"marker at ({u:.0f}, {v:.0f}) px not found"
                assert math.hypot(pose.x - x, pose.y - y) < 0.003
                checked += 1
    assert checked >= 20


def test_target_velocity_follows_the_moving_disc(lab, cameras, calibrations):
    world = World(lab)
    world.target.moving = True
    world.target.waypoints = [np.array([0.30, 1.10])]
    speed = world.target.speed_m_s
    estimates = []
    with Localizer(lab, calibrations) as localizer:
        for _ in range(8):
            frames = [Frame(c.camera.id, world.t, c.render(world)) for c in cameras]
            poses = localizer.locate(frames)
            estimates.append((poses.target.vx, poses.target.vy))
            world.step(lab.period_s)
    vx, vy = estimates[-1]
    assert estimates[0] == (0.0, 0.0)  # one sample: no velocity yet
    assert vx == pytest.approx(-speed, abs=0.004)  # heading to smaller x at 2 cm/s
    assert abs(vy) < 0.004


@pytest.mark.slow
def test_a_distorting_lens_is_undistorted_with_the_configured_intrinsics(lab):
    """Barrel distortion that bends straight edges by pixels at the image corners."""
    lens = lab.model_copy(deep=True)
    for camera in lens.cameras:
        f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
        camera.intrinsics = Intrinsics(
            fx=f,
            fy=f,
            cx=(camera.width - 1) / 2,
            cy=(camera.height - 1) / 2,
            dist=[-0.12, 0.03, 0.0005, -0.0003, 0.0],
        )
    calibrations = calibrate_virtual(lens, seed=3)
    # 0.12 px measured (contour refinement: 0.36–0.41)
    assert all(c.method.startswith("pnp") and c.rms_px < 0.2 for c in calibrations.values())
    cameras = [VirtualCamera(c, lens, seed=20 + k) for k, c in enumerate(lens.cameras)]
    errors, ignored = [], []
    blind = {
        c: CameraCalibration(c, cal.image_size, cal.projection) for c, cal in calibrations.items()
    }
    rendered = 0
    with Localizer(lens, calibrations) as localizer, Localizer(lens, blind) as naive:
        for k in range(10):
            world = _random_world(lens, seed=100 + k)
            try:
                frames = [Frame(c.camera.id, 0.07 * k, c.render(world, 0.07 * k)) for c in cameras]
            except cv2.error:
                # Known renderer issue with a lens: an item outside the view, inside the
                # undistorted canvas, makes an empty remap box. Not the localizer's concern.
                continue
            rendered += 1
            for loc, out in ((localizer, errors), (naive, ignored)):
                poses = loc.locate(frames)
                for i, robot in enumerate(lens.robots):
                    pose = poses.robot(robot.id)
                    if pose is not None:
                        x, y, _ = world.poses[i]
                        out.append(math.hypot(pose.x - x, pose.y - y))
    assert rendered >= 4
    errors, ignored = 1000 * np.array(errors), 1000 * np.array(ignored)
    assert len(errors) == rendered * len(lens.robots)
    assert np.median(errors) <= 2.0 and errors.max() <= 5.0
    assert ignored.max() > 5.0  # the same frames with the lens ignored: far off at the edges


@pytest.mark.slow
def test_large_markers_are_found_coarse_to_fine(lab):
    """Markers 7 cm wide (~56 px): detection runs at half resolution, measurement at full."""
    big = lab.model_copy(deep=True)
    for robot in big.robots:
        robot.marker_size_m = 0.07
        robot.body_radius_m = 0.05
    calibrations = calibrate_virtual(big, seed=4)
    cameras = [VirtualCamera(c, big, seed=30 + k) for k, c in enumerate(big.cameras)]
    errors, headings = [], []
    with Localizer(big, calibrations) as localizer:
        assert all(d.coarse_scale == 0.5 for d in localizer.detectors.values())
        for k in range(8):
            world = _random_world(big, seed=200 + k)
            frames = [Frame(c.camera.id, 0.07 * k, c.render(world, 0.07 * k)) for c in cameras]
            poses = localizer.locate(frames)
            assert len(poses.robots) == len(big.robots), poses.warnings
            for i, robot in enumerate(big.robots):
                pose = poses.robot(robot.id)
                x, y, theta = world.poses[i]
                errors.append(math.hypot(pose.x - x, pose.y - y))
                headings.append(abs(math.remainder(pose.theta - theta, 2 * math.pi)))
    assert 1000 * max(errors) < 2.0
    assert math.degrees(max(headings)) < 1.0
