"""The virtual cameras: geometry, what the rendered frames show, and `nsblab render`.

Markers are found with ``cv2.aruco`` directly, so these tests check the renderer against OpenCV,
not against our own localizer.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import yaml

from nsblab.camera_model import CameraGeometry, aruco_dictionary, marker_corners
from nsblab.cli import main
from nsblab.config import load_config
from nsblab.config.schema import Intrinsics, SensorModel
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera, line_kernel
from nsblab.sim_backend.layout import reference_layout
from nsblab.sim_backend.scene import CARD_WHITE, MARKER_BLACK
from nsblab.sim_backend.world import World, random_start_poses


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


# Today's display-space renderer (no sensor model, the Camera defaults): for the exact-edge tests.
PLAIN = {"sensor": None, "blur_px": 0.6}


@pytest.fixture(scope="module")
def cameras(lab):
    """The paper lab's cameras as configured (with their sensor model)."""
    return [VirtualCamera(c, lab, seed=3) for c in lab.cameras]


@pytest.fixture(scope="module")
def plain_cameras(lab):
    return [VirtualCamera(c.model_copy(update=PLAIN), lab, seed=3) for c in lab.cameras]


def detect(image: np.ndarray, blurred: bool = False) -> dict[int, np.ndarray]:
    """ArUco corners (4, 2) by id, sub-pixel refined; ``blurred``: cells read in their middle
    (what a realistic camera's frames need, see design 11 §3)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    if blurred:
        params.minGroupDistance = 0.05
        params.perspectiveRemoveIgnoredMarginPerCell = 0.35
        params.perspectiveRemovePixelPerCell = 10
    detector = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50"), params)
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    if ids is None:
        return {}
    return {int(i): np.reshape(c, (4, 2)) for c, i in zip(corners, np.ravel(ids), strict=True)}


def true_corners(cam: VirtualCamera, world: World, k: int) -> np.ndarray:
    robot = world.robots[k]
    x, y, theta = world.poses[k]
    floor = marker_corners(
        x, y, robot.marker_height_m, theta + robot.yaw_offset_rad, robot.marker_size_m
    )
    return cam.project(floor)


# --- geometry -------------------------------------------------------------------------------


def test_project_matches_opencv_projection_and_homography(cameras):
    cam = cameras[0]
    pts = np.array([[0.3, 0.4, 0.0], [0.9, 1.2, 0.05], [0.55, 0.75, 0.03]])
    rvec, _ = cv2.Rodrigues(cam.R)
    expected, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, None)
    np.testing.assert_allclose(cam.project(pts), expected[:, 0], atol=1e-9)
    h = cam.homography(0.05) @ np.array([0.9, 1.2, 1.0])
    np.testing.assert_allclose(h[:2] / h[2], cam.project(pts[1:2])[0], atol=1e-9)
    np.testing.assert_allclose(cam.pixel_to_floor(cam.project(pts[1:2]), 0.05)[0], [0.9, 1.2])


def test_roll_zero_nadir_camera_shows_the_floor_as_a_map(lab):
    camera = lab.cameras[0].model_copy(deep=True)
    camera.mount.roll_rad = 0.0
    camera.mount.look_at.x, camera.mount.look_at.y = camera.mount.x, camera.mount.y
    cam = CameraGeometry(camera)
    centre, right, up = cam.project(
        np.array(
            [
                [camera.mount.x, camera.mount.y, 0],
                [camera.mount.x + 0.1, camera.mount.y, 0],
                [camera.mount.x, camera.mount.y + 0.1, 0],
            ]
        )
    )
    np.testing.assert_allclose(centre, [(cam.width - 1) / 2, (cam.height - 1) / 2], atol=1e-9)
    assert right[0] > centre[0] and abs(right[1] - centre[1]) < 1e-9  # +x is image right
    assert up[1] < centre[1] and abs(up[0] - centre[0]) < 1e-9  # +y is image up


def test_every_marker_in_the_arena_is_fully_seen_by_a_camera_and_the_middle_by_both(lab, cameras):
    robot = lab.robots[0]
    reach = robot.body_radius_m  # a card at any heading stays inside this circle
    xs = np.linspace(reach, lab.arena.width_m - reach, 33)
    ys = np.linspace(reach, lab.arena.height_m - reach, 31)
    ring = reach * np.array([[math.cos(a), math.sin(a)] for a in np.linspace(0, 2 * np.pi, 12)])
    seen = []
    for cam in cameras:
        pts = np.array(
            [[x + dx, y + dy, robot.marker_height_m] for x in xs for y in ys for dx, dy in ring]
        )
        seen.append(cam.in_view(pts, margin_px=3).reshape(len(xs) * len(ys), -1).all(axis=1))
    seen = np.array(seen)
    assert seen.any(axis=0).all()
    centres_x = np.repeat(xs, len(ys))
    both = seen.all(axis=0)
    assert both[np.abs(centres_x - 0.8) < 0.25].all()  # a 0.5 m band in the middle
    for cam in cameras:
        px = cam.pixels_per_metre(0.8, 0.75, robot.marker_height_m) * robot.marker_size_m
        assert px >= 30


# --- rendered markers -----------------------------------------------------------------------


def test_detected_marker_corners_land_where_project_says(lab, plain_cameras):
    centre_errors, corner_errors = [], []
    for seed in range(4):
        world = World(lab, poses=random_start_poses(lab, seed))
        found = set()
        for cam in plain_cameras:
            markers = detect(cam.render(world))
            for k, robot in enumerate(world.robots):
                if robot.marker_id not in markers:
                    continue
                found.add(robot.marker_id)
                truth = true_corners(cam, world, k)
                corners = markers[robot.marker_id]  # same corner order, or the error is large
                corner_errors.append(np.linalg.norm(corners - truth, axis=1).max())
                centre_errors.append(np.linalg.norm(corners.mean(axis=0) - truth.mean(axis=0)))
        assert found == {r.marker_id for r in lab.robots}  # every robot in at least one view
    assert max(corner_errors) < 0.5  # sub-pixel corners are pulled ~0.25 px inwards by OpenCV
    assert np.median(centre_errors) < 0.05 and max(centre_errors) < 0.15


# The lab's lens blur: the built-in's former σ and a real focus's.
LENS_BLURS = [0.4, 0.9]


@pytest.mark.parametrize("blur", LENS_BLURS)
def test_marker_up_is_heading_plus_yaw_offset(lab, blur):
    """A convention error would turn every marker alike: their mean heading error is held to
    0.5°. Each marker's own reading carries the corner detector's bias on a blurred Bayer
    frame, which changes with σ (OpenCV's sub-pixel corners on a sharp render blurred by
    σ 0.9 afterwards read as the renderer's own blur does): up to 0.65° at σ 0.9."""
    offset = 0.4
    bent = load_config("paper", {"robot_defaults": {"yaw_offset_rad": offset}})
    cam = VirtualCamera(bent.cameras[0].model_copy(update={"blur_px": blur}), bent, seed=1)
    world = World(bent)
    markers = detect(cam.render(world))
    errors = []
    for k, robot in enumerate(world.robots):
        if robot.marker_id not in markers:
            continue
        c = cam.pixel_to_floor(markers[robot.marker_id], robot.marker_height_m)
        up = (c[0] + c[1] - c[2] - c[3]) / 2
        heading = math.atan2(up[1], up[0]) - offset
        errors.append((heading - world.poses[k, 2] + math.pi) % (2 * math.pi) - math.pi)
        assert np.linalg.norm(c.mean(axis=0) - world.poses[k, :2]) < 0.001  # centre above C
    assert len(errors) >= 4
    assert abs(np.mean(errors)) < math.radians(0.5)
    assert max(abs(e) for e in errors) < math.radians(1.0)


def test_edges_are_unbiased_in_a_clean_frame(lab):
    """With no blur or noise, a marker's outer edges are where project() puts them.

    Each pixel holds the area fraction it sees, so along a row crossing an edge from level A to
    level B, the edge lies at  a − ½ + Σ_u (I_u − B) / (A − B)  (window starting at pixel a).
    """
    clean = {"sensor": None, "blur_px": 0.0, "noise_std": 0.0, "vignetting": 0}
    camera = lab.cameras[0].model_copy(update=clean)
    cam = VirtualCamera(camera, lab)
    errors = []
    for dy in np.linspace(0.0, 0.002, 5):  # sub-pixel shifts of the marker
        world = World(lab)
        world.poses[0] = [0.6, 0.6 + dy, math.pi / 2]
        gray = cv2.cvtColor(cam.render(world), cv2.COLOR_BGR2GRAY).astype(float)
        truth = true_corners(cam, world, 0)
        v = round(truth[:, 1].min() + np.ptp(truth[:, 1]) / 12)  # mid top border cell
        row = gray[v]
        left, right = np.split(truth[np.argsort(truth[:, 0])], 2)  # corners of each edge
        u0, u1 = (p[0] + (v - p[1]) * (q[0] - p[0]) / (q[1] - p[1]) for p, q in (left, right))
        for edge, start, end in ((u0, CARD_WHITE, MARKER_BLACK), (u1, MARKER_BLACK, CARD_WHITE)):
            a = math.floor(edge) - 3
            window = row[a : a + 7]  # starts at level `start`, ends at level `end`
            errors.append(a - 0.5 + np.sum((window - end) / (start - end)) - edge)
    assert max(abs(e) for e in errors) < 0.03


# --- the rest of the scene ------------------------------------------------------------------


@pytest.mark.parametrize("sensor", [False, True])
def test_target_disc_is_the_yellow_blob_where_the_target_is(lab, cameras, plain_cameras, sensor):
    world = World(lab)
    cam = (cameras if sensor else plain_cameras)[0]
    hsv = cv2.cvtColor(cam.render(world), cv2.COLOR_BGR2HSV)
    vision = lab.vision.target_hsv
    mask = cv2.inRange(hsv, np.array(vision.lower), np.array(vision.upper))
    count, _, stats, centroids = cv2.connectedComponentsWithStats(mask)
    areas = stats[1:, cv2.CC_STAT_AREA]
    if sensor:  # demosaic fringes at other colour edges may be yellow-ish: a few pixels
        assert count == 2 or np.sort(areas)[-2] < 10
        order = np.argsort(areas)[::-1] + 1
        stats, centroids = stats[[0, *order]], centroids[[0, *order]]
    else:
        assert count == 2  # background and one blob: nothing else in the frame is yellow
    tx, ty = world.target.position
    ring = np.array(
        [
            [
                tx + world.target.radius_m * math.cos(a),
                ty + world.target.radius_m * math.sin(a),
                lab.target.height_m,
            ]
            for a in np.linspace(0, 2 * np.pi, 64, endpoint=False)
        ]
    )
    outline = cam.project(ring).astype(np.float32)
    assert stats[1, cv2.CC_STAT_AREA] == pytest.approx(cv2.contourArea(outline), rel=0.05)
    centre = cam.project(np.array([[tx, ty, lab.target.height_m]]))[0]
    assert np.linalg.norm(centroids[1] - centre) < 0.3


def test_same_world_and_time_give_the_same_frame_and_noise_changes_with_time(lab, plain_cameras):
    world = World(lab)
    cam = plain_cameras[1]
    a, b, c = cam.render(world, 0.07), cam.render(world, 0.07), cam.render(world, 0.14)
    assert np.array_equal(a, b)
    diff = a.astype(int) - c
    assert 1.0 < diff.std() < 2 * math.sqrt(2) * lab.cameras[1].noise_std


@pytest.mark.parametrize("sensor", [False, True])
def test_moving_a_robot_changes_only_its_neighbourhood(lab, cameras, plain_cameras, sensor):
    cam = (cameras if sensor else plain_cameras)[0]
    world = World(lab)
    before = cam.render(world, 0.0, compress=False)  # (JPEG spreads a change over its blocks)
    world.poses[0, 0] += 0.05
    after = cam.render(world, 0.0, compress=False)
    changed = np.argwhere(np.any(before != after, axis=2))
    x, y, _ = world.poses[0]
    corners = cam.project(np.array([[x - 0.1, y - 0.1, 0], [x + 0.1, y + 0.1, 0.05]]))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    assert len(changed) > 500
    assert np.all((changed[:, ::-1] >= lo) & (changed[:, ::-1] <= hi))


def test_reference_markers_lie_in_view_and_render_where_projected(lab, plain_cameras):
    robot_ids = {r.marker_id for r in lab.robots}
    for cam in plain_cameras:
        layout = reference_layout(lab, cam.camera)
        ids = [m[0] for m in layout]
        assert len(layout) >= 12 and len(set(ids)) == len(ids) and not set(ids) & robot_ids
        assert {m[3] for m in layout} == {0.0, lab.robots[0].marker_height_m}
        markers = detect(cam.render_reference(layout))
        assert sorted(markers) == sorted(ids)
        for marker_id, x, y, z in layout:
            truth = cam.project(marker_corners(x, y, z, math.pi / 2, lab.robots[0].marker_size_m))
            assert np.linalg.norm(markers[marker_id].mean(axis=0) - truth.mean(axis=0)) < 0.15


@pytest.mark.slow
def test_a_distorting_lens_bends_the_view_as_opencv_models_it(lab):
    """Undistorting the frame with OpenCV gives the pinhole camera's frame; markers still land
    where project() (lens included, as cv2.projectPoints) puts them."""
    clean = {**PLAIN, "noise_std": 0.0, "vignetting": 0.0}
    pinhole = VirtualCamera(lab.cameras[0].model_copy(update=clean), lab)
    fx, fy, cx, cy = pinhole.K[0, 0], pinhole.K[1, 1], pinhole.K[0, 2], pinhole.K[1, 2]
    intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, dist=[-0.12, 0.03, 0.001, -0.0005, 0.0])
    lens = VirtualCamera(lab.cameras[0].model_copy(update={**clean, "intrinsics": intrinsics}), lab)
    world = World(lab, poses=random_start_poses(lab, 0))
    image = lens.render(world)
    size = (lens.width, lens.height)
    maps = cv2.initUndistortRectifyMap(lens.K, lens.dist, None, lens.K, size, cv2.CV_32FC1)
    undistorted = cv2.remap(image, *maps, cv2.INTER_LINEAR)
    smooth = [
        cv2.GaussianBlur(i.astype(np.float32), (0, 0), 1.0)  # soften resampling noise
        for i in (undistorted, pinhole.render(world))
    ]
    diff = np.abs(smooth[0] - smooth[1])[40:-40, 40:-40]
    assert diff.mean() < 0.3 and np.percentile(diff, 99.9) < 9  # ~6 here; 12 if 0.25 px off
    assert np.abs(image.astype(int) - pinhole.render(world)).mean() > 5  # the lens does bend
    markers = detect(image)
    assert len(markers) >= 3
    for k, robot in enumerate(world.robots):
        if robot.marker_id in markers:
            centre = markers[robot.marker_id].mean(axis=0)
            assert np.linalg.norm(centre - true_corners(lens, world, k).mean(axis=0)) < 0.3


