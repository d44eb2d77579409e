"""The camera's cheap path shows what a full render shows: the frame it sends (regions redrawn
over cached drawings, read out over a static read-out, the JPEG spliced) against the same
world rendered from scratch as one whole-frame region, read out whole with its own noise and
encoded whole by OpenCV. The two differ by their noise only: the same picture (blur, smear,
Bayer colours) once the noise is smoothed away, and noise of the same strength."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.sim_backend.cameras import VirtualCamera, decode_jpeg
from nsblab.sim_backend.scene import obstacles
from nsblab.sim_backend.world import World

QUALITY = 90
SMOOTH_SIGMA_PX = 2.0  # smooths most of the noise away, keeps a 1 px edge shift visible


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


def cluster_world(lab, cam: VirtualCamera) -> World:
    """Three robots near the image centre (two standing, one driving and turning), the rest and
    the target out of view: a small whole-frame render."""
    z = lab.robots[0].marker_height_m
    centre = np.array([cam.width / 2, cam.height / 2])
    pixels = centre + np.array([[-90.0, -40.0], [0.0, 50.0], [95.0, -30.0]])
    world = World(lab)
    world.poses[:, :2] = -1.0
    world.poses[:3, :2] = cam.pixel_to_floor(pixels, z)
    world.poses[:3, 2] = [0.4, 2.0, -1.1]
    world.wheel_speeds[2] = [0.15, 0.11]
    world.target.position[:] = [-1.0, -1.0]
    return world


def sent_frame(cam: VirtualCamera, world: World, frames: int) -> tuple[np.ndarray, float]:
    """The camera's frame after ``frames`` frames (so that still robots' drawings are reused),
    decoded by OpenCV from the spliced JPEG it sends."""
    for _ in range(frames):
        world.advance_to(world.t + 0.07)
        data = cam.render_jpeg(world, QUALITY, world.t)
    return decode_jpeg(data), world.t


def full_frame(cam: VirtualCamera, world: World, t: float) -> np.ndarray:
    """The same instant rendered from scratch: every object drawn in one region holding the
    whole frame, the optics over the whole frame, the mosaic read out whole, encoded whole."""
    groups = cam._world_groups(world)
    members, cores = [], []
    for _, _, core, cluster in cam._clusters(groups):
        members += cluster
        cores.append(core)
    core = (*np.min(cores, axis=0)[:2].tolist(), *np.max(cores, axis=0)[2:].tolist())
    linear = cam._draw_region(members, obstacles(cam.lab), (0, 0, cam.width, cam.height), core)
    developed = cam.sensor.develop(cam.sensor.mosaic(linear), t + 0.5)  # its own noise
    ok, data = cv2.imencode(".jpg", developed, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    assert ok
    return decode_jpeg(data.tobytes())


def smooth(image: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), SMOOTH_SIGMA_PX)


def detail(image: np.ndarray) -> np.ndarray:
    """What ``smooth`` removes: the noise, and the edges' sharpness."""
    return image.astype(np.float32) - smooth(image)


@pytest.fixture(scope="module")
def frames(lab):
    cam = VirtualCamera(lab.cameras[0], lab, seed=4)
    world = cluster_world(lab, cam)
    sent, t = sent_frame(cam, world, frames=3)
    fresh = VirtualCamera(lab.cameras[0], lab, seed=4)  # nothing cached
    return sent, full_frame(fresh, world, t), world, cam


def robot_window(cam: VirtualCamera, world: World, k: int) -> tuple[slice, slice]:
    u, v = cam.project(np.array([[*world.poses[k, :2], 0.0]]))[0].astype(int)
    return np.s_[v - 40 : v + 40, u - 40 : u + 40]


def test_the_sent_frame_is_the_full_render_but_for_noise(frames):
    sent, full, world, cam = frames
    difference = smooth(sent) - smooth(full)
    # smoothed, the noise left after the JPEG stays within ~4 grey levels; a robot shifted by
    # 1 px gives 33, a blur of σ 0.7 or 1.1 instead of 0.9 gives 11
    assert np.abs(difference).max() < 6.0
    for k in range(3):  # each robot's colours (the Bayer filter's and the demosaic's)
        window = robot_window(cam, world, k)
        means = sent[window].reshape(-1, 3).mean(axis=0) - full[window].reshape(-1, 3).mean(axis=0)
        assert np.abs(means).max() < 0.5


def test_the_sent_frame_has_the_full_renders_noise_and_sharpness(frames):
    sent, full, world, cam = frames
    floor = np.s_[100:200, 100:200]
    ratio = detail(sent)[floor].std() / detail(full)[floor].std()
    assert 0.93 < ratio < 1.07  # the noise (a full well of 4000 e⁻, not 6000, gives 0.81)
    for k in range(3):  # the blur and smear of each robot's edges, and the noise on it
        window = robot_window(cam, world, k)
        ratio = detail(sent)[window].std() / detail(full)[window].std()
        assert 0.97 < ratio < 1.03  # a blur of σ 0.7 or 1.1 gives 1.11 or 0.91


def test_the_full_render_is_not_the_sent_frame(frames):
    """The comparison can fail: the two frames' noise is independent (not the same read-out)."""
    sent, full, _, _ = frames
    assert np.abs(sent.astype(int) - full.astype(int)).mean() > 1.0
