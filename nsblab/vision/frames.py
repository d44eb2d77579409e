"""A frame's image, decoded lazily: the localizer asks for the windows it needs.

One interface, ``FrameImage``, whatever the frame arrived as:

- ``grey(box)``: a full-resolution grey window (x0, y0, x1, y1) px, or the whole frame; every
  grey window fetched lands in ``canvas``, a full-size grey image that is 0 elsewhere, so the
  corner refinement samples one image per frame in full-frame pixels;
- ``colour(box)``: a full-resolution BGR window (None for a grey frame);
- ``reduced(factor, colour)``: the whole frame 1/factor the size, for the full searches, which
  only *find* candidates there and then measure them in full-resolution windows.

Backends:

- ``ArrayFrame``: a decoded image (real cameras, ``file://`` sources, in-process renders, raw
  frames). Windows are slices; grey is ``cv2.cvtColor`` of the window; ``reduced`` is OpenCV's
  area resize (grey) and every factor-th pixel (colour), as the detectors did on whole frames.
- ``JpegFrame``: a baseline JPEG with restart markers (``nsblab.jpeg_tiles``, the virtual
  cameras' format). A window is the segments of the tiles covering it with
  ``TiledJpeg.window_header``: a JPEG of its own, decoded by ``cv2.imdecode`` at the cost of its
  pixels (luma exactly that of the whole frame's decode; colour too but for the outermost pixel,
  so colour windows are decoded 2 px larger than asked). ``reduced`` decodes the whole JPEG at
  1/2, 1/4 or 1/8 scale (libjpeg's scaled IDCT: 2.3–3.2 ms at 1280×960 against 4.6 ms for the
  full colour decode, measured on one core; the entropy decoding of every block is the floor).
  A 110 px window costs about 0.1 ms. The parse is made once per frame, on first use.
- A JPEG without restart markers, a PNG, or a JPEG ``TiledJpeg`` cannot split: decoded once,
  whole (``ArrayFrame`` from then on).

Anything wrong with the bytes raises ``FrameError`` (one line saying what), which the localizer
turns into a warning; nothing is decoded in the thread that receives the frame.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence

import cv2
import numpy as np

from nsblab.bus.messages import RAW_HEADER, raw_shape
from nsblab.jpeg_tiles import DRI, EOI, SOS, JpegFormatError, TiledJpeg

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 px, x1 and y1 exclusive

_REDUCED = {
    (2, False): cv2.IMREAD_REDUCED_GRAYSCALE_2,
    (4, False): cv2.IMREAD_REDUCED_GRAYSCALE_4,
    (8, False): cv2.IMREAD_REDUCED_GRAYSCALE_8,
    (2, True): cv2.IMREAD_REDUCED_COLOR_2,
    (4, True): cv2.IMREAD_REDUCED_COLOR_4,
    (8, True): cv2.IMREAD_REDUCED_COLOR_8,
}
COLOUR_PAD_PX = 2  # a colour window is decoded this much larger: its outermost pixel is off
ARRAY_BLOCK = (32, 32)  # px: the grey canvas of a decoded image is filled in these blocks


class FrameError(ValueError):
    """A frame's bytes cannot be decoded (the message says why)."""