def test_bad_distortion_coefficients_are_a_clear_error(lab):
    intrinsics = Intrinsics(fx=900, fy=900, cx=640, cy=480, dist=[0.1, 0.0, 0.0])
    camera = lab.cameras[0].model_copy(update={"intrinsics": intrinsics})
    with pytest.raises(UserError, match=r"cameras\[left\]\.intrinsics\.dist: .* got 3"):
        CameraGeometry(camera)


# --- errors ---------------------------------------------------------------------------------


def test_a_camera_without_a_mount_is_a_clear_error(lab):
    camera = lab.cameras[0].model_copy(update={"mount": None})
    with pytest.raises(UserError, match=r"cameras\[left\]\.mount"):
        VirtualCamera(camera, lab)


def test_unknown_dictionary_and_marker_outside_it_are_clear_errors(lab):
    with pytest.raises(UserError, match=r"vision\.aruco_dictionary"):
        VirtualCamera(lab.cameras[0], load_config("paper", {"vision": {"aruco_dictionary": "X"}}))
    big = load_config("paper", {"robots": [{"id": 1, "marker_id": 77, "link": "socket://x:1"}]})
    with pytest.raises(UserError, match=r"robots\[1\]\.marker_id: 77"):
        VirtualCamera(big.cameras[0], big)


