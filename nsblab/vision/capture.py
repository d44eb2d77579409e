"""``nsblab capture``: a still (or the mean of N frames) from one camera, with its capture stamp.

``nsblab capture --config LAB --camera ID --out FILE.png [--frames N] [--timeout S] [--json]``
opens the camera's configured source — a USB/V4L2 device or stream through OpenCV (with the
lab file's ``capture`` settings applied and read back), ``sim://NAME`` from the emulated lab's
``sim/camera/NAME`` frames, or ``file://`` — watches it for at least ``MIN_RATE_FRAMES``
frames, and writes the mean of the last N frames as a PNG whose text chunks carry the capture:
``nsblab:camera``, ``nsblab:stamp`` (ISO time and Unix seconds of the first averaged frame),
``nsblab:frames`` and ``nsblab:fps``.

Averaging N frames of independent sensor noise σ leaves σ/√N (accumulated in float64, then
rounded once). The rate is measured from the capture stamps, fps = (n − 1)/(t_last − t_first),
with the largest gap between frames beside it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import re
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from PIL.PngImagePlugin import PngInfo

from nsblab.bus.address import reach_overrides
from nsblab.bus.keys import Keys
from nsblab.bus.messages import CameraFrame
from nsblab.bus.session import Bus
from nsblab.config.loader import load_config, resolve_config_path
from nsblab.config.schema import Camera, CaptureSettings, Lab
from nsblab.errors import UserError
from nsblab.vision.node import frame_image
from nsblab.vision.sources import CameraSource, CaptureSource, Frame, SimSource, open_source

MIN_RATE_FRAMES = 5  # frames watched at least, so a single still still gets a measured rate
DEFAULT_TIMEOUT_S = 5.0

# Lab-file setting → (OpenCV property, value as OpenCV takes it).
PROPERTIES = {
    "fps": cv2.CAP_PROP_FPS,
    "auto_exposure": cv2.CAP_PROP_AUTO_EXPOSURE,
    "exposure": cv2.CAP_PROP_EXPOSURE,
    "gain": cv2.CAP_PROP_GAIN,
    "auto_white_balance": cv2.CAP_PROP_AUTO_WB,
    "white_balance_k": cv2.CAP_PROP_WB_TEMPERATURE,
    "autofocus": cv2.CAP_PROP_AUTOFOCUS,
    "focus": cv2.CAP_PROP_FOCUS,
}
V4L2_AUTO_EXPOSURE = {False: 1.0, True: 3.0}  # V4L2's menu: 1 manual, 3 aperture priority


@dataclass(frozen=True)
class CaptureReport:
    """What a camera delivered while watched."""

    camera: str
    frames: int  # with an image
    dropped: int  # without one (dropped, undecodable) or lost from a full queue
    size: tuple[int, int] | None  # (width, height) px
    first_stamp: float | None  # capture stamp (Unix s) of the first averaged frame
    fps: float | None  # from the capture stamps
    max_gap_s: float | None
    mean_grey: float | None
    contrast: float | None  # std of grey
    settings: dict[str, str] = field(default_factory=dict)  # "exposure": "asked 150, reads 150"
    averaged: int = 0


# --- opening a camera -------------------------------------------------------------------------


class SettingsCaptureSource(CaptureSource):
    """A ``CaptureSource`` with the lab file's capture settings applied and read back."""

    def __init__(self, camera: Camera, target: int | str) -> None:
        super().__init__(camera.id, target, camera.width, camera.height, camera.latency_s)
        self.settings = apply_settings(self._capture, camera.capture, camera.width, camera.height)


