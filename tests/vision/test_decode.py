"""The second reading of an undecoded ArUco quad (``nsblab.vision.decode``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab.camera_model import aruco_dictionary
from nsblab.config import load_config
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World
from nsblab.vision.decode import decode_quad
from nsblab.vision.detect import MarkerDetector

DICTIONARY = aruco_dictionary("DICT_4X4_50")
CELL_PX = 6  # a marker of 6 cells (4 bits + border) of 6 px: a 36 px marker


def marker_image(marker_id: int, blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A marker on a white card in a grey frame, blurred; and its corners (ArUco order)."""
    side = 6 * CELL_PX
    frame = np.full((120, 120), 255, np.uint8)
    frame[40 : 40 + side, 40 : 40 + side] = DICTIONARY.generateImageMarker(marker_id, side)
    if blur_px:
        frame = cv2.GaussianBlur(frame, (0, 0), blur_px)
    corners = np.array([[40, 40], [40 + side, 40], [40 + side, 40 + side], [40, 40 + side]], float)
    return frame, corners - 0.5  # pixel edges, in pixel-centre coordinates


@pytest.mark.parametrize("marker_id", [0, 7, 23, 49])
@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_a_quad_decodes_to_its_id_with_the_marker_s_own_corner_first(marker_id, turns):
    image, corners = marker_image(marker_id, 0.0)
    quad = np.roll(corners, -turns, axis=0)  # the candidate's corners start anywhere
    read = decode_quad(image, quad, DICTIONARY, 0.2)
    assert read is not None
    assert read[0] == marker_id
    np.testing.assert_allclose(read[1], corners)


def test_a_flat_or_random_quad_is_not_a_marker():
    _, corners = marker_image(0, 0.0)
    assert decode_quad(np.full((120, 120), 128, np.uint8), corners, DICTIONARY, 0.2) is None
    noise = np.random.default_rng(3).integers(0, 256, (120, 120)).astype(np.uint8)
    assert decode_quad(noise, corners, DICTIONARY, 0.2) is None


def test_the_detector_reads_again_only_new_ground():
    """On the paper lab's frames (σ 0.9, robots driving at 15 cm/s) a detector with the second
    reading finds every marker one without it finds, and none twice."""
    lab = load_config("paper")
    world = World(lab)
    world.wheel_speeds[:] = [0.15, 0.15]
    plain, again = MarkerDetector(lab.vision), MarkerDetector(lab.vision, marker_sides_px=(24, 40))
    for k, camera in enumerate(lab.cameras):
        frame = VirtualCamera(camera, lab, seed=k).render(world)
        ids = again.find(frame).ids
        assert set(plain.find(frame).ids) <= set(ids)
        assert len(ids) == len(set(ids)) >= 3