# --- nsblab render --------------------------------------------------------------------------


def test_nsblab_render_writes_views_and_reference_files(tmp_path, lab, capsys):
    assert main(["render", "--config", "paper", "--out", str(tmp_path), "--reference"]) == 0
    for camera in lab.cameras:
        view = cv2.imread(str(tmp_path / f"{camera.id}.png"))
        assert view.shape == (camera.height, camera.width, 3)
        assert detect(view, blurred=True)  # it shows markers
        reference = yaml.safe_load((tmp_path / f"{camera.id}-reference.yaml").read_text())
        assert all(set(m) == {"id", "x", "y", "z"} for m in reference)
        image = cv2.imread(str(tmp_path / f"{camera.id}-reference.png"))
        assert sorted(detect(image, blurred=True)) == sorted(m["id"] for m in reference)
    assert str(tmp_path / "left.png") in capsys.readouterr().out


def test_nsblab_render_reports_an_unwritable_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["render", "--out", str(blocker / "sub")]) == 2
    assert "--out" in capsys.readouterr().err


def test_nsblab_render_reports_a_missing_config(tmp_path, capsys):
    assert main(["render", "--config", str(tmp_path / "nope.yaml"), "--out", str(tmp_path)]) == 2
    assert "nope.yaml" in capsys.readouterr().err


