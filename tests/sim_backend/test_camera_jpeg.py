"""The virtual camera's JPEG is spliced: only the tiles its redrawn boxes touch are encoded, yet
the bytes are those of the whole developed frame's JPEG (``jpeg_tiles``' contract)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab import jpeg_tiles
from nsblab.config import load_config
from nsblab.config.schema import SensorModel
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


def edge_world(lab, cam: VirtualCamera) -> World:
    """Robots cut by each image edge and in its corners, two of them nearly touching (their
    regions merge), all driving and turning."""
    z = lab.robots[0].marker_height_m
    w, h = cam.width, cam.height
    pixels = [
        (6, h / 2),
        (w - 4, 9),
        (w / 2, h - 3),
        (3, h - 5),
        (w / 2, h / 2),
        (w / 2 + 66, h / 2),
    ]
    floor = cam.pixel_to_floor(np.array(pixels, dtype=float), z)
    world = World(lab)
    world.poses[:, :2] = floor
    world.poses[:, 2] = [0.3, 1.2, 2.5, -0.7, 0.0, 3.0]
    world.wheel_speeds[:] = [
        [0.15, 0.13],
        [0.1, 0.15],
        [-0.15, 0.15],
        [0.15, 0.15],
        [0.12, 0.1],
        [0.05, 0.15],
    ]
    return world


@pytest.mark.parametrize(
    "sensor, quality",
    [
        ({}, 90),  # the paper lab's camera
        ({"jpeg_quality": 0, "bayer": "GBRG"}, 95),  # a sensor that does not compress: the node's
        ({"demosaic": "edge_aware"}, 90),  # not local: the whole frame is encoded
        (None, 95),  # the display-space renderer
    ],
)
def test_a_spliced_frame_is_the_whole_frames_jpeg_byte_for_byte(lab, sensor, quality):
    model = None if sensor is None else SensorModel(**sensor)
    cam = VirtualCamera(lab.cameras[0].model_copy(update={"sensor": model}), lab, seed=4)
    world = edge_world(lab, cam)
    for k in range(4):
        world.advance_to(world.t + 0.07)
        t = world.t + 0.001 * k
        data = cam.render_jpeg(world, quality, t)
        whole = jpeg_tiles.encode(cam.render(world, t, compress=False), quality)
        assert data == whole
        assert jpeg_tiles.TiledJpeg.parse(data).interval == jpeg_tiles.restart_interval(cam.width)


def test_a_still_frame_is_the_static_read_outs_jpeg(lab):
    """Without anything in view nothing is encoded anew: the frame is a static read-out's JPEG."""
    cam = VirtualCamera(lab.cameras[0], lab, seed=4)
    world = World(lab)
    world.poses[:, :2] = [-1.0, -1.0]  # out of every view
    world.target.position[:] = [-1.0, -1.0]
    data = cam.render_jpeg(world, 90, 0.07)
    static = cam.sensor.static_jpeg(cam.sensor.pick(0.07), 90)
    assert data == jpeg_tiles.assemble(static.header, static.segments)
    assert data == jpeg_tiles.encode(cam.render(world, 0.07, compress=False), 90)


def test_render_returns_what_a_receiver_decodes_from_the_sent_jpeg(lab):
    cam = VirtualCamera(lab.cameras[0], lab, seed=4)
    world = edge_world(lab, cam)
    data = cam.render_jpeg(world, 90, 0.07)
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(cam.render(world, 0.07), decoded)
