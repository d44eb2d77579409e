"""The virtual camera's sensor model: each stage measured on its own (see sim_backend/sensor.py)."""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest

from nsblab.camera_model import marker_corners
from nsblab.config import ConfigError, load_config
from nsblab.config.schema import SensorModel
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.scene import CARD_WHITE, HEADING_CUE, MARKER_BLACK
from nsblab.sim_backend.sensor import SensorStage
from nsblab.sim_backend.world import World

# A sensor without noise or compression: what is left is the optics, the gamma and quantisation.
NOISELESS = {"full_well_e": 1e12, "read_noise_e": 0.0, "jpeg_quality": 0, "exposure_s": 0.0}


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


def camera(lab, blur_px: float, fov_deg: float = 70.0, **sensor):
    """Paper camera left with a sensor model; no vignetting, so levels are the scene's."""
    model = SensorModel(**{**NOISELESS, **sensor})
    update = {"sensor": model, "blur_px": blur_px, "vignetting": 0.0, "fov_deg": fov_deg}
    return VirtualCamera(lab.cameras[0].model_copy(update=update), lab, seed=5)


def border_row(cam: VirtualCamera, world: World):
    """The row through the middle of robot 0's top border cell and where it crosses the
    marker's left edge (a white quiet cell to its left, black border to its right)."""
    robot = world.robots[0]
    x, y, theta = world.poses[0]
    floor = marker_corners(x, y, robot.marker_height_m, theta, robot.marker_size_m)
    truth = cam.project(floor)
    v = round(truth[:, 1].min() + np.ptp(truth[:, 1]) / 12)
    p, q = truth[np.argsort(truth[:, 0])][:2]
    return v, p[0] + (v - p[1]) * (q[0] - p[0]) / (q[1] - p[1])


def linear(display: np.ndarray, gamma: float = 2.2) -> np.ndarray:
    return (np.asarray(display, float) / 255.0) ** gamma


def test_linear_light_blur_makes_white_bleed(lab):
    """Blur in linear light: the edge's linear profile integrates to the true edge; its display
    profile crosses half-way on the dark side (white bleeds into black, as in a real camera)."""
    cam = camera(lab, blur_px=1.5, fov_deg=30.0, bayer="none")
    world = World(lab)
    world.poses[0] = [0.6, 0.6, math.pi / 2]
    gray = cv2.cvtColor(cam.render(world), cv2.COLOR_BGR2GRAY).astype(float)
    v, edge = border_row(cam, world)
    a = math.floor(edge) - 6
    window = gray[v, a : a + 13]  # white quiet cell → black border, cells are ~12 px here
    white, black = linear(CARD_WHITE), linear(MARKER_BLACK)
    found = a - 0.5 + np.sum((linear(window) - black) / (white - black))
    assert abs(found - edge) < 0.1  # (display-space averaging is 0.28 px off here)
    half = (CARD_WHITE + MARKER_BLACK) / 2
    k = int(np.argmax(window < half))  # first pixel below the display half-way level
    crossing = a + k - 1 + (window[k - 1] - half) / (window[k - 1] - window[k])
    assert crossing - edge > 0.3  # on the dark side


