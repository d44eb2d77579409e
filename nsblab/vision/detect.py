"""ArUco marker detection with the config's dictionary, corner refinement and lens model.

Corners come out in ArUco's order — the marker's own top-left, top-right, bottom-right,
bottom-left — in *undistorted* pixel coordinates when intrinsics are given (``cv2.undistortPoints``
with ``P = K``), so the calibration and the fusion work with an ideal pinhole camera.

Corner refinement (``vision.corner_refinement``): the default, ``edges``, takes ArUco's quad
unrefined and fits a line to each edge from linear-light profiles across it
(``edges.refine_edges``): per-edge noise 0.06–0.11 px on the sensor model, against 0.26–0.43 px
for ``contour`` (``CORNER_REFINE_CONTOUR``), which fits each edge to the centres of the marker's
boundary pixels. Calibration rms 0.07–0.14 px at σ 0.4–1.5 px (contour: 0.32–0.57 px), robot
position p99 0.1–0.2 mm (contour: 0.26–0.65 mm), heading p99 ≤ 0.35° (contour: 0.5–1.1°).

Edge bias: a refinement's edges may lie off the true ones by a constant δ (px, + inward). The
contour's lie about half a pixel inside (the boundary pixels' centres are between the last dark
and the first light pixel), more with blur on gamma-encoded frames (0.4–1.1 px); the edges
refinement's are unbiased in principle, but the sensor's demosaic after the gamma moves them out
by 0.1–0.2 px. So the calibration measures δ on the reference markers of known size
(``fitting.estimate_edge_bias``) and stores it with the refinement it measured; every edge line
is moved outward by ``edge_bias_px`` and the corners re-intersected. Without a measurement (or
one made with another refinement) ``DEFAULT_EDGE_BIAS_PX`` applies. The centre and heading are
unaffected either way; the marker's apparent *size* is not, and the calibration's depth estimate
depends on it.

Blur: a blurred frame in linear light bleeds white cells into black ones, so a bit read near a
cell's border is read wrong. The detector reads only the middle 30 % of each cell
(``cell_margin`` 0.35 of a cell on each side), samples 10 px per cell, and keeps nested outlines
(the card's and the marker's) apart with a grouping distance of 0.05; the thresholding uses
OpenCV's windows 3, 13, 23 (a cap at 13 px lost 3 % at σ 1.5). Measured on the realistic sensor
model (design 11, 20 robots, 1280×960): 100 / 98.3 % found at σ = 1.0 / 1.5 px, against 78 / 34 %
with OpenCV's defaults, and the same corner error on sharp frames. ``vision.detector`` tunes them.
The narrow reading loses a lone white cell that blur and motion have dimmed below the threshold
at its middle (seen at σ 0.9 on a robot driving at 15 cm/s): a quad that does not decode is
read a second time over a wider part of each cell (``LOOSE_CELL_MARGIN``; ``decode``), which
costs ≈ 30 µs for each candidate that failed (at full resolution, only those of a marker's
size: ``marker_sides_px``, which the localizer takes from the calibration).

Speed: ArUco's cost is dominated by adaptive thresholding and contour extraction over the whole
frame, at every threshold window size. With ``coarse_scale < 1`` markers are *found* on a
downscaled copy (a quarter of the pixels at 0.5) and then *measured* at full resolution: each
marker is detected again inside a small full-resolution window around it, with the configured
corner refinement, so accuracy is that of a full-resolution detection at a fraction of the cost.
The edges refinement costs mostly a fixed numpy overhead per call, which two threads cannot
share (the GIL): the localizer finds the markers of all cameras concurrently (``find``) and
refines them in one call (``detect_all``): 0.7 ms per pair of frames, +0.4–0.5 ms of CPU per
frame against ``contour``; per 640×480 pair 5.9–6.1 ms against 5.3–5.5 ms (``bench/vision.py``
on a shared 2-core machine), per 1280×960 pair 9.5–10.5 ms against 8.3–8.5 ms.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.camera_model import aruco_dictionary, camera_matrix
from nsblab.config.schema import ArucoTuning, Intrinsics, Vision
from nsblab.vision.decode import decode_quad
from nsblab.vision.edges import linear_lut, refine_images
from nsblab.vision.frames import ArrayFrame, Box, FrameImage

REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "edges": cv2.aruco.CORNER_REFINE_NONE,  # ArUco's quad, then ``edges.refine_edges``
}
CONTOUR_EDGE_BIAS_PX = 0.5
LOOSE_CELL_MARGIN = 0.2  # the second reading of a quad that did not decode (module docstring)
# The refinements whose edge offset the calibration measures, and the offset assumed unmeasured.
DEFAULT_EDGE_BIAS_PX = {"contour": CONTOUR_EDGE_BIAS_PX, "edges": 0.0}


@dataclass(frozen=True)
class MarkerDetection:
    """One marker seen in one image: its id and four corners (px, ArUco order), shape (4, 2)."""

    marker_id: int
    corners: np.ndarray


@dataclass(frozen=True)
class QuadsFound:
    """Markers found in one image, before the corner refinement: the grey image, the ids and
    ArUco's quads (n, 4, 2) px."""

    gray: np.ndarray
    ids: list[int]
    quads: np.ndarray