@pytest.mark.parametrize("size", [(1280, 960), (640, 480)])
def test_items_whose_blur_margin_alone_reaches_the_image_are_skipped(lab, size):
    """Seeds where a robot sits just outside a view once made an empty region and crashed."""
    width, height = size
    cameras = [
        VirtualCamera(c.model_copy(update={"width": width, "height": height}), lab, seed=0)
        for c in lab.cameras
    ]
    for seed in (2, 13, *range(20, 30)):
        world = World(lab, random_start_poses(lab, seed))
        for camera in cameras:
            frame = camera.render(world)
            assert frame.shape == (height, width, 3)


# --- the sensor model's time: motion blur and rolling shutter --------------------------------

STILL_SENSOR = {"full_well_e": 1e12, "read_noise_e": 0.0, "jpeg_quality": 0, "bayer": "none"}


def sensor_camera(lab, fov_deg: float = 70.0, **sensor) -> VirtualCamera:
    """Camera left with a noiseless, uncompressed sensor, no lens blur and no vignetting."""
    model = SensorModel(**{**STILL_SENSOR, **sensor})
    update = {"sensor": model, "blur_px": 0.0, "vignetting": 0.0, "fov_deg": fov_deg}
    return VirtualCamera(lab.cameras[0].model_copy(update=update), lab, seed=1)