class FrameImage(ABC):
    """A frame's image, decoded as far as it is asked for (module docstring).

    ``decode_s``: the thread CPU time spent decoding and converting so far (s).
    """

    width: int
    height: int

    def __init__(self) -> None:
        self.decode_s = 0.0
        self._canvas: np.ndarray | None = None
        self._filled: np.ndarray | None = None  # per block of the canvas: decoded yet?
        self._block = ARRAY_BLOCK

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return self.width, self.height

    @property
    def canvas(self) -> np.ndarray:
        """The full-size grey image: every grey window fetched so far, 0 elsewhere."""
        if self._canvas is None:
            self._canvas = np.zeros((self.height, self.width), np.uint8)  # calloc: pages lazily
            bw, bh = self._block
            self._filled = np.zeros((-(-self.height // bh), -(-self.width // bw)), bool)
        return self._canvas

    def clip(self, box: Box | None) -> Box:
        """A box clipped to the image (the whole image for None)."""
        if box is None:
            return 0, 0, self.width, self.height
        x0, y0, x1, y1 = (int(v) for v in box)
        return max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)

    def grey(self, box: Box | None = None) -> np.ndarray:
        """The grey window (a view of ``canvas``), decoding only the blocks not decoded yet."""
        x0, y0, x1, y1 = self.clip(box)
        canvas = self.canvas
        if x1 <= x0 or y1 <= y0:
            return canvas[0:0, 0:0]
        bw, bh = self._block
        bx0, by0, bx1, by1 = x0 // bw, y0 // bh, -(-x1 // bw), -(-y1 // bh)
        filled = self._filled[by0:by1, bx0:bx1]
        if not filled.all():
            tile = (bx0, by0, bx1, by1)
            if filled.any():  # overlaps a window decoded already: only the rest's bounds
                rows, cols = np.nonzero(~filled)
                tile = (
                    bx0 + int(cols.min()),
                    by0 + int(rows.min()),
                    bx0 + int(cols.max()) + 1,
                    by0 + int(rows.max()) + 1,
                )
            started = time.thread_time()
            self._fill_grey(tile)
            self.decode_s += time.thread_time() - started
            self._filled[tile[1] : tile[3], tile[0] : tile[2]] = True
        return canvas[y0:y1, x0:x1]

    def colour(self, box: Box | None = None) -> np.ndarray | None:
        """The BGR window, or None for a grey frame."""
        x0, y0, x1, y1 = self.clip(box)
        started = time.thread_time()
        try:
            return self._colour((x0, y0, x1, y1))
        finally:
            self.decode_s += time.thread_time() - started

    def reduced(self, factor: int, colour: bool = False) -> np.ndarray | None:
        """The whole frame at 1/factor scale, grey or BGR (None: a grey frame has no colour)."""
        started = time.thread_time()
        try:
            return self._reduced(int(factor), colour)
        finally:
            self.decode_s += time.thread_time() - started

    def open(self) -> None:  # noqa: B027 - a decoded image has nothing to open
        """Read what the frame's size needs (FrameError if the bytes are unreadable)."""

    def decode_cpu_s(self) -> float:
        """The thread CPU time spent decoding and converting this frame so far (s)."""
        return self.decode_s

    def sample(self) -> np.ndarray | None:
        """Every 16th pixel of the frame if that costs nothing more (for the blank test)."""
        return None

    def reduction(self, factor: int) -> int:
        """The reduction nearest ``factor`` from below that ``reduced`` makes cheaply."""
        return max(1, int(factor))

    def prefetch_reduced(self, factor: int) -> None:  # noqa: B027 - only a JPEG gains by it
        """Both the grey and the colour reduction will be asked for: decode once for both."""

    @abstractmethod
    def _fill_grey(self, blocks: Box) -> None:
        """Decode the grey pixels of a rectangle of canvas blocks into ``canvas``."""

    @abstractmethod
    def _colour(self, box: Box) -> np.ndarray | None: ...

    @abstractmethod
    def _reduced(self, factor: int, colour: bool) -> np.ndarray | None: ...


class ArrayFrame(FrameImage):
    """A decoded image (HxWx3 BGR or HxW grey uint8): windows are slices of it."""

    def __init__(self, image: np.ndarray) -> None:
        super().__init__()
        self.image = image
        self.height, self.width = image.shape[:2]
        self._full_grey: np.ndarray | None = None

    def sample(self) -> np.ndarray:
        return self.image[::16, ::16]

    def _whole_grey(self) -> np.ndarray:
        if self._full_grey is None:
            image = self.image
            self._full_grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            self._canvas = self._full_grey  # every block decoded
            self._filled = np.ones((1, 1), bool)
            self._block = (self.width, self.height)
        return self._full_grey

    def grey(self, box: Box | None = None) -> np.ndarray:
        if box is None:
            started = time.thread_time()
            self._whole_grey()
            self.decode_s += time.thread_time() - started
        return super().grey(box)

    def _fill_grey(self, blocks: Box) -> None:
        bw, bh = self._block
        x0, y0, x1, y1 = self.clip((blocks[0] * bw, blocks[1] * bh, blocks[2] * bw, blocks[3] * bh))
        part = self.image[y0:y1, x0:x1]
        self.canvas[y0:y1, x0:x1] = (
            part if part.ndim == 2 else cv2.cvtColor(part, cv2.COLOR_BGR2GRAY)
        )

    def _colour(self, box: Box) -> np.ndarray | None:
        if self.image.ndim != 3:
            return None
        x0, y0, x1, y1 = box
        return self.image[y0:y1, x0:x1]

    def _reduced(self, factor: int, colour: bool) -> np.ndarray | None:
        if colour:  # every factor-th pixel (nearest-neighbour resize: faster than a strided copy)
            if self.image.ndim != 3:
                return None
            size = (self.width // factor, self.height // factor)
            return cv2.resize(self.image, size, interpolation=cv2.INTER_NEAREST)
        grey = self._whole_grey()
        if factor == 1:
            return grey
        return cv2.resize(grey, None, fx=1 / factor, fy=1 / factor, interpolation=cv2.INTER_AREA)


class JpegFrame(FrameImage):
    """A JPEG's bytes; a tiled one (restart markers, ``jpeg_tiles``) is decoded a window at a
    time, any other whole on first use (module docstring). Nothing happens until ``open``
    (``FrameError`` when the bytes are unreadable)."""

    def __init__(self, data: bytes) -> None:
        super().__init__()
        self.data = bytes(data)
        self.width = self.height = 0
        self._tiles: TiledJpeg | None = None
        self._whole: ArrayFrame | None = None
        self._opened = False
        self._reductions: dict[tuple[int, bool], np.ndarray] = {}

    def open(self) -> None:
        """Parse the JPEG (once); one that cannot be split is decoded whole."""
        if self._opened:
            return
        self._opened = True
        started = time.thread_time()
        try:
            self._open()
        finally:
            self.decode_s += time.thread_time() - started

    def _open(self) -> None:
        if not self.data.startswith(b"\xff\xd8"):
            raise FrameError("not a JPEG (no SOI marker)")
        if not self.data.endswith(EOI):
            raise FrameError("JPEG cut short (no EOI marker at the end)")
        try:
            tiles, self._cuts = index_tiles(self.data)
        except (JpegFormatError, IndexError, ValueError):
            tiles = None  # progressive, several scans, odd markers: OpenCV may still read it
        if tiles is not None and tiles.tiled and self._every_tile(tiles):
            self._tiles = tiles
            self.width, self.height = tiles.width, tiles.height
            self._block = tiles.tile_size
        else:
            self._whole = ArrayFrame(decode_whole(self.data))
            self.width, self.height = self._whole.width, self._whole.height

    def _every_tile(self, tiles: TiledJpeg) -> bool:
        """Whether there is one segment per tile (a frame cut or spliced wrong has not)."""
        return len(self._cuts) == tiles.tiles_per_row * tiles.tile_rows + 1

    def decode_cpu_s(self) -> float:
        return self.decode_s + (self._whole.decode_cpu_s() if self._whole is not None else 0.0)

    def reduction(self, factor: int) -> int:
        if self._whole is not None:
            return self._whole.reduction(factor)
        return max((f for f in (1, 2, 4, 8) if f <= factor), default=1)

    def prefetch_reduced(self, factor: int) -> None:
        if self._whole is None and (factor, True) in _REDUCED:
            self.reduced(factor, colour=True)

    def sample(self) -> np.ndarray | None:
        if self._whole is not None:
            return self._whole.sample()
        for (factor, _), reduced in self._reductions.items():
            if factor <= 16:
                return reduced[:: 16 // factor, :: 16 // factor]
        return None

    @property
    def canvas(self) -> np.ndarray:
        return self._whole.canvas if self._whole is not None else super().canvas

    def grey(self, box: Box | None = None) -> np.ndarray:
        if self._whole is not None:
            return self._whole.grey(box)
        if box is None and not self._filled_all():  # one decode beats 1200 tiles'
            started = time.thread_time()
            grey = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            self.decode_s += time.thread_time() - started
            if grey is None or grey.shape != (self.height, self.width):
                raise FrameError("JPEG cannot be decoded")
            self._canvas, self._filled = grey, np.ones((1, 1), bool)
            self._block = (self.width, self.height)
        return super().grey(box)

    def _filled_all(self) -> bool:
        return self._filled is not None and bool(self._filled.all())

    def _fill_grey(self, blocks: Box) -> None:
        x0, y0, x1, y1 = blocks
        tw, th = self._tiles.tile_size
        window = self._decode_tiles(blocks, cv2.IMREAD_GRAYSCALE)
        px0, py0 = x0 * tw, y0 * th
        px1, py1 = min(x1 * tw, self.width), min(y1 * th, self.height)
        self.canvas[py0:py1, px0:px1] = window[: py1 - py0, : px1 - px0]

    def _decode_tiles(self, blocks: Box, flag: int) -> np.ndarray:
        """The image of a rectangle of tiles (tile columns x0…x1 − 1, MCU rows y0…y1 − 1)."""
        tiles = self._tiles
        x0, y0, x1, y1 = blocks
        tw, th = tiles.tile_size
        header = tiles.window_header((x1 - x0) * tw, (y1 - y0) * th)
        data = window_jpeg(self.data, self._cuts, header, tiles.tiles_per_row, blocks)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if image is None:
            raise FrameError(f"JPEG tiles {x0}…{x1 - 1} of rows {y0}…{y1 - 1} cannot be decoded")
        return image

    def _colour(self, box: Box) -> np.ndarray | None:
        if self._whole is not None:
            return self._whole.colour(box)
        x0, y0, x1, y1 = box
        tw, th = self._tiles.tile_size
        pad = COLOUR_PAD_PX
        tx0, ty0 = max(x0 - pad, 0) // tw, max(y0 - pad, 0) // th
        tx1 = -(-min(x1 + pad, self.width) // tw)
        ty1 = -(-min(y1 + pad, self.height) // th)
        window = self._decode_tiles((tx0, ty0, tx1, ty1), cv2.IMREAD_COLOR)
        ox, oy = tx0 * tw, ty0 * th
        return window[y0 - oy : y1 - oy, x0 - ox : x1 - ox]

    def _reduced(self, factor: int, colour: bool) -> np.ndarray | None:
        if self._whole is not None:
            return self._whole.reduced(factor, colour)
        key = (factor, colour)
        if key in self._reductions:
            return self._reductions[key]
        buffer = np.frombuffer(self.data, np.uint8)
        if not colour and (factor, True) in self._reductions:  # one decode serves both
            image = cv2.cvtColor(self._reductions[(factor, True)], cv2.COLOR_BGR2GRAY)
        elif key in _REDUCED:
            image = cv2.imdecode(buffer, _REDUCED[key])
        else:  # no scaled IDCT for this factor: the whole frame, resized
            image = cv2.imdecode(buffer, cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
            if image is not None and factor != 1:
                size = (self.width // factor, self.height // factor)
                image = cv2.resize(
                    image, size, interpolation=cv2.INTER_NEAREST if colour else cv2.INTER_AREA
                )
        if image is None:
            raise FrameError(f"JPEG cannot be decoded at 1/{factor} scale")
        self._reductions[key] = image
        return image


def index_tiles(data: bytes) -> tuple[TiledJpeg, list[int]]:
    """A JPEG's header as ``TiledJpeg`` (without its segments) and where each segment starts
    (byte offsets, then the end of the last one + 2): what ``TiledJpeg.parse`` finds, without
    copying the segments out, which is most of its cost (0.3 ms for 1200 tiles)."""
    scan = _scan_start(data)
    head = TiledJpeg.parse(data[:scan] + EOI)  # the header's sizes, MCU and interval
    buf = np.frombuffer(data, np.uint8)
    end = len(data) - 2
    ff = np.flatnonzero(buf[scan:end] == 0xFF) + scan
    after = buf[ff + 1] if len(ff) else buf[:0]
    cuts = ff[(after >= 0xD0) & (after <= 0xD7)]
    interval = _restart_interval(data[:scan]) if len(cuts) else 0
    header = TiledJpeg(data[:scan], (), head.width, head.height, head.mcu, interval)
    return header, [scan, *(cuts + 2).tolist(), end + 2]


def window_jpeg(
    data: bytes, cuts: Sequence[int], header: bytes, per_row: int, blocks: Box
) -> bytes:
    """The JPEG of a rectangle of tiles: ``jpeg_tiles.assemble`` of their segments, the restart
    markers renumbered RST0, RST1, … in the window's order.

    ``cuts``: where each segment starts (``index_tiles``); ``blocks``: tile columns x0…x1 − 1 of
    tile rows y0…y1 − 1. A loop over a window's few dozen segments: numpy's per-call overhead
    made a vectorised assembly five times slower."""
    x0, y0, x1, y1 = blocks
    out = bytearray(header)
    k = 0
    for row in range(y0 * per_row, y1 * per_row, per_row):
        for segment in range(row + x0, row + x1):
            out += data[cuts[segment] : cuts[segment + 1] - 2]
            out += _RST[k & 7]
            k += 1
    out[-2:] = EOI  # the last segment's marker
    return bytes(out)


_RST = [bytes((0xFF, 0xD0 + k)) for k in range(8)]


def _scan_start(data: bytes) -> int:
    """The offset just past the SOS header (JpegFormatError without one)."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise JpegFormatError(f"marker expected at byte {i}")
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if data[i + 1] == SOS:
            return i + 2 + length
        i += 2 + length
    raise JpegFormatError("no scan header")


def _restart_interval(header: bytes) -> int:
    """The DRI marker's interval (MCUs), 0 without one."""
    i = 2
    while i + 4 <= len(header):
        length = int.from_bytes(header[i + 2 : i + 4], "big")
        if header[i + 1] == DRI:
            return int.from_bytes(header[i + 4 : i + 6], "big")
        i += 2 + length
    return 0


def decode_whole(data: bytes) -> np.ndarray:
    """A whole encoded image as 8-bit BGR (or FrameError)."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError("the image cannot be decoded")
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(image.max()), 1.0))
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


class EncodedFrame(JpegFrame):
    """An encoded image (PNG, …) decoded whole on ``open``."""

    def _open(self) -> None:
        self._whole = ArrayFrame(decode_whole(self.data))
        self.width, self.height = self._whole.width, self._whole.height


def frame_from_bytes(encoding: str, data: bytes) -> FrameImage:
    """A received frame's image, not decoded yet (JPEG) or decoded once (PNG); raw is a view.

    FrameError when the bytes are not an image of that encoding."""
    if encoding == "jpeg":
        return JpegFrame(data)
    if encoding == "raw":
        try:
            height, width = raw_shape(data)
        except ValueError as exc:
            raise FrameError(str(exc)) from None
        pixels = np.frombuffer(data, np.uint8, offset=RAW_HEADER.size)
        return ArrayFrame(pixels.reshape(height, width, 3))
    return EncodedFrame(data)