class MarkerDetector:
    """ArUco detection with the lab's dictionary and corner refinement.

    ``coarse_scale`` (0 < s ≤ 1): find markers at s× resolution, then measure each at full
    resolution (see the module docstring). ``intrinsics``: undistort the corners.
    ``edge_bias_px``: how far the contour or edges refinement's edges lie inside the true ones
    (px; the calibration measures it, see ``fitting.estimate_edge_bias``; default
    ``DEFAULT_EDGE_BIAS_PX``); ignored for other refinements. ``marker_sides_px``: the
    smallest and largest marker side expected in the image (px); a full-resolution pass reads
    again the quads of about that size that did not decode (the coarse pass reads every one).
    """

    RETRY_SIDES = (0.75, 1.33)  # of the expected marker sides: the quads read a second time

    FINE_MARGIN = 0.6  # of the marker side, around each coarse detection

    def __init__(
        self,
        vision: Vision,
        intrinsics: Intrinsics | None = None,
        coarse_scale: float = 1.0,
        edge_bias_px: float | None = None,
        marker_sides_px: tuple[float, float] | None = None,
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
        quick = _quick_parameters(fine)
        self._quick = None  # a marker under two quick windows: its quads move (640×480 p99)
        self._strip = None  # … and for border strips: the perimeter rates of a whole frame's
        if marker_sides_px and marker_sides_px[0] >= 2 * quick.adaptiveThreshWinSizeMin:
            self._quick = cv2.aruco.ArucoDetector(self.dictionary, quick)
            quick.minMarkerPerimeterRate = fine.minMarkerPerimeterRate
            quick.maxMarkerPerimeterRate = fine.maxMarkerPerimeterRate
            self._strip = cv2.aruco.ArucoDetector(self.dictionary, quick)
        self._loose_margin = min(LOOSE_CELL_MARGIN, vision.detector.cell_margin)
        self.marker_sides_px = marker_sides_px
        default = DEFAULT_EDGE_BIAS_PX.get(vision.corner_refinement)
        if default is None:  # not a refinement with a measured bias
            self.edge_bias_px = 0.0
        else:
            self.edge_bias_px = default if edge_bias_px is None else edge_bias_px
        self._cells = self.dictionary.markerSize + 2
        self._lut = linear_lut(vision.edge_gamma) if vision.corner_refinement == "edges" else None
        self.intrinsics = intrinsics

    def detect(self, image: np.ndarray | FrameImage) -> list[MarkerDetection]:
        """Markers in a BGR or grey image; corners undistorted when intrinsics are set."""
        return detect_all([self], [self.find(image)])[0]

    def find(self, image: np.ndarray | FrameImage) -> QuadsFound:
        """ArUco's markers in a whole BGR or grey image (or frame), before the corner
        refinement; ``QuadsFound.gray`` holds every window they were measured in."""
        frame = image if isinstance(image, FrameImage) else ArrayFrame(image)
        if self.coarse_scale < 1:
            found = self._detect_coarse_to_fine(frame)
        else:
            found = self._detect_full(frame.grey())
        return self._quads(frame, found)

    def find_in_windows(
        self, frame: FrameImage, windows: Mapping[int, Box], border_px: float = 0.0
    ) -> QuadsFound:
        """Each marker id searched in its own full-resolution window (px) only, with the
        windows' detector of the coarse-to-fine search; and with ``border_px``, any marker in
        the frame's strips that wide along its edges (where a robot comes into view)."""
        out: dict[int, list[np.ndarray]] = {}
        for marker_id, box in windows.items():
            found: dict[int, list[np.ndarray]] = {}
            self._detect_window(frame, box, found, marker_id)
            for corners in found.get(marker_id, ()):
                _add_new(out, marker_id, corners)
        if border_px > 0:
            self._detect_border(frame, border_px, out)
        return self._quads(frame, [(i, c) for i, cs in out.items() for c in cs])

    def _detect_border(
        self, frame: FrameImage, border_px: float, out: dict[int, list[np.ndarray]]
    ) -> None:
        """Markers in the four strips ``border_px`` wide along the frame's edges, each strip
        searched as the whole frame is: its part of the coarse reduction (the same decode),
        then each quad in a full-resolution window. The side strips span the full height, so a
        card that came in at a corner lies whole in one strip."""
        w, h, b = frame.width, frame.height, int(np.ceil(border_px))
        strips = ((0, 0, w, b), (0, h - b, w, h), (0, 0, b, h), (w - b, 0, w, h))
        if self.coarse_scale >= 1:
            for box in strips:
                x0, y0, x1, y1 = frame.clip(box)
                if x1 - x0 >= 8 and y1 - y0 >= 8:
                    self._detect_strip(frame, (x0, y0, x1, y1), out)
            return
        small = frame.reduced(round(1 / self.coarse_scale))
        s = small.shape[1] / frame.width  # the scale the frame was reduced by
        for box in strips:
            x0, y0, x1, y1 = (int(v) for v in np.clip(np.round(np.array(box) * s), 0, None))
            part = small[y0:y1, x0:x1]
            if part.shape[0] >= 8 and part.shape[1] >= 8:
                # the part's pixel (0, 0) is the reduction's (x0, y0): full px (x0 / s, y0 / s)
                self._fine_windows(
                    frame, self._detect(self._coarse, part), s, np.array([x0, y0]) / s, out
                )

    def _detect_strip(self, frame: FrameImage, box: Box, out: dict[int, list[np.ndarray]]) -> None:
        """A border strip at full resolution: one threshold pass (``_quick``) where the markers
        are big enough for it, each quad of a marker's size that did not decode then detected
        in its own window with every threshold; all of the tuning's (``_detect_full``) else."""
        gray = frame.grey(box)
        origin = np.array(box[:2], dtype=float)
        if self._strip is None or self.marker_sides_px is None:
            for marker_id, c in self._detect_full(gray):
                _add_new(out, marker_id, c + origin)
            return
        decoded, rejected = self._detect(self._strip, gray)
        for marker_id, c in decoded:
            _add_new(out, marker_id, c + origin)
        lo, hi = self.marker_sides_px
        low, high = self.RETRY_SIDES
        sized = [q + origin for q in rejected if low * lo <= _side(q) <= high * hi]
        unread = [q for q in sized if not _overlaps_any(q, out)]
        self._fine_windows(frame, ([], unread), 1.0, np.zeros(2), out)

    @staticmethod
    def _quads(frame: FrameImage, found: list[tuple[int, np.ndarray]]) -> QuadsFound:
        quads = np.stack([c for _, c in found]) if found else np.zeros((0, 4, 2))
        return QuadsFound(frame.canvas, [i for i, _ in found], quads)

    def finish(self, found: QuadsFound, corners: np.ndarray) -> list[MarkerDetection]:
        """The found markers with their refined corners (n, 4, 2): edge bias, undistortion."""
        if not found.ids:
            return []
        if self.edge_bias_px:
            corners = offset_edges(corners, self.edge_bias_px)
        corners = self._undistort(corners)
        return [MarkerDetection(i, c) for i, c in zip(found.ids, corners, strict=True)]

    @staticmethod
    def _detect(
        detector: cv2.aruco.ArucoDetector, gray: np.ndarray
    ) -> tuple[list[tuple[int, np.ndarray]], list[np.ndarray]]:
        """Decoded markers (id, corners (4, 2)) and the quads that did not decode."""
        corners, ids, rejected = detector.detectMarkers(gray)
        decoded = []
        if ids is not None:
            pairs = zip(ids.ravel(), corners, strict=True)
            decoded = [(int(i), c.reshape(4, 2).astype(float)) for i, c in pairs]
        return decoded, [q.reshape(4, 2).astype(float) for q in rejected]

    def _detect_full(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Markers at full resolution; the undecoded quads of a marker's size read again."""
        decoded, rejected = self._detect(self._fine, gray)
        if self.marker_sides_px is None:
            return decoded
        lo, hi = self.marker_sides_px
        low, high = self.RETRY_SIDES
        out: dict[int, list[np.ndarray]] = {}
        for marker_id, c in decoded:
            out.setdefault(marker_id, []).append(c)
        sized = [q for q in rejected if low * lo <= _side(q) <= high * hi]
        self._read_again(gray, sized, out)
        return [(i, c) for i, cs in out.items() for c in cs]

    def _detect_coarse_to_fine(self, frame: FrameImage) -> list[tuple[int, np.ndarray]]:
        """Quads found at coarse scale — decoded or not: a marker too small to decode there is
        still a quad — each detected again in its full-resolution window (and read again there
        when it does not decode)."""
        s = self.coarse_scale
        small = frame.reduced(round(1 / s))
        s = small.shape[1] / frame.width  # the scale the frame was reduced by
        out: dict[int, list[np.ndarray]] = {}
        self._fine_windows(frame, self._detect(self._coarse, small), s, np.zeros(2), out)
        return [(i, c) for i, cs in out.items() for c in cs]

    def _fine_windows(
        self,
        frame: FrameImage,
        coarse: tuple[list[tuple[int, np.ndarray]], list[np.ndarray]],
        scale: float | np.ndarray,
        origin: np.ndarray,
        out: dict[int, list[np.ndarray]],
    ) -> None:
        """Every quad of a coarse pass (decoded or not) over a part of the frame reduced by
        ``scale`` from ``origin`` (px) detected again in its full-resolution window."""
        corners, rejected = coarse
        for quad in [c for _, c in corners] + rejected:
            # pixel centres: x_full + 0.5 = (x_small + 0.5) / s
            q = (quad + 0.5) / scale - 0.5 + origin
            side = _side(q)
            lo = np.floor(q.min(axis=0) - self.FINE_MARGIN * side).astype(int)
            hi = np.ceil(q.max(axis=0) + self.FINE_MARGIN * side).astype(int)
            self._detect_window(frame, (lo[0], lo[1], hi[0], hi[1]), out)

    def _detect_window(
        self,
        frame: FrameImage,
        box: Box,
        out: dict[int, list[np.ndarray]],
        wanted: int | None = None,
    ) -> None:
        """The markers in one full-resolution window (px, clipped to the frame) added to
        ``out``; its undecoded quads read again when none decodes. One threshold pass first
        (``_quick_parameters``, for markers large enough), all of the tuning's when it does not
        decode ``wanted`` (any marker when None): the same markers for half the cost."""
        x0, y0, x1, y1 = frame.clip(box)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return
        gray = frame.grey((x0, y0, x1, y1))
        decoded, undecoded = self._detect(self._quick, gray) if self._quick else ([], [])
        if not any(wanted in (None, i) for i, _ in decoded):
            decoded, undecoded = self._detect(self._window, gray)
        origin = np.array([x0, y0])
        for marker_id, c in decoded:
            _add_new(out, marker_id, c + origin)
        if not decoded:
            self._read_again(frame.canvas, [u + origin for u in undecoded], out)

    def _read_again(
        self, gray: np.ndarray, quads: list[np.ndarray], out: dict[int, list[np.ndarray]]
    ) -> None:
        """Read undecoded quads again over more of each cell (``decode.decode_quad``); a marker
        so read must be new ground: one overlapping a marker already found is a reading of the
        same square (or of its card's outline), not another marker."""
        for quad in quads:
            read = decode_quad(gray, quad, self.dictionary, self._loose_margin)
            if read is not None and not _overlaps_any(read[1], out):
                _add_new(out, *read)

    def _undistort(self, corners: np.ndarray) -> np.ndarray:
        return undistort(corners, self.intrinsics)


def _add_new(out: dict[int, list[np.ndarray]], marker_id: int, corners: np.ndarray) -> None:
    """Add a marker's corners unless the same id is already there (overlapping windows)."""
    same = out.setdefault(marker_id, [])
    if all(np.abs(corners - o).max() > 1.0 for o in same):
        same.append(corners)


def _overlaps_any(corners: np.ndarray, found: dict[int, list[np.ndarray]]) -> bool:
    """Whether a quad (4, 2) overlaps any found one: centres closer than their sides' sum / 2."""
    centre, side = corners.mean(axis=0), _side(corners)
    return any(
        np.linalg.norm(o.mean(axis=0) - centre) < (side + _side(o)) / 2
        for quads in found.values()
        for o in quads
    )


def _side(corners: np.ndarray) -> float:
    return float(np.linalg.norm(corners[0] - corners[2])) / np.sqrt(2)


def edge_bias(refinement: str, measured_with: str, measured_px: float) -> float:
    """The edge offset (px) to apply with ``refinement``: the calibration's, if it was measured
    with the same refinement, else the refinement's default (``DEFAULT_EDGE_BIAS_PX``)."""
    if refinement == measured_with:
        return measured_px
    return DEFAULT_EDGE_BIAS_PX.get(refinement, 0.0)


def detect_all(
    detectors: Sequence[MarkerDetector], found: Sequence[QuadsFound]
) -> list[list[MarkerDetection]]:
    """Each image's markers (``MarkerDetector.find``) refined and finished by its detector. The
    detectors share one vision config; the edges refinement runs on all images in one call, as
    its cost is mostly numpy's per-call overhead (two frames: about half that of two calls)."""
    quads = [f.quads for f in found]
    lut = detectors[0]._lut if detectors else None
    if lut is not None:
        quads = refine_images([f.gray for f in found], quads, detectors[0]._cells, lut)
    return [d.finish(f, q) for d, f, q in zip(detectors, found, quads, strict=True)]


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


def _quick_parameters(fine: cv2.aruco.DetectorParameters) -> cv2.aruco.DetectorParameters:
    """A window's parameters with one adaptive threshold, the middle of the tuning's windows:
    a marker that reads easily reads at it alone (466 of 466 windows of bench/vision.py's
    tracking at 1280×960, 0.13 against 0.30 ms a window); the others get every window. Used
    for markers of at least two such windows' side (at 640×480's 16 px the quads it finds
    moved the position p99 from 1.03 to 1.06 mm)."""
    params = _window_parameters(fine)
    low, high = params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax
    step = params.adaptiveThreshWinSizeStep
    middle = low + step * ((high - low) // step // 2)  # one of the tuning's own windows
    params.adaptiveThreshWinSizeMin = params.adaptiveThreshWinSizeMax = middle
    return params
