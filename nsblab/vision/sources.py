"""Camera sources chosen by a config string; ``nsblab.vision.pairing`` pairs their frames.

Like python-can's interfaces, one ``CameraSource`` interface has a backend per kind of source and
the virtual camera is a first-class backend, so tests and the real lab run the same code:

=========================  ==========================================================
``0``, ``/dev/video2``      a V4L2 / USB camera through ``cv2.VideoCapture``
``rtsp://…``, ``http://…``  a network stream through ``cv2.VideoCapture``
``file://DIR``              replay of recorded frames: every image in a folder (sorted by
``file://GLOB``             name) or matched by a glob, optional ``?period=S&stamp=order|mtime
                            &loop=1&pace=1``
``sim://NAME``              frames of the virtual camera NAME, pushed (``SimSource.push``) or
                            pulled from a provider
=========================  ==========================================================

Every frame keeps its capture stamp (s): the wall clock right after the grab for live cameras,
``k·period`` (or the file's mtime) for replayed files, the simulation time for virtual cameras.
A frame that could not be had keeps its slot: ``Frame.image is None`` with the reason in
``Frame.error``.
"""

from __future__ import annotations

import glob
import os
import re
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs

import cv2
import numpy as np

from nsblab.config.schema import Camera
from nsblab.errors import UserError
from nsblab.vision.frames import FrameImage

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")


@dataclass(frozen=True)
class Frame:
    """One camera image with its capture stamp (s); ``image`` is HxWx3 uint8 BGR, a
    ``frames.FrameImage`` decoded as far as it is read, or None."""

    camera_id: str
    stamp: float
    image: np.ndarray | FrameImage | None
    error: str | None = None  # why there is no image (dropped, unreadable file, camera silent)
    origin: str | None = None  # where it came from (a file path), for messages


class CameraSource(ABC):
    """A stream of frames from one camera."""

    def __init__(self, camera_id: str) -> None:
        self.camera_id = camera_id

    @abstractmethod
    def read(self, timeout: float | None = None) -> Frame | None:
        """The next frame, waiting up to ``timeout`` s; None at the end or on timeout."""

    @property
    def ended(self) -> bool:
        """True once no more frames can come (end of a replay, device lost, closed)."""
        return False

    def close(self) -> None:  # noqa: B027 - most sources have nothing to release
        """Release the device; reading after close returns None."""

    def __enter__(self) -> CameraSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- live cameras ---------------------------------------------------------------------------


class CaptureSource(CameraSource):
    """A USB camera (index or /dev/videoN) or a network stream, through ``cv2.VideoCapture``."""

    def __init__(
        self,
        camera_id: str,
        target: int | str,
        width: int = 0,
        height: int = 0,
        latency_s: float = 0.0,
    ) -> None:
        super().__init__(camera_id)
        self.target = target
        self.latency_s = latency_s  # exposure → grab, from the lab file (cameras[].latency_s)
        self._capture = cv2.VideoCapture(target)
        if not self._capture.isOpened():
            raise UserError(f"camera {camera_id}: cannot open source {target!r}")
        if width and height:
            self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._lock = threading.Lock()
        self._failures = 0

    MAX_FAILED_GRABS = 25  # consecutive failed grabs before the device counts as lost

    @property
    def ended(self) -> bool:
        return self._capture is None or self._failures >= self.MAX_FAILED_GRABS

    def read(self, timeout: float | None = None) -> Frame | None:
        with self._lock:
            if self._capture is None or not self._capture.grab():
                self._failures += 1
                return None
            self._failures = 0
            # Right after the grab, less the camera's own latency: the exposure instant.
            stamp = time.time() - self.latency_s
            ok, image = self._capture.retrieve()
        if not ok or image is None:
            return Frame(self.camera_id, stamp, None, error="frame could not be decoded")
        return Frame(self.camera_id, stamp, _as_bgr(image), origin=str(self.target))

    def close(self) -> None:
        with self._lock:
            if self._capture is not None:
                self._capture.release()
                self._capture = None


# --- recorded frames ------------------------------------------------------------------------


class FileSource(CameraSource):
    """Replay of recorded images: a folder (sorted by name) or a glob.

    Stamps are ``start + k·period_s`` in file order, or each file's mtime with ``stamp="mtime"``.
    With ``pace`` the frames come out in real time (for feeding a live node); with ``loop`` the
    sequence repeats (stamps keep increasing). An unreadable or corrupt file yields a frame with
    no image and an ``error`` naming the file, not an exception.
    """

    def __init__(
        self,
        camera_id: str,
        pattern: str,
        period_s: float = 0.07,
        stamp: str = "order",
        loop: bool = False,
        pace: bool = False,
        start: float = 0.0,
    ) -> None:
        super().__init__(camera_id)
        if stamp not in ("order", "mtime"):
            raise UserError(
                f"camera {camera_id}: file source stamp must be order or mtime, got {stamp!r}"
            )
        self.paths = list_images(pattern)
        if not self.paths:
            raise UserError(f"camera {camera_id}: no images at {pattern!r}")
        self.period_s = period_s
        self.stamp_mode = stamp
        self.loop = loop
        self.pace = pace
        self.start = start
        self._index = 0
        self._t0: float | None = None
        self._closed = False

    @property
    def ended(self) -> bool:
        return self._closed or (not self.loop and self._index >= len(self.paths))

    def read(self, timeout: float | None = None) -> Frame | None:
        if self.ended:
            return None
        k = self._index
        path = self.paths[k % len(self.paths)]
        stamp = self._stamp(k, path)
        self._wait_until(k)
        self._index += 1
        image = read_image(path)
        if image is None:
            return Frame(
                self.camera_id, stamp, None, error=f"{path}: not a readable image", origin=path
            )
        return Frame(self.camera_id, stamp, image, origin=path)

    def _stamp(self, k: int, path: str) -> float:
        if self.stamp_mode == "mtime":
            lap = (k // len(self.paths)) * len(self.paths) * self.period_s
            try:
                return os.stat(path).st_mtime + lap
            except OSError:
                return self.start + k * self.period_s
        return self.start + k * self.period_s

    def _wait_until(self, k: int) -> None:
        if not self.pace:
            return
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        delay = self._t0 + k * self.period_s - now
        if delay > 0:
            time.sleep(delay)

    def close(self) -> None:
        self._closed = True


def list_images(pattern: str) -> list[str]:
    """Image files in a folder (natural name order) or matched by a glob."""
    if os.path.isdir(pattern):
        names = [os.path.join(pattern, n) for n in os.listdir(pattern)]
    else:
        names = glob.glob(pattern)
    files = [n for n in names if n.lower().endswith(IMAGE_SUFFIXES) and os.path.isfile(n)]
    return sorted(files, key=_natural_key)


def _natural_key(name: str) -> list[object]:
    """``frame-10.png`` after ``frame-9.png``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def read_image(path: str | Path) -> np.ndarray | None:
    """A BGR uint8 image from a file, or None when it cannot be read or decoded."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return None if image is None else _as_bgr(image)


def _as_bgr(image: np.ndarray) -> np.ndarray:
    """Grey, BGRA or 16-bit images → 8-bit BGR, which the detectors expect."""
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(image.max()), 1.0))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


