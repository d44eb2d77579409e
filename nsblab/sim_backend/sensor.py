"""The virtual camera's sensor and encoder: linear light in, the bytes a real camera sends out.

Model (``SensorModel`` in the lab file), per pixel of a frame of linear light L ∈ [0, 1]:

    mosaic      each pixel keeps one channel of its colour filter (RGGB, BGGR, GRBG, GBRG)
    noise       e = L·fw electrons; shot noise √e and read noise r (e⁻, Gaussian), so in
                linear units L' = L + n·√(L/fw + (r/fw)²), n ~ N(0, 1)
    gamma       v = round(255·clip(L', 0, 1)^(1/γ)), 8 bits
    demosaic    bilinear (or edge-aware) Bayer → BGR, OpenCV's
    JPEG        at jpeg_quality (0: none)

For speed the noise comes from one precomputed standard-normal field, read at an offset drawn
from (seed, t) per frame (so a frame is a function of the seed and its stamp), and the gamma and
quantisation are one look-up table over a 16-bit quantised linear value.
"""

from __future__ import annotations

import cv2
import numpy as np

from nsblab.config.schema import SensorModel

# BGR channel under each cell of the 2×2 pattern, in the order (0,0), (0,1), (1,0), (1,1).
_CHANNEL = {"B": 0, "G": 1, "R": 2}
# OpenCV names a Bayer pattern by the second row's second and third pixels: RGGB is its "BG".
_DEMOSAIC = {
    ("RGGB", "bilinear"): cv2.COLOR_BayerBG2BGR,
    ("BGGR", "bilinear"): cv2.COLOR_BayerRG2BGR,
    ("GRBG", "bilinear"): cv2.COLOR_BayerGB2BGR,
    ("GBRG", "bilinear"): cv2.COLOR_BayerGR2BGR,
    ("RGGB", "edge_aware"): cv2.COLOR_BayerBG2BGR_EA,
    ("BGGR", "edge_aware"): cv2.COLOR_BayerRG2BGR_EA,
    ("GRBG", "edge_aware"): cv2.COLOR_BayerGB2BGR_EA,
    ("GBRG", "edge_aware"): cv2.COLOR_BayerGR2BGR_EA,
}
NOISE_MARGIN = 64  # the noise field is this much larger than the frame: room for the offsets
LEVELS = 65535  # quantisation of linear light before the gamma table


class SensorStage:
    """A camera's sensor for frames of ``shape`` (height, width); see the module docstring."""

    def __init__(self, model: SensorModel, shape: tuple[int, int], seed: list[int]) -> None:
        self.model = model
        self.height, self.width = shape
        self._seed = list(seed)
        self._linear = ((np.arange(256) / 255.0) ** model.gamma).astype(np.float32)
        encode = np.round(255.0 * (np.arange(LEVELS + 1) / LEVELS) ** (1.0 / model.gamma))
        self._encode = encode.astype(np.uint8)
        self._read_var = (model.read_noise_e / model.full_well_e) ** 2
        self._noise = self._noise_field()

    @property
    def mosaiced(self) -> bool:
        return self.model.bayer != "none"

    def to_linear(self, bgr: np.ndarray) -> np.ndarray:
        """Display values (uint8) → linear light (float32, 0…1), the inverse of the gamma."""
        return cv2.LUT(bgr, self._linear)

    def mosaic(self, linear_bgr: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
        """The colour filter's channel of each pixel of a region whose top-left is (x0, y0).

        HxW float32; without a Bayer filter the region itself (HxWx3).
        """
        if not self.mosaiced:
            return linear_bgr
        h, w = linear_bgr.shape[:2]
        out = np.empty((h, w), np.float32)
        for cell, letter in enumerate(self.model.bayer):
            dy, dx = (cell // 2 - y0) % 2, (cell % 2 - x0) % 2
            out[dy::2, dx::2] = linear_bgr[dy::2, dx::2, _CHANNEL[letter]]
        return out

    def develop(self, mosaic: np.ndarray, t: float) -> np.ndarray:
        """A whole frame's linear mosaic → noisy, gamma-encoded, demosaiced uint8 BGR."""
        noisy = self._add_noise(mosaic, t)
        np.clip(noisy, 0.0, 1.0, out=noisy)
        np.multiply(noisy, LEVELS, out=noisy)
        np.add(noisy, 0.5, out=noisy)
        values = self._encode[noisy.astype(np.uint16)]
        if not self.mosaiced:
            return values
        return cv2.cvtColor(values, _DEMOSAIC[(self.model.bayer, self.model.demosaic)])

    def capture(self, linear_bgr: np.ndarray, t: float) -> np.ndarray:
        """A whole frame of linear light → what the sensor reads out (before JPEG)."""
        return self.develop(self.mosaic(linear_bgr), t)

    def encode(self, bgr: np.ndarray) -> bytes | None:
        """The frame as the camera's JPEG at jpeg_quality; None if it does not compress."""
        if self.model.jpeg_quality == 0:
            return None
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.model.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return data.tobytes()

    def round_trip(self, bgr: np.ndarray) -> np.ndarray:
        """The frame as a receiver decodes it from the camera's JPEG (itself if uncompressed)."""
        data = self.encode(bgr)
        if data is None:
            return bgr
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)

    def _noise_field(self) -> np.ndarray:
        rng = np.random.default_rng([*self._seed, 1])
        shape = (self.height + NOISE_MARGIN, self.width + NOISE_MARGIN)
        return rng.standard_normal(shape if self.mosaiced else (*shape, 3), dtype=np.float32)

    def _add_noise(self, mosaic: np.ndarray, t: float) -> np.ndarray:
        """L + n·√(L/fw + (r/fw)²), with n a window of the noise field at an offset from t."""
        rng = np.random.default_rng([*self._seed, round(abs(t) * 1000000.0) % (1 << 62)])
        dy, dx = rng.integers(0, NOISE_MARGIN, 2)
        h, w = mosaic.shape[:2]
        std = np.multiply(mosaic, 1.0 / self.model.full_well_e)
        np.maximum(std, 0.0, out=std)
        np.add(std, self._read_var, out=std)
        np.sqrt(std, out=std)
        np.multiply(std, self._noise[dy : dy + h, dx : dx + w], out=std)
        np.add(std, mosaic, out=std)
        return std