def edge_spread(linear: np.ndarray, cam: VirtualCamera, world: World, along: np.ndarray):
    """Mean and variance (px, px²) of the line spread of robot 0's marker edge crossed by a
    line along the unit image direction ``along``, from the white quiet cell into the black
    border: the derivative of the linear-light profile, sampled at 0.25 px."""
    robot = world.robots[0]
    x, y, theta = world.poses[0]
    corners = cam.project(marker_corners(x, y, robot.marker_height_m, theta, robot.marker_size_m))
    centre = corners.mean(axis=0)
    cell = np.linalg.norm(corners[1] - corners[0]) / 6
    normal = -along
    edge = centre + normal * 3 * cell  # where the line crosses the marker's outline
    s = np.arange(-0.85 * cell, 0.85 * cell, 0.25)
    pts = (edge[None, :] + s[:, None] * -normal).astype(np.float32)  # outside → inside
    profile = cv2.remap(linear, pts[:, 0:1], pts[:, 1:2], cv2.INTER_LINEAR)[:, 0]
    spread = np.clip(-np.gradient(profile), 0, None)
    mean = np.sum(spread * s) / spread.sum()
    return mean, np.sum(spread * (s - mean) ** 2) / spread.sum()


@pytest.mark.parametrize("speed, exposure", [(0.10, 0.02), (0.15, 0.016)])
def test_motion_blur_smears_along_the_velocity(lab, speed, exposure):
    """A marker moving at v during an exposure T is a box of v·T (in px) convolved with its
    still image: the edge's line spread gains variance (vT)²/12 along the motion and none
    across it, and is centred where the robot was at mid-exposure, (vT)/2 behind."""
    cam = sensor_camera(lab, fov_deg=30.0, exposure_s=exposure)
    world = World(lab)
    world.poses[0] = [0.6, 0.6, math.pi / 2]
    x, y, _ = world.poses[0]
    z = world.robots[0].marker_height_m
    start, end = cam.project(np.array([[x, y, z], [x, y + speed * exposure, z]]))
    along = (end - start) / np.linalg.norm(end - start)
    across = np.array([-along[1], along[0]])
    smear_px = np.linalg.norm(end - start)
    spreads = {}
    for moving in (False, True):
        world.wheel_speeds[0] = [speed, speed] if moving else [0.0, 0.0]
        image = cam.render(world).astype(np.float32)
        linear = cv2.cvtColor((image / 255.0) ** 2.2, cv2.COLOR_BGR2GRAY)
        spreads[moving] = [edge_spread(linear, cam, world, d) for d in (along, -along, across)]
    (m0, v0), (m0b, v0b), (_, v0c) = spreads[False]
    (m1, v1), (m1b, v1b), (_, v1c) = spreads[True]
    measured = math.sqrt(12 * (v1 - v0)), math.sqrt(12 * (v1b - v0b))
    assert smear_px > 3.0  # the test means something
    assert measured == pytest.approx((smear_px, smear_px), abs=0.5)
    assert abs(v1c - v0c) < 0.05  # nothing across the motion
    # Both edges along the motion move back by half the smear (the stamp ends the exposure).
    assert (m1 - m0) == pytest.approx(-smear_px / 2, abs=0.25)
    assert (m1b - m0b) == pytest.approx(smear_px / 2, abs=0.25)


