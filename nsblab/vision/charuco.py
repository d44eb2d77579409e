"""Lens intrinsics (K and distortion) from views of a ChArUco board, for ``nsblab calibrate``."""

from __future__ import annotations

import cv2
import numpy as np

from nsblab.camera_model import aruco_dictionary
from nsblab.config.schema import Intrinsics
from nsblab.vision.calibration import CalibrationError


def intrinsics_from_charuco(
    images: list[np.ndarray],
    squares: tuple[int, int],
    square_m: float,
    marker_m: float,
    dictionary: str,
    min_corners: int = 6,
) -> tuple[Intrinsics, float]:
    """K and the lens distortion from views of a ChArUco board (``cv2.calibrateCamera``).

    ``squares`` = (columns, rows) of the chessboard; ``square_m`` and ``marker_m`` the sides of
    a square and of the ArUco marker inside it. Views with fewer than ``min_corners`` chessboard
    corners are skipped; at least three usable views are needed (ten or more from varied angles
    are better). Returns the intrinsics (k1 k2 p1 p2 k3) and the rms reprojection error (px).
    """
    if marker_m >= square_m:
        raise CalibrationError("ChArUco: the marker must be smaller than the square")
    board = cv2.aruco.CharucoBoard(squares, square_m, marker_m, aruco_dictionary(dictionary))
    detector = cv2.aruco.CharucoDetector(board)
    objects, points, size = [], [], None
    for image in images:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if size is not None and (gray.shape[1], gray.shape[0]) != size:
            raise CalibrationError("ChArUco: the images differ in size")
        size = (gray.shape[1], gray.shape[0])
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            continue
        obj, img = board.matchImagePoints(corners, ids)
        objects.append(obj)
        points.append(img)
    if len(objects) < 3:
        raise CalibrationError(
            f"ChArUco: only {len(objects)} of {len(images)} image(s) show the "
            f"{squares[0]}×{squares[1]} board well enough; need at least 3"
        )
    rms, k, dist, _, _ = cv2.calibrateCamera(objects, points, size, None, None)
    intrinsics = Intrinsics(
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        dist=[float(v) for v in dist.ravel()],
    )
    return intrinsics, float(rms)
