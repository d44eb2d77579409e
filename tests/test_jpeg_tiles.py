"""JPEG restart intervals: a spliced frame is the whole frame's JPEG; a window decodes alone."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab.jpeg_tiles import (
    JpegFormatError,
    TiledJpeg,
    assemble,
    restart_interval,
    splice_images,
    tile_box,
)


def encode(image: np.ndarray, interval: int) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_RST_INTERVAL, interval]
    ok, data = cv2.imencode(".jpg", image, params)
    assert ok
    return data.tobytes()


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (7, 7), 2.0)


def test_restart_interval_divides_a_row() -> None:
    assert restart_interval(1280) == 4
    assert restart_interval(640) == 4
    assert restart_interval(16 * 7) == 1  # 7 MCUs a row: only 1 divides it
    assert restart_interval(16 * 6) == 3


def test_parse_splits_into_tiles(scene: np.ndarray) -> None:
    jpeg = TiledJpeg.parse(encode(scene, 4))
    assert (jpeg.width, jpeg.height, jpeg.mcu, jpeg.interval) == (640, 480, (16, 16), 4)
    assert jpeg.tiled and jpeg.tile_size == (64, 16)
    assert len(jpeg.segments) == jpeg.tiles_per_row * jpeg.tile_rows == 10 * 30
    assert assemble(jpeg.header, jpeg.segments) == encode(scene, 4)


def test_a_spliced_frame_is_the_whole_frames_jpeg(scene: np.ndarray) -> None:
    static = TiledJpeg.parse(encode(scene, 4))
    changed = scene.copy()
    changed[100:150, 200:260] = 255 - changed[100:150, 200:260]
    x0, y0, x1, y1 = 192, 96, 320, 160  # whole tiles holding the change
    patch = TiledJpeg.parse(encode(changed[y0:y1, x0:x1], 4))
    segments = list(static.segments)
    columns = (x1 - x0) // 64
    for k, segment in enumerate(patch.segments):
        row, column = divmod(k, columns)
        segments[static.tile_index(x0 // 64 + column, y0 // 16 + row)] = segment
    assert assemble(static.header, segments) == encode(changed, 4)


def test_boxes_encoded_at_once_splice_into_the_whole_frames_jpeg() -> None:
    """Boxes of whole tiles of different widths (one encode, stacked) and boxes cut by the
    frame's edges (a width and height that are no whole tiles: encoded alone)."""
    rng = np.random.default_rng(5)
    scene = cv2.GaussianBlur(rng.integers(0, 256, (470, 600, 3), dtype=np.uint8), (7, 7), 2.0)
    static = TiledJpeg.parse(encode(scene, restart_interval(600)))  # 38 MCUs a row: 2
    changed = scene.copy()
    boxes = []
    for x0, y0, x1, y1 in [
        (20, 30, 90, 50),
        (300, 200, 420, 260),
        (580, 5, 600, 40),
        (9, 455, 70, 470),
    ]:
        changed[y0:y1, x0:x1] = 255 - changed[y0:y1, x0:x1]
        tx0, ty0, tx1, ty1 = tile_box((x0, y0, x1, y1), static.tile_size, (600, 470))
        boxes.append((tx0, ty0, changed[ty0:ty1, tx0:tx1].copy()))
    assert splice_images(static, boxes, 90) == encode(changed, static.interval)


def test_a_window_decodes_alone(scene: np.ndarray) -> None:
    jpeg = TiledJpeg.parse(encode(scene, 4))
    whole_gray = cv2.imdecode(np.frombuffer(encode(scene, 4), np.uint8), cv2.IMREAD_GRAYSCALE)
    whole = cv2.imdecode(np.frombuffer(encode(scene, 4), np.uint8), cv2.IMREAD_COLOR)
    c0, c1, r0, r1 = 2, 5, 10, 14  # tile columns and MCU rows
    segments = [jpeg.segments[jpeg.tile_index(c, r)] for r in range(r0, r1) for c in range(c0, c1)]
    w, h = (c1 - c0) * 64, (r1 - r0) * 16
    data = assemble(jpeg.window_header(w, h), segments)
    gray = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    y0, x0 = r0 * 16, c0 * 64
    assert np.array_equal(gray, whole_gray[y0 : y0 + h, x0 : x0 + w])  # luma is block-exact
    colour = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    inner = np.s_[4:-4, 4:-4]  # chroma upsampling reads one chroma sample across the border
    assert np.array_equal(colour[inner], whole[y0 : y0 + h, x0 : x0 + w][inner])


def test_a_jpeg_without_restart_markers_is_one_segment(scene: np.ndarray) -> None:
    _, data = cv2.imencode(".jpg", scene)
    jpeg = TiledJpeg.parse(data.tobytes())
    assert len(jpeg.segments) == 1 and jpeg.interval == 0 and not jpeg.tiled


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"not a jpeg", "no SOI"),
        (b"\xff\xd8\xff\xc2\x00\x02", "baseline"),
    ],
)
def test_bad_bytes_say_what_is_wrong(data: bytes, words: str) -> None:
    with pytest.raises(JpegFormatError, match=words):
        TiledJpeg.parse(data)


def test_a_cut_frame_is_refused(scene: np.ndarray) -> None:
    with pytest.raises(JpegFormatError, match="EOI"):
        TiledJpeg.parse(encode(scene, 4)[:-100])
