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
quantisation are one look-up table over a 16-bit quantised linear value. A renderer that redraws
only parts of a frame reads out its static scene once with STATIC_READOUTS noise offsets
(``prepare_static``); a frame is then one of those, chosen by (seed, t), with only the redrawn
boxes read out anew (``develop_over_static``): the background's noise repeats among a few
realisations, which costs nothing a localizer could notice.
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
STATIC_READOUTS = 8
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
        self._static: list[tuple[tuple[int, int], np.ndarray]] = []  # (noise offset, read-out)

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
        return self._demosaic(self._read_out(mosaic, self._noise_offset(t)))

    def prepare_static(self, mosaic: np.ndarray) -> None:
        """Read out a frame's static scene at STATIC_READOUTS noise offsets, once."""
        rng = np.random.default_rng([*self._seed, 2])
        offsets = rng.integers(0, NOISE_MARGIN, (STATIC_READOUTS, 2))
        self._static = [
            ((int(dy), int(dx)), self._read_out(mosaic, (dy, dx))) for dy, dx in offsets
        ]

    def develop_over_static(
        self, mosaic: np.ndarray, boxes: list[tuple[int, int, int, int]], t: float
    ) -> np.ndarray:
        """Like ``develop``, reading out only the boxes (x0, y0, x1, y1) of ``mosaic`` that
        differ from the static scene, over one of its read-outs chosen by (seed, t)."""
        pick = np.random.default_rng([*self._seed, 3, _time_key(t)]).integers(len(self._static))
        (dy, dx), static = self._static[pick]
        values = static.copy()
        for x0, y0, x1, y1 in boxes:
            values[y0:y1, x0:x1] = self._read_out(mosaic[y0:y1, x0:x1], (dy + y0, dx + x0))
        return self._demosaic(values)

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

    def _noise_offset(self, t: float) -> tuple[int, int]:
        dy, dx = np.random.default_rng([*self._seed, _time_key(t)]).integers(0, NOISE_MARGIN, 2)
        return int(dy), int(dx)

    def _read_out(self, mosaic: np.ndarray, offset: tuple[int, int]) -> np.ndarray:
        """Linear mosaic → noisy, gamma-encoded uint8 values (noise field read at offset)."""
        noisy = self._add_noise(mosaic, offset)
        np.clip(noisy, 0.0, 1.0, out=noisy)
        np.multiply(noisy, LEVELS, out=noisy)
        np.add(noisy, 0.5, out=noisy)
        return self._encode[noisy.astype(np.uint16)]

    def _demosaic(self, values: np.ndarray) -> np.ndarray:
        if not self.mosaiced:
            return values
        return cv2.cvtColor(values, _DEMOSAIC[(self.model.bayer, self.model.demosaic)])

    def _add_noise(self, mosaic: np.ndarray, offset: tuple[int, int]) -> np.ndarray:
        """L + n·√(L/fw + (r/fw)²), with n the noise field's window at offset (dy, dx)."""
        dy, dx = offset
        h, w = mosaic.shape[:2]
        std = np.multiply(mosaic, 1.0 / self.model.full_well_e)
        np.maximum(std, 0.0, out=std)
        np.add(std, self._read_var, out=std)
        np.sqrt(std, out=std)
        np.multiply(std, self._noise[dy : dy + h, dx : dx + w], out=std)
        np.add(std, mosaic, out=std)
        return std


def _time_key(t: float) -> int:
    """A frame's stamp as an integer seed (µs)."""
    return round(abs(t) * 1000000.0) % (1 << 62)
