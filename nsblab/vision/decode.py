"""A second reading of an ArUco quad that OpenCV's detector found but could not decode.

OpenCV reads each cell of a candidate's perspective-removed image in the middle of the cell
only (``cell_margin`` of the cell ignored on each side: 0.35 in the built-in labs, so that blur
bleeding across cell borders does not flip bits). A lone white cell among black ones, dimmed by
blur and motion smear, can fall below the Otsu threshold in that small middle and the whole
marker is lost. ``decode_quad`` reads the quad again as OpenCV does — the quad warped to
``PIXELS_PER_CELL`` px per cell, Otsu-thresholded, a cell white when most of its pixels are —
but over a wider part of each cell (``margin``), and identifies the bits in the dictionary
with OpenCV's own error correction. Cost: one small warp per quad (≈ 30 µs).
"""

from __future__ import annotations

import cv2
import numpy as np

PIXELS_PER_CELL = 8
MIN_OTSU_STD = 5.0  # OpenCV's minOtsuStdDev: below it the quad is flat, not a marker
BORDER_ERROR_RATE = 0.35  # OpenCV's maxErroneousBitsInBorderRate
CORRECTION_RATE = 0.6  # OpenCV's errorCorrectionRate


def decode_quad(
    gray: np.ndarray, quad: np.ndarray, dictionary: cv2.aruco.Dictionary, margin: float
) -> tuple[int, np.ndarray] | None:
    """The marker id and its corners (4, 2) in ArUco's order (the marker's own top-left first)
    of a quad (4, 2, px) in a grey image, or None when its bits are not a marker's."""
    cells = dictionary.markerSize + 2  # one black border cell each side
    bits = _cell_bits(gray, quad, cells, margin)
    if bits is None:
        return None
    border = np.concatenate([bits[0], bits[-1], bits[1:-1, 0], bits[1:-1, -1]])
    if border.sum() > BORDER_ERROR_RATE * dictionary.markerSize * dictionary.markerSize:
        return None
    found, marker_id, rotation = dictionary.identify(
        bits[1:-1, 1:-1].astype(np.uint8), CORRECTION_RATE
    )
    if not found:
        return None
    return int(marker_id), np.roll(quad, int(rotation), axis=0)


def _cell_bits(gray: np.ndarray, quad: np.ndarray, cells: int, margin: float) -> np.ndarray | None:
    """Cells (cells × cells) white (True) or black of the quad's perspective-removed image."""
    side = cells * PIXELS_PER_CELL
    square = np.float32([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]])
    warp = cv2.getPerspectiveTransform(quad.astype(np.float32), square)
    image = cv2.warpPerspective(gray, warp, (side, side), flags=cv2.INTER_NEAREST)
    if float(image.std()) < MIN_OTSU_STD:
        return None
    _, white = cv2.threshold(image, 125, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    skip = int(margin * PIXELS_PER_CELL)
    inner = white.reshape(cells, PIXELS_PER_CELL, cells, PIXELS_PER_CELL)[
        :, skip : PIXELS_PER_CELL - skip, :, skip : PIXELS_PER_CELL - skip
    ]
    return inner.mean(axis=(1, 3)) > 0.5
