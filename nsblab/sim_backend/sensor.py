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
(``prepare_static``) and keeps them demosaiced; a frame is then one of those, chosen by (seed, t),
with only the redrawn boxes read out and demosaiced anew (``develop_over_static``, each box and
the DEMOSAIC_REACH px around it, whose demosaic reads the box's pixels; the edge-aware demosaic
is not local, so it demosaics the whole frame): the
background's noise repeats among a few realisations, which costs nothing a localizer could
notice.
"""

from __future__ import annotations

import cv2
import numpy as np

from nsblab import jpeg_tiles
from nsblab.config.schema import SensorModel
from nsblab.jpeg_tiles import TiledJpeg, splice_images, tile_box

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
DEMOSAIC_REACH = 2  # px around a pixel whose bilinear demosaic it changes (1, and a spare)
NOISE_MARGIN = 64  # the noise field is this much larger than the frame: room for the offsets
LEVELS = 65535  # quantisation of linear light before the gamma table
LINEAR_LEVELS = 65535  # 16-bit linear light of the renderer's supersampled canvases

Patch = tuple[int, int, np.ndarray]  # x0, y0 and the pixels of a box of a frame


class SensorStage:
    """A camera's sensor for frames of ``shape`` (height, width); see the module docstring."""

    def __init__(self, model: SensorModel, shape: tuple[int, int], seed: list[int]) -> None:
        self.model = model
        self.height, self.width = shape
        self._seed = list(seed)
        self._linear = ((np.arange(256) / 255.0) ** model.gamma).astype(np.float32)
        self._linear16 = np.round(LINEAR_LEVELS * (np.arange(256) / 255.0) ** model.gamma)
        self._linear16 = self._linear16.astype(np.uint16)
        encode = np.round(255.0 * (np.arange(LEVELS + 1) / LEVELS) ** (1.0 / model.gamma))
        self._encode = encode.astype(np.uint8)
        self._read_var = (model.read_noise_e / model.full_well_e) ** 2
        self._noise = self._noise_field()
        # (noise offset, read-out, its demosaic) of the static scene, and their JPEGs
        self._static: list[tuple[tuple[int, int], np.ndarray, np.ndarray]] = []
        self._static_jpegs: dict[tuple[int, int], TiledJpeg] = {}

    @property
    def mosaiced(self) -> bool:
        return self.model.bayer != "none"

    def to_linear(self, bgr: np.ndarray) -> np.ndarray:
        """Display values (uint8) → linear light (float32, 0…1), the inverse of the gamma."""
        return cv2.LUT(bgr, self._linear)

    def to_linear16(self, bgr: np.ndarray) -> np.ndarray:
        """Display values (uint8) → linear light in LINEAR_LEVELS steps (uint16)."""
        return cv2.LUT(bgr, self._linear16)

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
        """Read out (and demosaic) a frame's static scene at STATIC_READOUTS noise offsets."""
        rng = np.random.default_rng([*self._seed, 2])
        offsets = rng.integers(0, NOISE_MARGIN, (STATIC_READOUTS, 2))
        self._static = []
        for dy, dx in offsets:
            values = self._read_out(mosaic, (dy, dx))
            self._static.append(((int(dy), int(dx)), values, self._demosaic(values)))
        self._static_jpegs = {}

    def develop_boxes(
        self, parts: list[tuple[int, int, np.ndarray]], t: float
    ) -> tuple[int, list[Patch]]:
        """A frame that is the static scene but for ``parts`` (x0, y0, linear mosaic of the box
        at x0, y0), developed where it differs: the static read-out chosen by (seed, t) (its
        index) and the developed pixels (x0, y0, BGR) of each part's box and the
        DEMOSAIC_REACH px around it, which its demosaic reads; only the parts are read out.
        The edge-aware demosaic is not local: with it the one patch is the whole frame."""
        pick = self.pick(t)
        (dy, dx), static, _ = self._static[pick]
        readouts = [(x0, y0, self._read_out(part, (dy + y0, dx + x0))) for x0, y0, part in parts]
        if self.model.demosaic != "bilinear":
            values = static.copy()
            for x0, y0, part in readouts:
                paste(values, (0, 0), part, (x0, y0))
            return pick, [(0, 0, self._demosaic(values))]
        return pick, [self._demosaic_box(static, readouts, (x0, y0, p)) for x0, y0, p in readouts]

    def develop_over_static(self, parts: list[tuple[int, int, np.ndarray]], t: float) -> np.ndarray:
        """The whole developed frame of ``develop_boxes`` (a full-frame copy: for ``render``)."""
        pick, patches = self.develop_boxes(parts, t)
        image = self._static[pick][2].copy()
        for x0, y0, patch in patches:
            paste(image, (0, 0), patch, (x0, y0))
        return image

    def jpeg_over_static(
        self, parts: list[tuple[int, int, np.ndarray]], t: float, quality: int
    ) -> bytes:
        """The JPEG of ``develop_over_static``'s frame, byte for byte, spliced: the static
        read-out's JPEG (encoded once) with only the tiles the developed patches touch encoded
        anew, from the static read-out's pixels with the patches pasted in."""
        pick, patches = self.develop_boxes(parts, t)
        frame = self.static_jpeg(pick, quality)
        developed = self._static[pick][2]
        size = (self.width, self.height)
        boxes = merge_boxes(
            [tile_box(_box_of(x0, y0, p), frame.tile_size, size) for x0, y0, p in patches]
        )
        encoded = []
        for x0, y0, x1, y1 in boxes:
            tiles = developed[y0:y1, x0:x1].copy()
            for px, py, patch in patches:
                paste(tiles, (x0, y0), patch, (px, py))
            encoded.append((x0, y0, tiles))
        return splice_images(frame, encoded, quality)

    def static_jpeg(self, pick: int, quality: int) -> TiledJpeg:
        """The JPEG of static read-out ``pick`` at ``quality`` (see ``prepare_jpeg``)."""
        if (pick, quality) not in self._static_jpegs:
            self.prepare_jpeg(quality)
        return self._static_jpegs[(pick, quality)]

    def prepare_jpeg(self, quality: int) -> None:
        """Encode every static read-out's JPEG at ``quality`` (≈ 4 ms each at 1280×960: once,
        not in a frame's time)."""
        for pick, (_, _, developed) in enumerate(self._static):
            data = jpeg_tiles.encode(developed, quality)
            self._static_jpegs[(pick, quality)] = TiledJpeg.parse(data)

    def pick(self, t: float) -> int:
        """Which static read-out a frame stamped t shows (a function of seed and t)."""
        rng = np.random.default_rng([*self._seed, 3, _time_key(t)])
        return int(rng.integers(len(self._static)))

    def _demosaic_box(
        self, static: np.ndarray, readouts: list[tuple[int, int, np.ndarray]], part: Patch
    ) -> Patch:
        """Demosaic anew what a changed part (x0, y0, read-out values) reaches: its box grown
        by DEMOSAIC_REACH, from the values around it (grown twice as far, from an even pixel so
        that the Bayer phase stays: the static read-out with every part pasted in)."""
        x0, y0, x1, y1 = _box_of(*part)
        r = DEMOSAIC_REACH
        wx0, wy0 = max(x0 - r, 0), max(y0 - r, 0)
        wx1, wy1 = min(x1 + r, self.width), min(y1 + r, self.height)
        gx0, gy0 = max((x0 - 2 * r) & ~1, 0), max((y0 - 2 * r) & ~1, 0)
        gx1, gy1 = min(x1 + 2 * r, self.width), min(y1 + 2 * r, self.height)
        values = static[gy0:gy1, gx0:gx1].copy()
        for px, py, readout in readouts:
            paste(values, (gx0, gy0), readout, (px, py))
        grown = self._demosaic(values)
        return wx0, wy0, grown[wy0 - gy0 : wy1 - gy0, wx0 - gx0 : wx1 - gx0]

    def capture(self, linear_bgr: np.ndarray, t: float) -> np.ndarray:
        """A whole frame of linear light → what the sensor reads out (before JPEG)."""
        return self.develop(self.mosaic(linear_bgr), t)

    def encode(self, bgr: np.ndarray) -> bytes | None:
        """The frame as the camera's JPEG at jpeg_quality (with the cameras' restart interval,
        ``jpeg_tiles.encode``); None if it does not compress."""
        if self.model.jpeg_quality == 0:
            return None
        return jpeg_tiles.encode(bgr, self.model.jpeg_quality)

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