def test_a_moving_robot_leaves_the_still_ones_as_they_were(lab):
    """Smearing one robot changes only the pixels around it (its travel and the blur)."""
    cam = sensor_camera(lab)
    world = World(lab)
    still = cam.render(world)
    world.wheel_speeds[0] = [0.15, 0.15]
    moving = cam.render(world)
    changed = np.argwhere(np.any(moving != still, axis=2))
    assert len(changed) > 0
    robot = world.robots[0]
    x, y, _ = world.poses[0]
    centre = cam.project(np.array([[x, y, robot.marker_height_m]]))[0]
    reach = 1.3 * robot.body_radius_m * cam._px_per_m(np.array([x, y]), 0.0) + 4
    assert np.max(np.hypot(*(changed[:, ::-1] - centre).T)) < reach


def test_the_line_kernel_is_a_centred_box_along_the_travel():
    """Weights sum to 1, are point-symmetric (no shift of the smeared image), and spread as a
    box of L px along the travel (σ = L/√12) to within the rounding to pixels (½ px)."""
    for travel in [(2.3, 0.0), (1.1, -2.7), (0.5, 0.5), (4.0, 3.0)]:
        kernel = line_kernel(travel)
        r = kernel.shape[0] // 2
        ys, xs = np.mgrid[-r : r + 1, -r : r + 1]
        along = np.asarray(travel) / math.hypot(*travel)
        s = xs * along[0] + ys * along[1]
        assert kernel.sum() == pytest.approx(1.0, abs=1e-6)
        assert np.allclose(kernel, kernel[::-1, ::-1])
        spread = math.sqrt(np.sum(kernel * s**2))
        assert spread == pytest.approx(math.hypot(*travel) / math.sqrt(12), abs=0.5)
    assert line_kernel((0.01, 0.02)) is None