# --- virtual cameras ------------------------------------------------------------------------


class SimSource(CameraSource):
    """Frames of a virtual camera: pushed by whoever renders them, or pulled from a provider.

    ``push(stamp, image)`` is the interface for the Zenoh ``sim/camera/{cam}`` subscriber (or any
    producer thread); a provider is a callable returning the next ``Frame`` (or None), e.g. one
    that renders the world with ``VirtualCamera.render``. Pushed frames wait in a short queue;
    when the reader falls behind the oldest is dropped, so latency stays bounded.
    """

    def __init__(
        self,
        camera_id: str,
        provider: Callable[[], Frame | None] | None = None,
        max_queue: int = 4,
        name: str | None = None,
    ) -> None:
        super().__init__(camera_id)
        self.name = name or camera_id  # the virtual camera whose frames these are (sim://NAME)
        self.provider = provider
        self._queue: deque[Frame] = deque(maxlen=max_queue)
        self._ready = threading.Condition()
        self._closed = False
        self.dropped = 0

    @property
    def ended(self) -> bool:
        return self._closed

    def push(
        self, stamp: float, image: np.ndarray | FrameImage | None, error: str | None = None
    ) -> None:
        """Hand over one frame: HxWx3 uint8 BGR, a ``FrameImage`` (bytes not decoded yet), or
        None for a dropped frame (``error`` says why)."""
        frame = Frame(self.camera_id, float(stamp), image, error=error)
        with self._ready:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(frame)
            self._ready.notify_all()

    def read(self, timeout: float | None = None) -> Frame | None:
        if self.provider is not None and not self._closed:
            return self.provider()
        with self._ready:
            if not self._ready.wait_for(lambda: self._queue or self._closed, timeout):
                return None
            return self._queue.popleft() if self._queue else None

    def close(self) -> None:
        with self._ready:
            self._closed = True
            self._ready.notify_all()


# --- choosing a source by its string --------------------------------------------------------


def open_source(camera: Camera, base_dir: str | Path | None = None) -> CameraSource:
    """The source a camera's config string names (see the module docstring for the forms).

    ``base_dir`` resolves relative ``file://`` paths (the config file's folder).
    """
    spec = camera.source.strip()
    if spec.isdigit():
        return CaptureSource(camera.id, int(spec), camera.width, camera.height, camera.latency_s)
    if spec.startswith("/dev/"):
        return CaptureSource(camera.id, spec, camera.width, camera.height, camera.latency_s)
    if re.match(r"^(rtsp|rtsps|http|https|udp|tcp)://", spec):
        return CaptureSource(camera.id, spec, latency_s=camera.latency_s)
    if spec.startswith("file://"):
        return _file_source(camera, spec[len("file://") :], base_dir)
    if spec.startswith("sim://"):
        name = spec[len("sim://") :]
        if not name:
            raise UserError(
                f"camera {camera.id}: sim:// needs a camera name, e.g. sim://{camera.id}"
            )
        return SimSource(camera.id, name=name)
    raise UserError(
        f"camera {camera.id}: unknown source {spec!r} (expected a device index, /dev/videoN, "
        "rtsp:// or http:// URL, file://DIR_OR_GLOB or sim://NAME)"
    )


def _file_source(camera: Camera, rest: str, base_dir: str | Path | None) -> FileSource:
    pattern, _, query = rest.partition("?")
    options = {k: v[-1] for k, v in parse_qs(query).items()}
    known = {"period", "stamp", "loop", "pace"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise UserError(
            f"camera {camera.id}: unknown file:// option(s) {unknown} (known: {sorted(known)})"
        )
    if base_dir is not None and not os.path.isabs(pattern):
        pattern = os.path.join(str(base_dir), pattern)
    try:
        period = float(options.get("period", camera.period_s))
    except ValueError:
        raise UserError(f"camera {camera.id}: file:// period must be a number of seconds") from None
    return FileSource(
        camera.id,
        pattern,
        period_s=period,
        stamp=options.get("stamp", "order"),
        loop=options.get("loop", "0") in ("1", "true", "yes"),
        pace=options.get("pace", "0") in ("1", "true", "yes"),
    )