def paste(
    dst: np.ndarray, dst_at: tuple[int, int], src: np.ndarray, src_at: tuple[int, int]
) -> None:
    """Copy what ``src`` (whose top-left pixel is frame pixel ``src_at``, x and y) holds of
    ``dst`` (top-left at frame pixel ``dst_at``) into it."""
    (dx, dy), (sx, sy) = dst_at, src_at
    x0, y0 = max(dx, sx), max(dy, sy)
    x1 = min(dx + dst.shape[1], sx + src.shape[1])
    y1 = min(dy + dst.shape[0], sy + src.shape[0])
    if x1 > x0 and y1 > y0:
        dst[y0 - dy : y1 - dy, x0 - dx : x1 - dx] = src[y0 - sy : y1 - sy, x0 - sx : x1 - sx]


def merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1) with every overlapping pair replaced by their bounding box,
    until none overlap."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for a in range(len(out)):
            for b in range(a + 1, len(out)):
                p, q = out[a], out[b]
                if p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]:
                    out[a] = (min(p[0], q[0]), min(p[1], q[1]), max(p[2], q[2]), max(p[3], q[3]))
                    del out[b]
                    merged = True
                    break
            if merged:
                break
    return out


def _box_of(x0: int, y0: int, pixels: np.ndarray) -> tuple[int, int, int, int]:
    return x0, y0, x0 + pixels.shape[1], y0 + pixels.shape[0]


def _time_key(t: float) -> int:
    """A frame's stamp as an integer seed (µs)."""
    return round(abs(t) * 1000000.0) % (1 << 62)