def apply_settings(
    capture: cv2.VideoCapture, settings: CaptureSettings, width: int, height: int
) -> dict[str, str]:
    """Set each configured property and read it back: what the camera made of each."""
    report = {}
    if settings.fourcc is not None:
        capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*settings.fourcc))
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)  # the format resets the size on V4L2
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        reads = fourcc_text(capture.get(cv2.CAP_PROP_FOURCC))
        report["fourcc"] = readback(settings.fourcc, reads, settings.fourcc == reads)
    for name, prop in PROPERTIES.items():
        asked = getattr(settings, name)
        if asked is None:
            continue
        value = V4L2_AUTO_EXPOSURE[asked] if name == "auto_exposure" else float(asked)
        capture.set(prop, value)
        reads = capture.get(prop)
        report[name] = readback(
            _text(asked), _text(reads), math.isclose(reads, value, abs_tol=1e-3)
        )
    return report


def readback(asked: str, reads: str, held: bool) -> str:
    return (
        f"asked {asked}, reads {reads}" if held else f"not supported by this camera (reads {reads})"
    )


def fourcc_text(code: float) -> str:
    value = int(code)
    return "".join(chr((value >> (8 * k)) & 0xFF) for k in range(4)).strip("\0") or "none"


def _text(value: object) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def device_path(camera: Camera) -> str | None:
    """The V4L2 device a source string names (``0`` is /dev/video0), else None."""
    spec = camera.source.strip()
    if spec.isdigit():
        return f"/dev/video{spec}"
    return spec if spec.startswith("/dev/") else None


def open_live(camera: Camera, lab: Lab, bus: Bus | None, config_dir: Path | None) -> CameraSource:
    """The camera's source, ready to read; ``bus`` feeds a sim:// source from ``sim/camera``.

    A device that is missing or not ours to open is a one-line UserError that says why.
    """
    spec = camera.source.strip()
    if spec.startswith("sim://"):
        source = open_source(camera, config_dir)
        assert isinstance(source, SimSource)
        if bus is None:
            raise UserError(f"camera {camera.id}: a sim:// camera needs the lab's bus")
        bus.subscribe(bus.keys.camera(source.name), CameraFrame, _pusher(source))
        return source
    device = device_path(camera)
    if device is not None:
        check_device(camera.id, device)
    if device is not None or re.match(r"^(rtsp|rtsps|http|https|udp|tcp)://", spec):
        target: int | str = int(spec) if spec.isdigit() else spec
        try:
            return SettingsCaptureSource(camera, target)
        except UserError:
            raise UserError(
                f"camera {camera.id}: {spec}: OpenCV cannot open it (not a capture device, or "
                "held by another process such as nsblab run?)"
            ) from None
    return open_source(camera, config_dir)


def check_device(camera_id: str, device: str) -> None:
    if not os.path.exists(device):
        raise UserError(
            f"camera {camera_id}: {device}: no such device (plugged in? v4l2-ctl --list-devices)"
        )
    if not os.access(device, os.R_OK | os.W_OK):
        raise UserError(
            f"camera {camera_id}: {device}: permission denied (add yourself to the video group: "
            "sudo usermod -aG video $USER, then log in again)"
        )


def _pusher(source: SimSource):
    def push(frame: CameraFrame, key: str) -> None:
        image = frame_image(frame)
        source.push(frame.stamp, image, None if image is not None else "undecodable image")

    return push


# --- watching it ------------------------------------------------------------------------------


def watch(
    source: CameraSource, frames: int, keep: int = 1, timeout_s: float = DEFAULT_TIMEOUT_S
) -> tuple[list[Frame], CaptureReport]:
    """Read ``frames`` frames with an image (waiting up to ``timeout_s`` for each, or until the
    source ends); the last ``keep`` of them and the report. Reads run in a thread, so a device
    that hangs in its grab cannot hang the caller."""
    got: queue.Queue[Frame] = queue.Queue()
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set() and not source.ended:
            frame = source.read(timeout=0.2)
            if frame is not None:
                got.put(frame)

    reader = threading.Thread(target=pump, name=f"capture-{source.camera_id}", daemon=True)
    reader.start()
    images: list[Frame] = []
    failed = 0
    deadline = time.monotonic() + timeout_s
    try:
        while len(images) < frames:
            try:
                frame = got.get(timeout=0.05)
            except queue.Empty:
                if not reader.is_alive() or time.monotonic() > deadline:
                    break  # the source ended, or went quiet for timeout_s
                continue
            deadline = time.monotonic() + timeout_s
            if frame.image is None:
                failed += 1
            else:
                images.append(frame)
    finally:
        stop.set()
        reader.join(1.0)
    kept = images[-keep:] if keep else []
    lost = getattr(source, "dropped", 0)
    return kept, report_of(source.camera_id, images, kept, failed + lost)


