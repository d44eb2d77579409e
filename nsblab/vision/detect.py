"""ArUco marker detection with the config's dictionary, corner refinement and lens model.

Corners come out in ArUco's order — the marker's own top-left, top-right, bottom-right,
bottom-left — in *undistorted* pixel coordinates when intrinsics are given (``cv2.undistortPoints``
with ``P = K``), so the calibration and the fusion work with an ideal pinhole camera.

Contour bias: ``CORNER_REFINE_CONTOUR`` fits each edge to the centres of the marker's boundary
pixels, which lie on average half a pixel *inside* the true edge (where the intensity crosses the
threshold, between the last dark and the first light pixel). So every edge line is moved outward
by ``edge_bias_px`` and the corners re-intersected. On gamma-encoded, blurred frames the offset
is not ½ px: it grows with blur and marker size (0.4–1.1 px measured), so the calibration
measures it on the reference markers (``fitting.estimate_edge_bias``) and stores it; 0.5 px
(``CONTOUR_EDGE_BIAS_PX``) is the default for calibration files without it. The centre and
heading are unaffected either way; the marker's apparent *size* is not, and the calibration's
depth estimate depends on it.

Blur: a blurred frame in linear light bleeds white cells into black ones, so a bit read near a
cell's border is read wrong. The detector reads only the middle 30 % of each cell
(``cell_margin`` 0.35 of a cell on each side), samples 10 px per cell, and keeps nested outlines
(the card's and the marker's) apart with a grouping distance of 0.05; the thresholding uses
OpenCV's windows 3, 13, 23 (a cap at 13 px lost 3 % at σ 1.5). Measured on the realistic sensor
model (design 11, 20 robots, 1280×960): 100 / 98.3 % found at σ = 1.0 / 1.5 px, against 78 / 34 %
with OpenCV's defaults, and the same corner error on sharp frames. ``vision.detector`` tunes them.

Speed: ArUco's cost is dominated by adaptive thresholding and contour extraction over the whole
frame, at every threshold window size. With ``coarse_scale < 1`` markers are *found* on a
downscaled copy (a quarter of the pixels at 0.5) and then *measured* at full resolution: each
marker is detected again inside a small full-resolution window around it, with the configured
corner refinement, so accuracy is that of a full-resolution detection at a fraction of the cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.camera_model import aruco_dictionary, camera_matrix
from nsblab.config.schema import ArucoTuning, Intrinsics, Vision

REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}
CONTOUR_EDGE_BIAS_PX = 0.5


@dataclass(frozen=True)
class MarkerDetection:
    """One marker seen in one image: its id and four corners (px, ArUco order), shape (4, 2)."""

    marker_id: int
    corners: np.ndarray


class MarkerDetector:
    """ArUco detection with the lab's dictionary and corner refinement.

    ``coarse_scale`` (0 < s ≤ 1): find markers at s× resolution, then measure each at full
    resolution (see the module docstring). ``intrinsics``: undistort the corners.
    ``edge_bias_px``: how far the contour refinement's edges lie inside the true ones (px; the
    calibration measures it, see ``fitting.estimate_edge_bias``); ignored for other refinements.
    """

    FINE_MARGIN = 0.6  # of the marker side, around each coarse detection

    def __init__(
        self,
        vision: Vision,
        intrinsics: Intrinsics | None = None,
        coarse_scale: float = 1.0,
        edge_bias_px: float = CONTOUR_EDGE_BIAS_PX,
    ) -> None:
        if not 0 < coarse_scale <= 1:
            raise ValueError(f"coarse_scale must be in (0, 1], got {coarse_scale}")
        self.dictionary = aruco_dictionary(vision.aruco_dictionary)
        self.coarse_scale = coarse_scale
        fine = detector_parameters(vision.detector, REFINEMENT[vision.corner_refinement])
        self._fine = cv2.aruco.ArucoDetector(self.dictionary, fine)
        coarse = detector_parameters(vision.detector, cv2.aruco.CORNER_REFINE_NONE)
        self._coarse = cv2.aruco.ArucoDetector(self.dictionary, coarse)  # only to find them
        self._window = cv2.aruco.ArucoDetector(self.dictionary, _window_parameters(fine))
        self.edge_bias_px = edge_bias_px if vision.corner_refinement == "contour" else 0.0
        self.intrinsics = intrinsics

    def detect(self, image: np.ndarray) -> list[MarkerDetection]:
        """Markers in a BGR or grey image; corners undistorted when intrinsics are set."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.coarse_scale < 1:
            found = self._detect_coarse_to_fine(gray)
        else:
            found = self._detect(self._fine, gray)
        if not found:
            return []
        ids = [i for i, _ in found]
        corners = np.stack([c for _, c in found])  # (n, 4, 2)
        if self.edge_bias_px:
            corners = offset_edges(corners, self.edge_bias_px)
        corners = self._undistort(corners)
        return [MarkerDetection(i, c) for i, c in zip(ids, corners, strict=True)]

    @staticmethod
    def _detect(
        detector: cv2.aruco.ArucoDetector, gray: np.ndarray
    ) -> list[tuple[int, np.ndarray]]:
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None:
            return []
        pairs = zip(ids.ravel(), corners, strict=True)
        return [(int(i), c.reshape(4, 2).astype(float)) for i, c in pairs]

    def _detect_coarse_to_fine(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Quads found at coarse scale — decoded or not: a marker too small to decode there is
        still a quad — each detected again in its full-resolution window."""
        s = self.coarse_scale
        small = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        corners, _, rejected = self._coarse.detectMarkers(small)
        out: dict[int, list[np.ndarray]] = {}
        height, width = gray.shape
        for quad in [*corners, *rejected]:
            # Pixel centres: x_full + 0.5 = (x_small + 0.5) / s.
            q = (quad.reshape(4, 2).astype(float) + 0.5) / s - 0.5
            side = float(np.linalg.norm(q[0] - q[2])) / np.sqrt(2)
            lo = np.floor(q.min(axis=0) - self.FINE_MARGIN * side).astype(int)
            hi = np.ceil(q.max(axis=0) + self.FINE_MARGIN * side).astype(int)
            x0, y0 = max(lo[0], 0), max(lo[1], 0)
            x1, y1 = min(hi[0], width), min(hi[1], height)
            for marker_id, c in self._detect(self._window, gray[y0:y1, x0:x1]):
                c = c + np.array([x0, y0])
                same = out.setdefault(marker_id, [])
                if all(np.abs(c - o).max() > 1.0 for o in same):  # windows may overlap
                    same.append(c)
        return [(i, c) for i, cs in out.items() for c in cs]

    def _undistort(self, corners: np.ndarray) -> np.ndarray:
        return undistort(corners, self.intrinsics)


def undistort(corners: np.ndarray, intrinsics: Intrinsics | None) -> np.ndarray:
    """Points (..., 2) of the lens's image → those of the ideal pinhole camera K (P = K)."""
    if intrinsics is None or not np.any(intrinsics.dist) or corners.size == 0:
        return corners
    k, dist = camera_matrix(intrinsics)
    points = cv2.undistortPoints(corners.reshape(-1, 1, 2), k, dist, P=k)
    return points.reshape(corners.shape).astype(float)


_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])


