"""Baseline JPEG in restart intervals: frames that are spliced and read a window at a time.

A baseline JPEG written with a restart interval (the DRI marker) of R MCUs is a header, then a
run of entropy-coded *segments* of R MCUs each, in raster order, separated by the markers
RST0…RST7 (cycling), then EOI. The DC predictions start afresh in every segment, so a segment
is encoded and decoded without the others. When R divides the number of MCUs in a row, every
segment covers one R·mcu_w × mcu_h tile of the image. Two things follow, and this module is
what both sides share of them:

- the virtual cameras *splice*: the JPEG of the static scene is encoded once; a frame is that
  JPEG with the tiles its moving robots touch encoded anew (an image of whole tiles, encoded
  with the same quality and restart interval, gives exactly the segments the whole frame's
  encoding would give there: the DCT, the quantisation, the standard Huffman tables and the
  4:2:0 chroma averaging are all local to an MCU), so a spliced frame is byte for byte the
  JPEG of the whole frame;
- the localizer *reads windows*: the tiles around a predicted robot, with a header that says
  their size, are a JPEG of their own, decoded at a fraction of the whole frame's cost.

``restart_interval`` is the interval the cameras write and ``encode`` writes such a JPEG;
``TiledJpeg.parse`` splits any baseline JPEG (one scan, Huffman-coded) into header and segments;
``assemble`` writes one back. ``tile_box`` grows a pixel box to the whole tiles holding it and
``splice`` replaces the tiles of a frame by those of JPEGs of whole-tile boxes of it;
``splice_images`` encodes such boxes' pixels (all in one encode) and splices them in.
A JPEG without restart markers parses as one segment (``TiledJpeg.tiled`` False): it can only be
decoded whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

SOI, EOI = b"\xff\xd8", b"\xff\xd9"
SOF0, SOF1, DHT, SOS, DRI = 0xC0, 0xC1, 0xC4, 0xDA, 0xDD
MAX_INTERVAL_MCUS = 4  # 64 px wide tiles at 4:2:0: small windows, ~2 bytes of marker per tile


class JpegFormatError(ValueError):
    """The bytes are not a baseline, single-scan JPEG this module can split."""


def restart_interval(width: int, mcu_width: int = 16) -> int:
    """The restart interval (MCUs) for frames ``width`` px wide: the largest divisor of the
    MCUs per row up to MAX_INTERVAL_MCUS, so that every segment is a tile within one row."""
    per_row = -(-width // mcu_width)
    return max(r for r in range(1, MAX_INTERVAL_MCUS + 1) if per_row % r == 0)


def encode(image: np.ndarray, quality: int, interval: int | None = None) -> bytes:
    """``image`` as baseline JPEG at ``quality`` with a restart interval of ``interval`` MCUs
    (default: ``restart_interval`` of its width), as ``cv2.imencode`` writes it."""
    rst = restart_interval(image.shape[1]) if interval is None else interval
    params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_RST_INTERVAL, rst]
    ok, data = cv2.imencode(".jpg", image, params)
    if not ok:
        raise RuntimeError(f"JPEG encoding of a {image.shape} image failed")
    return data.tobytes()


def tile_box(
    box: tuple[int, int, int, int], tile: tuple[int, int], size: tuple[int, int]
) -> tuple[int, int, int, int]:
    """The pixel box (x0, y0, x1, y1) grown to the whole tiles (``tile``: w, h px) that hold
    it, clipped to the image ``size`` (w, h): a box whose JPEG gives those tiles' segments."""
    x0, y0, x1, y1 = box
    tw, th = tile
    width, height = size
    return (
        max(x0 // tw * tw, 0),
        max(y0 // th * th, 0),
        min(-(-x1 // tw) * tw, width),
        min(-(-y1 // th) * th, height),
    )


def splice(
    frame: TiledJpeg,
    patches: Sequence[tuple[int, int, bytes]],
    pieces: list[bytes] | None = None,
) -> bytes:
    """``frame`` with the tiles under each patch replaced by the patch's: (x0, y0, JPEG of an
    image of whole tiles of the frame from pixel x0, y0, written with the frame's quality and
    restart interval; see ``tile_box``). Later patches win where they overlap. ``pieces``:
    the frame's pieces (header, segment, marker, …, EOI) if some are replaced already."""
    pieces = list(_pieces(frame)) if pieces is None else pieces
    tw, th = frame.tile_size
    for x0, y0, data in patches:
        patch = TiledJpeg.parse(data)
        if x0 % tw or y0 % th or patch.interval != frame.interval or not patch.tiled:
            raise JpegFormatError(f"a patch at ({x0}, {y0}) is not made of whole tiles")
        columns = patch.tiles_per_row
        for k, segment in enumerate(patch.segments):
            row, column = divmod(k, columns)
            pieces[1 + 2 * frame.tile_index(x0 // tw + column, y0 // th + row)] = segment
    return b"".join(pieces)


def splice_images(
    frame: TiledJpeg, boxes: Sequence[tuple[int, int, np.ndarray]], quality: int
) -> bytes:
    """``frame`` with the tiles under each box (x0, y0, image of whole tiles of the frame from
    pixel x0, y0, as ``splice`` takes) encoded anew from the box's pixels. Boxes of whole tiles
    are stacked into one image and encoded at once (one encode and one parse, not one each:
    a segment depends only on its tile's pixels); a box cut by the frame's right or bottom
    edge is encoded on its own (the encoder pads a partial tile, not the stack)."""
    tw, th = frame.tile_size
    whole = [b for b in boxes if b[2].shape[1] % tw == 0 and b[2].shape[0] % th == 0]
    cut = [
        (x0, y0, encode(image, quality, frame.interval))
        for x0, y0, image in boxes
        if not (image.shape[1] % tw == 0 and image.shape[0] % th == 0)
    ]
    pieces = list(_pieces(frame))
    if whole:
        width = max(image.shape[1] for _, _, image in whole)
        first = whole[0][2]
        rows = sum(image.shape[0] for _, _, image in whole)
        stack = np.zeros((rows, width, *first.shape[2:]), first.dtype)
        row = 0
        for _, _, image in whole:
            stack[row : row + image.shape[0], : image.shape[1]] = image
            row += image.shape[0]
        segments = TiledJpeg.parse(encode(stack, quality, frame.interval)).segments
        per_row, row = width // tw, 0
        for x0, y0, image in whole:
            for r in range(image.shape[0] // th):
                for c in range(image.shape[1] // tw):
                    at = frame.tile_index(x0 // tw + c, y0 // th + r)
                    pieces[1 + 2 * at] = segments[(row + r) * per_row + c]
            row += image.shape[0] // th
    return splice(frame, cut, pieces)


@lru_cache(maxsize=64)
def _pieces(frame: TiledJpeg) -> tuple[bytes, ...]:
    """``assemble``'s pieces of a frame: header, segment 0, RST0, segment 1, …, EOI (segment
    k at 1 + 2k), kept for the frames spliced again and again."""
    pieces = [frame.header]
    for k, segment in enumerate(frame.segments):
        if k:
            pieces.append(rst_marker(k - 1))
        pieces.append(segment)
    pieces.append(EOI)
    return tuple(pieces)


def rst_marker(k: int) -> bytes:
    """The restart marker that follows segment k (RST0 after the first)."""
    return bytes((0xFF, 0xD0 + k % 8))


@dataclass(frozen=True)
class TiledJpeg:
    """A JPEG split at its restart markers.

    ``header``: SOI up to the end of the SOS header (the frame's tables and sizes);
    ``segments``: the entropy-coded segments, without their markers; ``width``/``height`` (px),
    ``mcu`` (width, height) px, ``interval`` the restart interval in MCUs (0: none).
    """

    header: bytes
    segments: tuple[bytes, ...]
    width: int
    height: int
    mcu: tuple[int, int]
    interval: int

    @property
    def tiled(self) -> bool:
        """Whether every segment is one tile of a row (the restart interval divides a row)."""
        return self.interval > 0 and self.mcus_per_row % self.interval == 0

    @property
    def mcus_per_row(self) -> int:
        return -(-self.width // self.mcu[0])

    @property
    def tile_size(self) -> tuple[int, int]:
        """A tile's width and height (px)."""
        return self.interval * self.mcu[0], self.mcu[1]

    @property
    def tiles_per_row(self) -> int:
        return self.mcus_per_row // self.interval

    @property
    def tile_rows(self) -> int:
        return -(-self.height // self.mcu[1])

    def tile_index(self, column: int, row: int) -> int:
        """The segment of the tile in tile column ``column`` of MCU row ``row``."""
        return row * self.tiles_per_row + column

    @classmethod
    def parse(cls, data: bytes) -> TiledJpeg:
        """Split a baseline JPEG's bytes (JpegFormatError if they are not one)."""
        buf = np.frombuffer(data, np.uint8)
        if len(data) < 4 or data[:2] != SOI:
            raise JpegFormatError("not a JPEG (no SOI marker)")
        size, mcu, interval, scan = None, None, 0, None
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                raise JpegFormatError(f"marker expected at byte {i}")
            marker = data[i + 1]
            length = int.from_bytes(data[i + 2 : i + 4], "big")
            body = data[i + 4 : i + 2 + length]
            if marker in (SOF0, SOF1):
                size, mcu = _frame_size(body)
            elif 0xC2 <= marker <= 0xCF and marker not in (DHT, 0xC8, 0xCC):
                raise JpegFormatError(f"not a baseline JPEG (SOF marker 0x{marker:02X})")
            elif marker == DRI:
                interval = int.from_bytes(body[:2], "big")
            elif marker == SOS:
                scan = i + 2 + length
                break
            i += 2 + length
        if scan is None or size is None or mcu is None:
            raise JpegFormatError("no frame or scan header")
        end = len(data) - 2
        if data[end:] != EOI:
            raise JpegFormatError("no EOI marker at the end (a cut frame?)")
        ff = np.flatnonzero(buf[scan:end] == 0xFF) + scan
        after = buf[ff + 1] if len(ff) else buf[:0]
        cuts = ff[(after >= 0xD0) & (after <= 0xD7)]
        starts = [scan, *(cuts + 2).tolist()]
        stops = [*cuts.tolist(), end]
        segments = tuple(data[a:b] for a, b in zip(starts, stops, strict=True))
        # One segment is a restart interval only if the image has no more MCUs than it (a
        # single tile): else the DRI is there but no marker was written.
        mcus = -(-size[0] // mcu[0]) * -(-size[1] // mcu[1])
        restarts = len(cuts) or mcus <= interval
        return cls(data[:scan], segments, size[0], size[1], mcu, interval if restarts else 0)

    def window_header(self, width: int, height: int) -> bytes:
        """This JPEG's header for an image of ``width`` × ``height`` px made of its tiles."""
        return _with_size(self.header, width, height)


def assemble(header: bytes, segments: Sequence[bytes]) -> bytes:
    """A JPEG from a header and its segments in order, with the restart markers between."""
    pieces = [header]
    for k, segment in enumerate(segments):
        if k:
            pieces.append(rst_marker(k - 1))
        pieces.append(segment)
    pieces.append(EOI)
    return b"".join(pieces)


def _frame_size(body: bytes) -> tuple[tuple[int, int], tuple[int, int]]:
    """(width, height) and the MCU's (width, height) px from a SOF segment's body."""
    height = int.from_bytes(body[1:3], "big")
    width = int.from_bytes(body[3:5], "big")
    components = body[5]
    factors = [body[6 + 3 * c + 1] for c in range(components)]
    h = max(f >> 4 for f in factors)
    v = max(f & 0x0F for f in factors)
    return (width, height), (8 * h, 8 * v)


def _with_size(header: bytes, width: int, height: int) -> bytes:
    """The header with its SOF's image size replaced."""
    out = bytearray(header)
    i = 2
    while i + 4 <= len(out):
        marker = out[i + 1]
        length = int.from_bytes(out[i + 2 : i + 4], "big")
        if marker in (SOF0, SOF1):
            out[i + 5 : i + 7] = height.to_bytes(2, "big")
            out[i + 7 : i + 9] = width.to_bytes(2, "big")
            return bytes(out)
        i += 2 + length
    raise JpegFormatError("no SOF marker in the header")