def test_rolling_shutter_shifts_lower_rows_later(lab):
    """Read out top to bottom over 30 ms, a robot is drawn as it is when its row is read:
    lower in the image, further along its path; the stamp stays the readout start."""
    readout = 0.03
    cam = sensor_camera(lab, exposure_s=0.0, rolling_shutter_s=readout)
    speed = 0.15
    shifts = []
    for row in (120, 840):
        world = World(lab)
        x, y = cam.pixel_to_floor(np.array([[640.0, row]]), world.robots[0].marker_height_m)[0]
        world.poses[0] = [x, y, 0.3]
        still = detect(cam.render(world))[world.robots[0].marker_id].mean(axis=0)
        world.wheel_speeds[0] = [speed, speed]
        moved = detect(cam.render(world))[world.robots[0].marker_id].mean(axis=0)
        z = world.robots[0].marker_height_m
        later = readout * row / cam.height  # approximately: the centre's row
        ahead = [x + speed * later * math.cos(0.3), y + speed * later * math.sin(0.3), z]
        expected = cam.project(np.array([ahead]))[0] - cam.project(np.array([[x, y, z]]))[0]
        shifts.append(np.linalg.norm(moved - still))
        assert np.linalg.norm(moved - still - expected) < 0.15
    assert shifts[1] > 5 * shifts[0]


# Sub-pixel corners' pull on a blurred, distorted marker: the mean of its four corners strays
# from the projected one by this much (px) at each lens blur. Measured on a sharp render blurred
# afterwards in linear light, so by the detector, not the renderer: 0.41 px at σ 0.9.
LENS_CENTRE_TOLERANCE_PX = {0.4: 0.3, 0.9: 0.6}


@pytest.mark.parametrize("blur", LENS_BLURS)
def test_a_distorting_lens_with_the_sensor_model_puts_markers_where_projected(lab, cameras, blur):
    """The lens remap runs on the linear canvas: markers land where project() says."""
    base = cameras[0]
    fx, fy, cx, cy = base.K[0, 0], base.K[1, 1], base.K[0, 2], base.K[1, 2]
    intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, dist=[-0.12, 0.03, 0.0, 0.0, 0.0])
    update = {"intrinsics": intrinsics, "blur_px": blur}
    lens = VirtualCamera(lab.cameras[0].model_copy(update=update), lab, seed=3)
    world = World(lab, poses=random_start_poses(lab, 0))
    markers = detect(lens.render(world), blurred=True)
    seen = [k for k, r in enumerate(world.robots) if r.marker_id in markers]
    assert len(seen) >= 3
    for k in seen:
        centre = markers[world.robots[k].marker_id].mean(axis=0)
        error = np.linalg.norm(centre - true_corners(lens, world, k).mean(axis=0))
        assert error < LENS_CENTRE_TOLERANCE_PX[blur]