def offset_edges(corners: np.ndarray, delta: float) -> np.ndarray:
    """Quads (..., 4, 2) with every edge line moved outward by ``delta`` px, corners re-intersected.

    Corner i joins edges i−1 and i; with their outward unit normals n₁, n₂ the new corner c'
    solves n₁·(c' − c) = n₂·(c' − c) = delta, i.e. by Cramer's rule
    c' − c = delta (n₂ᵧ − n₁ᵧ, n₁ₓ − n₂ₓ) / (n₁ₓ n₂ᵧ − n₁ᵧ n₂ₓ).
    """
    edges = corners[..., _NEXT, :] - corners
    normals = np.stack([edges[..., 1], -edges[..., 0]], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    x, y = corners[..., 0], corners[..., 1]
    area2 = np.sum(x * y[..., _NEXT] - x[..., _NEXT] * y, axis=-1)  # twice the signed area
    normals *= np.where(area2 < 0, -1.0, 1.0)[..., None, None]  # point them outward
    n1, n2 = normals[..., _PREV, :], normals
    det = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]
    ok = np.abs(det) > 1e-6  # parallel edges at a corner: a degenerate quad, left alone
    shift = np.stack([n2[..., 1] - n1[..., 1], n1[..., 0] - n2[..., 0]], axis=-1)
    return corners + np.where(ok[..., None], delta * shift / np.where(ok, det, 1.0)[..., None], 0)


def detector_parameters(tuning: ArucoTuning, refinement: int) -> cv2.aruco.DetectorParameters:
    """ArUco parameters with the lab's blur tuning (module docstring) and a corner refinement."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refinement
    params.minGroupDistance = tuning.group_distance
    params.perspectiveRemoveIgnoredMarginPerCell = tuning.cell_margin
    params.perspectiveRemovePixelPerCell = tuning.pixels_per_cell
    low, high, step = tuning.threshold_windows
    params.adaptiveThreshWinSizeMin = low
    params.adaptiveThreshWinSizeMax = high
    params.adaptiveThreshWinSizeStep = step
    return params


def _window_parameters(fine: cv2.aruco.DetectorParameters) -> cv2.aruco.DetectorParameters:
    """Parameters for a small window holding one marker: it fills much of the window."""
    params = cv2.aruco.DetectorParameters()
    for name in (
        "cornerRefinementMethod",
        "minGroupDistance",
        "perspectiveRemoveIgnoredMarginPerCell",
        "perspectiveRemovePixelPerCell",
        "adaptiveThreshWinSizeMin",
        "adaptiveThreshWinSizeMax",
        "adaptiveThreshWinSizeStep",
    ):
        setattr(params, name, getattr(fine, name))
    params.minMarkerPerimeterRate = 0.2
    params.maxMarkerPerimeterRate = 4.0
    return params