def report_of(
    camera_id: str, images: list[Frame], kept: list[Frame], dropped: int
) -> CaptureReport:
    if not images:
        return CaptureReport(camera_id, 0, dropped, None, None, None, None, None, None)
    stamps = np.array([f.stamp for f in images])
    gaps = np.diff(stamps)
    span = float(stamps[-1] - stamps[0])
    fps = (len(images) - 1) / span if len(images) > 1 and span > 0 else None
    grey = cv2.cvtColor(kept[-1].image, cv2.COLOR_BGR2GRAY)
    height, width = grey.shape
    return CaptureReport(
        camera=camera_id,
        frames=len(images),
        dropped=dropped,
        size=(width, height),
        first_stamp=kept[0].stamp,
        fps=fps,
        max_gap_s=float(gaps.max()) if len(gaps) else None,
        mean_grey=float(grey.mean()),
        contrast=float(grey.std()),
        averaged=len(kept),
    )


def mean_image(frames: list[Frame]) -> np.ndarray:
    """The per-pixel mean of the frames' images (float64 sum, one rounding): noise σ/√N."""
    total = np.zeros(frames[0].image.shape, np.float64)
    for frame in frames:
        total += frame.image
    return np.rint(total / len(frames)).astype(np.uint8)


# --- the still --------------------------------------------------------------------------------


def stamp_text(stamp: float) -> str:
    """``2026-12-16T17:20:16.123456+00:00 (1797441616.123456)``: ISO UTC, then Unix seconds."""
    when = datetime.fromtimestamp(stamp, tz=timezone.utc).isoformat(timespec="microseconds")
    return f"{when} ({stamp:.6f})"


def write_still(path: Path, image: np.ndarray, report: CaptureReport) -> None:
    """The still as PNG with the capture in its text chunks (``read_stamp`` reads it back)."""
    info = PngInfo()
    info.add_text("nsblab:camera", report.camera)
    if report.first_stamp is not None:
        info.add_text("nsblab:stamp", stamp_text(report.first_stamp))
    info.add_text("nsblab:frames", str(report.averaged))
    info.add_text("nsblab:fps", "" if report.fps is None else f"{report.fps:.3f}")
    try:
        Image.fromarray(np.ascontiguousarray(image[..., ::-1])).save(path, pnginfo=info)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write: {exc.strerror or exc}") from None


def read_stamp(path: str | Path) -> str | None:
    """The ``nsblab:stamp`` of a still written by ``nsblab capture``, or None."""
    try:
        with Image.open(path) as image:
            return image.info.get("nsblab:stamp")
    except OSError:
        return None


# --- the command ------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    capture = subparsers.add_parser(
        "capture",
        help="a still (or the mean of N frames) from one camera, with its capture stamp",
        description="Take a still from a camera's configured source — a USB/V4L2 camera with "
        "the lab file's capture settings (exposure, format…) applied where the camera allows, "
        "or sim://NAME from the running emulated lab — and write it as PNG with the capture "
        "stamp. The mean of --frames N frames beats sensor noise (σ/√N); the frame rate is "
        "measured from the capture stamps. Use it for the calibration images.",
    )
    capture.add_argument("--config", required=True, help="lab file or built-in name")
    capture.add_argument("--camera", required=True, help="camera id in the config")
    capture.add_argument("--out", required=True, type=Path, help="PNG file to write")
    capture.add_argument("--frames", type=int, default=1, help="frames to average (default 1)")
    capture.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds to wait for a frame (default {DEFAULT_TIMEOUT_S:g})",
    )
    capture.add_argument("--json", action="store_true", help="print the report as one JSON line")
    capture.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint of the lab (sim:// cameras; default: the running lab's)",
    )
    capture.set_defaults(func=run_capture)


