"""The target: the largest yellow blob within the configured area bounds.

Pixels are yellow when their HSV value lies inside ``vision.target_hsv`` (OpenCV's H in 0..179).
To stay fast at 1280×960, candidates are found on a subsampled copy (every k-th pixel, k ≤ 4 and
small enough that a blob of the minimum area still covers a few samples) and only their windows
are thresholded and measured at full resolution. The blob's area (px, full resolution) must lie in
``[target_min_area_px, target_max_area_px]``; the largest such blob is the target.

Centre on the floor, without perspective bias: the moments of a filled ellipse give its centre μ
and covariance Σ exactly (Σ = ¼ R diag(a², b²) Rᵀ), hence its conic
    Q = [[A, −Aμ], [−μᵀA, μᵀAμ − 1]],  A = (4Σ)⁻¹,
the image of the disc's circular rim. With G the plane→image homography at the disc's height the
rim on that plane is the conic Gᵀ Q G, whose centre is the disc's centre. (The image centroid
itself is not the image of the disc centre under perspective; the difference reaches ~0.5 mm
here.)

Through a lens: the moments of the *distorted* mask are not those of the pinhole image the
calibration's homographies expect (5–30 mm off with k1 = −0.045…−0.12). With intrinsics that
distort, the blob's outer contour is undistorted (``cv2.undistortPoints``, P = K, as the marker
corners) and the moments are those of that polygon. Its points sit ½ px inside the region on
every side, so the ellipse is a little small but its centre stays put (0.3–0.5 mm measured).

A blob that touches the image border is cut off; it is reported as such so the fusion
prefers a camera that sees it whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nsblab.camera_model import camera_matrix
from nsblab.config.schema import Intrinsics, Vision
from nsblab.vision.frames import ArrayFrame, Box, FrameImage

MAX_SUBSAMPLE = 4


@dataclass(frozen=True)
class Blob:
    """A yellow blob: centroid (px), area (px²), second central moments (px²), border contact."""

    centroid: np.ndarray  # (2,)
    area_px: float
    covariance: np.ndarray  # (2, 2)
    touches_border: bool

    def conic(self) -> np.ndarray | None:
        """The 3×3 conic of the ellipse with these moments, or None if degenerate."""
        try:
            a = np.linalg.inv(4.0 * self.covariance)
        except np.linalg.LinAlgError:
            return None
        mu = self.centroid
        am = a @ mu
        return np.block([[a, -am[:, None]], [-am[None, :], np.array([[mu @ am - 1.0]])]])


class BlobDetector:
    """Finds the largest target-coloured blob within the area bounds in a BGR image; with
    ``intrinsics`` that distort, its moments are those of the undistorted outline."""

    def __init__(self, vision: Vision, intrinsics: Intrinsics | None = None) -> None:
        self.lower = np.array(vision.target_hsv.lower, dtype=np.uint8)
        self.upper = np.array(vision.target_hsv.upper, dtype=np.uint8)
        self.min_area = float(vision.target_min_area_px)
        self.max_area = float(vision.target_max_area_px)
        # A disc of the minimum area has diameter ≈ √area; k ≤ diameter/2 keeps ≥ 3 samples in it.
        self.step = max(1, min(MAX_SUBSAMPLE, int(np.sqrt(self.min_area) / 2)))
        self._k, self._dist = camera_matrix(intrinsics) if intrinsics else (None, None)
        if self._dist is not None and not np.any(self._dist):
            self._k = self._dist = None  # a pinhole lens: the mask's moments are exact

    def mask(self, bgr: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        return cv2.inRange(hsv, self.lower, self.upper)

    def detect(self, image: np.ndarray | FrameImage) -> Blob | None:
        """The largest target-coloured blob within the area bounds in a whole image (frame)."""
        frame = image if isinstance(image, FrameImage) else ArrayFrame(image)
        k = frame.reduction(self.step)
        small = frame.reduced(k, colour=True)  # every k-th pixel, or a k× smaller decode
        if small is None:
            return None  # a grey image has no colour to find
        # Outer contours are much cheaper than labelling the whole mask; each candidate's
        # bounding box (in full-resolution px) bounds its area from above.
        contours, _ = cv2.findContours(self.mask(small), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        boxes = [cv2.boundingRect(c) for c in contours]
        area = [(w + 1) * (h + 1) * k * k for _, _, w, h in boxes]
        order = sorted(
            (i for i in range(len(boxes)) if area[i] >= 0.5 * self.min_area),
            key=lambda i: -area[i],
        )
        best: Blob | None = None
        for i in order:
            if best is not None and area[i] < best.area_px:
                break  # cannot beat the best measured already
            x, y, w, h = boxes[i]
            pad = 2 * k  # the candidate's box (subsampled px), padded, at full resolution
            box = (x * k - pad, y * k - pad, (x + w) * k + pad, (y + h) * k + pad)
            blob = self._measure(frame, box)
            if blob is not None and (best is None or blob.area_px > best.area_px):
                best = blob
        return best

    def detect_in(self, frame: FrameImage, box: Box) -> Blob | None:
        """The largest blob inside a full-resolution window (px), None if there is none or the
        window cuts a target-coloured region (it was placed wrong: search the whole frame)."""
        x0, y0, x1, y1 = frame.clip(box)
        window = frame.colour((x0, y0, x1, y1))
        if window is None or window.size == 0:
            return None
        mask = self.mask(window)
        inner = (x0 > 0, y0 > 0, x1 < frame.width, y1 < frame.height)
        edges = (mask[:, 0], mask[0], mask[:, -1], mask[-1])
        if any(cut and edge.any() for cut, edge in zip(inner, edges, strict=True)):
            return None
        return self._largest(mask, (x0, y0), frame.size)

    def _measure(self, frame: FrameImage, box: Box) -> Blob | None:
        """The full-resolution blob inside a window (px)."""
        x0, y0, x1, y1 = frame.clip(box)
        return self._largest(self.mask(frame.colour((x0, y0, x1, y1))), (x0, y0), frame.size)

    def _largest(
        self, mask: np.ndarray, offset: tuple[int, int], size: tuple[int, int]
    ) -> Blob | None:
        _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
        ok = np.flatnonzero((areas >= self.min_area) & (areas <= self.max_area))
        if ok.size == 0:
            return None
        k = int(ok[np.argmax(areas[ok])]) + 1
        x, y, w, h = (int(v) for v in stats[k, :4])
        component = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
        origin = np.array([x + offset[0], y + offset[1]], dtype=float)
        if self._k is None:
            m = cv2.moments(component, binaryImage=True)
            shift = origin
        else:
            m = self._undistorted_moments(component, origin)
            shift = np.zeros(2)
        if m["m00"] <= 0:
            return None
        centroid = np.array([m["m10"], m["m01"]]) / m["m00"] + shift
        cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"]
        gx, gy = x + offset[0], y + offset[1]
        border = gx <= 0 or gy <= 0 or gx + w >= size[0] or gy + h >= size[1]
        return Blob(centroid, float(m["m00"]), cov, bool(border))

    def _undistorted_moments(self, component: np.ndarray, origin: np.ndarray) -> dict:
        """Moments of the component's outer contour (image px from ``origin``), undistorted."""
        contours, _ = cv2.findContours(component, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return {"m00": 0.0}
        outline = max(contours, key=len).reshape(-1, 1, 2).astype(np.float64) + origin
        ideal = cv2.undistortPoints(outline, self._k, self._dist, P=self._k)
        return cv2.moments(ideal.reshape(-1, 2).astype(np.float32))


def disc_centre(
    blob: Blob, image_to_plane: np.ndarray, plane_to_image: np.ndarray | None = None
) -> np.ndarray:
    """The disc's centre (m) on its plane, from the blob's conic mapped through the homography.

    ``image_to_plane`` is H (image → plane); the plane→image map is G = H⁻¹, and the rim on the
    plane is the conic Gᵀ Q G = [[A', b'], [b'ᵀ, c']], centred at −A'⁻¹ b'. Falls back to mapping
    the centroid when the conic is degenerate (a sliver of a blob). ``plane_to_image``: G, when
    the caller has it (one inversion less per blob).
    """
    q = blob.conic()
    if q is not None:
        g = np.linalg.inv(image_to_plane) if plane_to_image is None else plane_to_image
        qp = g.T @ q @ g
        a, b = qp[:2, :2], qp[:2, 2]
        if abs(np.linalg.det(a)) > 0:
            centre = -np.linalg.solve(a, b)
            if np.all(np.isfinite(centre)):
                return centre
    p = image_to_plane @ np.array([blob.centroid[0], blob.centroid[1], 1.0])
    return p[:2] / p[2]