@pytest.mark.parametrize("demosaic", ["bilinear", "edge_aware"])
@pytest.mark.parametrize("bayer", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_bayer_demosaic_keeps_a_flat_colour(bayer, demosaic):
    stage = SensorStage(SensorModel(bayer=bayer, demosaic=demosaic, **NOISELESS), (48, 64), [1])
    colour = np.array([24, 205, 232], np.uint8)  # BGR: the target's yellow
    flat = stage.to_linear(np.broadcast_to(colour, (48, 64, 3)).copy())
    out = stage.capture(flat, 0.0)
    np.testing.assert_allclose(out[8:-8, 8:-8].reshape(-1, 3), [colour] * 1536, atol=1)


def test_the_target_stays_yellow_and_the_heading_cue_red_through_the_sensor(lab):
    cam = camera(lab, blur_px=0.9, full_well_e=6000.0, read_noise_e=4.0, jpeg_quality=90)
    world = World(lab)
    hsv = cv2.cvtColor(cam.render(world), cv2.COLOR_BGR2HSV)
    target = lab.vision.target_hsv
    mask = cv2.inRange(hsv, np.array(target.lower), np.array(target.upper))
    tx, ty = world.target.position
    centre = cam.project(np.array([[tx, ty, lab.target.height_m]]))[0]
    assert mask[round(centre[1]), round(centre[0])] == 255
    x, y, theta = world.poses[0]
    r = 0.82 * world.robots[0].body_radius_m
    top = min(0.03, world.robots[0].marker_height_m)
    u, v = cam.project(np.array([[x + r * math.cos(theta), y + r * math.sin(theta), top]]))[0]
    b, g, red = cam.render(world)[round(v), round(u)].astype(int)
    assert red > g + 60 and red > b + 60, (b, g, red, HEADING_CUE)  # not swapped to blue


@pytest.mark.parametrize("level", [0.05, 0.2, 0.5, 0.8])
def test_noise_follows_shot_and_read_model(level):
    model = SensorModel(bayer="none", gamma=1.0, full_well_e=1000.0, read_noise_e=10.0)
    stage = SensorStage(model, (200, 300), [7])
    flat = np.full((200, 300, 3), level, np.float32)
    out = stage.capture(flat, 0.07).astype(float) / 255.0
    measured = out.var() - 1 / 12 / 255**2  # less the 8-bit quantisation
    electrons = level * model.full_well_e
    expected = (electrons + model.read_noise_e**2) / model.full_well_e**2
    assert measured == pytest.approx(expected, rel=0.1)
    assert out.mean() == pytest.approx(level, abs=0.002)


def test_noise_is_a_function_of_seed_and_time():
    stage = SensorStage(SensorModel(bayer="none"), (60, 80), [7])
    flat = np.full((60, 80, 3), 0.3, np.float32)
    a, b, c = stage.capture(flat, 0.07), stage.capture(flat, 0.07), stage.capture(flat, 0.14)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_jpeg_quality_is_applied(lab):
    cam = camera(lab, blur_px=0.9, full_well_e=6000.0, read_noise_e=4.0)
    frame = cam.render(World(lab))  # jpeg_quality 0: the frame as read out
    sizes = []
    for quality in (95, 75, 40):
        stage = SensorStage(SensorModel(jpeg_quality=quality), frame.shape[:2], [1])
        data = stage.encode(frame)
        sizes.append(len(data))
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(stage.round_trip(frame), decoded)
    assert sizes[0] > sizes[1] > sizes[2]
    none = SensorStage(SensorModel(jpeg_quality=0), frame.shape[:2], [1])
    assert none.encode(frame) is None and none.round_trip(frame) is frame


def test_a_sensor_with_noise_std_or_an_offset_past_the_period_is_refused():
    for change, message in (
        ({"sensor": {}, "noise_std": 3}, "camera 'left': noise_std applies only without sensor"),
        ({"capture_offset_s": 0.08}, "capture_offset_s 0.08 must be below period_s 0.07"),
        ({"sensor": {"bayer": "RGB"}}, "cameras[0].sensor.bayer"),
    ):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config("paper", {"cameras": [{"id": "left", "source": "sim://l", **change}]})


def test_a_rendered_frame_is_a_function_of_seed_and_time(lab):
    """The static background's read-outs are reused, chosen by (seed, t); the redrawn boxes are
    read out with the same noise field, so a frame depends on nothing else."""
    cam = VirtualCamera(lab.cameras[0], lab, seed=2)
    world = World(lab)
    a, b = cam.render(world, 0.07, compress=False), cam.render(world, 0.07, compress=False)
    c = cam.render(world, 0.14, compress=False)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_a_dumped_lab_with_a_sensor_loads_again(lab):
    """Run folders and overrides re-validate a dumped lab, default noise_std included."""
    again = type(lab).model_validate(lab.model_dump())
    assert again.cameras[0].sensor == lab.cameras[0].sensor is not None


@pytest.mark.parametrize("bayer, demosaic", [("RGGB", "bilinear"), ("GBRG", "edge_aware")])
def test_developing_only_the_redrawn_boxes_gives_the_whole_frame_s_demosaic(bayer, demosaic):
    """Boxes at odd offsets, one on the frame's edge: the same pixels as demosaicing the
    whole read-out frame."""
    stage = SensorStage(SensorModel(bayer=bayer, demosaic=demosaic), (96, 128), [5, 6])
    rng = np.random.default_rng(0)
    stage.prepare_static(rng.random((96, 128), dtype=np.float32))
    parts = [(13, 7, rng.random((21, 30), dtype=np.float32)), (101, 70, np.ones((26, 27)))]
    t = 0.35
    frame = stage.develop_over_static(parts, t)
    pick = np.random.default_rng([5, 6, 3, 350000]).integers(len(stage._static))
    (dy, dx), values, _ = stage._static[pick]
    values = values.copy()
    for x0, y0, part in parts:
        h, w = part.shape
        values[y0 : y0 + h, x0 : x0 + w] = stage._read_out(part, (dy + y0, dx + x0))
    assert np.array_equal(frame, stage._demosaic(values))