def run_capture(args: argparse.Namespace) -> int:
    if args.frames < 1:
        raise UserError(f"--frames {args.frames}: must be at least 1")
    if not args.timeout > 0:
        raise UserError(f"--timeout {args.timeout}: must be positive (seconds)")
    if args.out.suffix.lower() != ".png":
        raise UserError(f"--out {args.out}: the still is a PNG (lossless, with its stamp)")
    lab = load_config(args.config)
    config_dir = resolve_config_path(args.config).resolve().parent
    camera = find_camera(lab, args.camera, args.config)
    with contextlib.ExitStack() as stack:
        bus = stack.enter_context(lab_bus(lab, args.connect)) if is_sim(camera) else None
        source = stack.enter_context(open_live(camera, lab, bus, config_dir))
        frames, report = watch(source, max(args.frames, MIN_RATE_FRAMES), args.frames, args.timeout)
    if not frames:
        raise UserError(no_frame(camera, lab, args.timeout))
    report = with_settings(report, camera, source)
    write_still(args.out, mean_image(frames), report)
    print(json.dumps(asdict(report)) if args.json else success_line(report, args.out))
    return 0


def is_sim(camera: Camera) -> bool:
    return camera.source.strip().startswith("sim://")


def lab_bus(lab: Lab, connect: list[str]) -> Bus:
    return Bus(lab, f"capture-{os.getpid()}", announce=False, **reach_overrides(lab, connect))


def find_camera(lab: Lab, camera_id: str, config: str) -> Camera:
    for camera in lab.cameras:
        if camera.id == camera_id:
            return camera
    known = ", ".join(c.id for c in lab.cameras) or "none"
    raise UserError(f"--camera {camera_id}: no such camera in {config} (cameras: {known})")


def with_settings(report: CaptureReport, camera: Camera, source: CameraSource) -> CaptureReport:
    if isinstance(source, SettingsCaptureSource):
        settings = source.settings
    else:
        asked = camera.capture.model_dump(exclude_none=True)
        settings = dict.fromkeys(asked, "n/a (virtual camera)" if is_sim(camera) else "n/a")
    return replace(report, settings=settings)


def no_frame(camera: Camera, lab: Lab, timeout_s: float) -> str:
    """Why there is no still, as one line naming the camera and where it was waited for."""
    if is_sim(camera):
        name = camera.source.strip()[len("sim://") :]
        key = Keys(lab.lab).camera(name)
        return (
            f"camera {camera.id}: no frame on {key} in {timeout_s:g} s "
            "(is the emulated lab running?)"
        )
    return (
        f"camera {camera.id}: {camera.source} opened but delivered no frame in {timeout_s:g} s "
        "(in use by another process, e.g. nsblab run? or a USB bandwidth limit: try "
        "capture.fourcc MJPG)"
    )


def success_line(report: CaptureReport, out: Path) -> str:
    width, height = report.size or (0, 0)
    stamp = stamp_text(report.first_stamp) if report.first_stamp is not None else "unstamped"
    what = "1 frame" if report.averaged == 1 else f"{report.averaged} frames averaged"
    rate = (
        f"{report.fps:.1f} fps measured (period {1 / report.fps:.3f} s, max gap "
        f"{report.max_gap_s:.3f} s)"
        if report.fps
        else "rate not measured"
    )
    settings = "; ".join(f"{k} {v}" for k, v in report.settings.items()) or "no capture settings"
    dropped = f", {report.dropped} dropped" if report.dropped else ""
    return (
        f"{report.camera}: {what}, {width}×{height}, captured {stamp}, {rate}{dropped}, "
        f"{settings} → {out}"
    )
