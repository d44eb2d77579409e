"""The edges corner refinement on synthetic squares with known subpixel corners."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nsblab.vision.edges import linear_lut, refine_edges, refine_images

SUPERSAMPLE = 8
DARK, LIGHT = 0.04, 0.85  # linear light inside and outside the square


def _square(centre: tuple[float, float], side: float, angle: float) -> np.ndarray:
    """Corners (4, 2) px of a square, clockwise on screen (y down) like ArUco's."""
    c, s = math.cos(angle), math.sin(angle)
    half = side / 2 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    return np.asarray(centre) + half @ np.array([[c, s], [-s, c]])


def _render(corners: np.ndarray, size: int, sigma: float, gamma: float) -> np.ndarray:
    """A dark convex quad on light ground: exact pixel coverage (supersampled), Gaussian blur σ
    in linear light, then encoded as 255·L^(1/γ) in 8 bits. Pixel centres at integers."""
    n = size * SUPERSAMPLE
    grid = (np.arange(n) + 0.5) / SUPERSAMPLE - 0.5
    x, y = np.meshgrid(grid, grid)
    inside = np.ones_like(x, dtype=bool)
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0
    coverage = inside.reshape(size, SUPERSAMPLE, size, SUPERSAMPLE).mean(axis=(1, 3))
    light = LIGHT + (DARK - LIGHT) * coverage
    light = cv2.GaussianBlur(light, (0, 0), sigma) if sigma > 0 else light
    return np.round(255 * light ** (1 / gamma)).astype(np.uint8)


@pytest.mark.parametrize("sigma", [0.4, 0.9, 1.5])
def test_corners_of_a_blurred_gamma_encoded_square_are_found_to_a_twentieth_pixel(sigma):
    truth = _square((40.3, 39.7), 33.0, 0.31)
    image = _render(truth, 80, sigma, 2.2)
    rng = np.random.default_rng(1)
    start = truth + rng.uniform(-0.7, 0.7, truth.shape)  # as rough as ArUco's quad
    refined = refine_edges(image, start[None], 6, linear_lut(2.2))[0]
    error = np.linalg.norm(refined - truth, axis=1)
    print(f"σ {sigma}: corner errors {np.round(error, 3)} px")
    assert error.max() <= 0.05


def test_the_encoding_must_be_undone_or_blurred_edges_move_to_the_dark_side():
    truth = _square((40.0, 40.0), 33.0, 0.2)
    image = _render(truth, 80, 1.5, 2.2)
    centre = truth.mean(axis=0)

    def inward(gamma: float) -> np.ndarray:
        refined = refine_edges(image, truth[None], 6, linear_lut(gamma))[0]
        return np.linalg.norm(truth - centre, axis=1) - np.linalg.norm(refined - centre, axis=1)

    assert inward(1.0).min() > 0.6  # grey levels as they are: each edge ≈ 0.45 σ inside
    assert np.abs(inward(2.2)).max() < 0.05


def test_a_quad_without_an_edge_is_left_as_found():
    flat = np.full((80, 80), 200, np.uint8)
    quad = _square((40.0, 40.0), 30.0, 0.0)[None]
    assert np.array_equal(refine_edges(flat, quad, 6, linear_lut(2.2)), quad)
    assert refine_edges(flat, quad[:0], 6, linear_lut(2.2)).shape == (0, 4, 2)


def test_images_refined_together_come_out_as_refined_one_by_one():
    squares = [_square((40.3, 39.7), 33.0, 0.31), _square((38.0, 41.0), 28.0, -0.2)]
    images = [_render(s, 80, 0.9, 2.2) for s in squares]
    starts = [s[None] + 0.4 for s in squares]
    lut = linear_lut(2.2)
    nothing = np.full((80, 80), 200, np.uint8)  # an image without markers between them
    together = refine_images(
        [images[0], nothing, images[1]], [starts[0], np.zeros((0, 4, 2)), starts[1]], 6, lut
    )
    assert together[1].shape == (0, 4, 2)
    for image, start, refined in zip(images, starts, [together[0], together[2]], strict=True):
        assert np.array_equal(refined, refine_edges(image, start, 6, lut))
