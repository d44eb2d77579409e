"""``nsblab check``: the lab checked cold, before its mission — one line per thing it needs.

The check runs while the lab is *not* running and opens the robots' links and the cameras
itself: an rfcomm tty read by two processes splits its bytes between them, a V4L2 device streams
to one process at a time, and an e-stop sent into a running mission would stop it. So it first
asks who is alive on the bus and refuses in one line while a driver, vision or controller node of
the lab is (an emulator is fine: it stands in for the hardware).

Every line is ``ok``, ``FAIL`` or ``skip`` (not judged because a line it depends on failed; the
detail names that line), so one fault turns one line red:

- ``zenoh session`` and one line per Zenoh endpoint of the lab file (a TCP connect within
  ``ZENOH_CONNECT_TIMEOUT_S``; a listen endpoint must be free to bind);
- ``link robot N``: the link opens and answers ``B`` within ``LINK_TIMEOUT_S`` (3 tries), then
  ``H`` (the position counters: both 0 after a power-up) and ``D,0,0`` — never a move. The probes
  run concurrently in daemon threads with a hard deadline (a Bluetooth ``open()`` of a robot that
  is off blocks for the page timeout, about 5 s);
- ``camera ID``: frames over the window at ≥ ``FPS_FRACTION`` of the camera's rate (capture
  stamps: fps = (n − 1)/(t_last − t_first)), no gap of ``MAX_GAP_PERIODS`` periods, the
  configured size, a mean grey level in ``GREY_RANGE`` and a spread (std) ≥ ``MIN_CONTRAST``;
- ``calibration ID``: the file loads, was fitted for this camera at its size, its residuals
  are within ``CALIBRATION_LIMITS`` with ``MIN_CALIBRATION_MARKERS`` used and no outlier, and it
  is not older than ``MAX_CALIBRATION_AGE_DAYS`` (its ``created`` stamp);
- ``marker robot N``: in the newest frame of each usable camera (camera and calibration green),
  seen by at least one, not twice in one image, the cameras agreeing within
  ``vision.disagreement_warn_m``, inside the arena (+ ``leave_margin_m``);
- ``target``: seen by a usable camera, inside the arena;
- ``e-stop``: the driver's own code (``DriverNode``, in this process, on this process's one
  session: Zenoh peers do not forward between two others) drives the robots whose link is green;
  an e-stop is sent as ``nsblab estop`` sends it; each robot's state must say ``e-stop`` within
  ``ESTOP_ACK_S`` of the first put and its ``E`` reply be 0,0. The latch lives only here.

Exit code 0 when every line is ok, 1 otherwise, 2 for bad input (``UserError``).
"""

from __future__ import annotations

import argparse
import datetime
import errno
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from nsblab.bus import address
from nsblab.bus.connection import BusError
from nsblab.bus.estop import send_estop
from nsblab.bus.messages import CameraFrame, EStop, RobotState
from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Camera, Lab, Robot
from nsblab.errors import UserError
from nsblab.system.nodes import parse_robot_ids

Status = Literal["ok", "FAIL", "skip"]
SECTIONS = ("zenoh", "links", "cameras", "markers", "estop")
NEEDS = {"estop": ("links",), "markers": ("cameras",)}  # a section runs what it judges on

ALIVE_WAIT_S = 0.5  # for the liveliness tokens of a running lab to arrive
RUNNING_NODES = ("driver", "vision", "controller")  # any of these alive: the lab is running
LINK_DEADLINE_S = 8.0
LINK_TIMEOUT_S = 0.3  # B must answer within it (3 tries)
ZENOH_CONNECT_TIMEOUT_S = 1.0
FPS_FRACTION = 0.8
MAX_GAP_PERIODS = 3.0
GREY_RANGE = (20.0, 235.0)
MIN_CONTRAST = 8.0
# What a good calibration is (docs/real-lab.md, section 7): about 3× the emulator's own fit.
CALIBRATION_LIMITS = {"rms_px": 1.0, "max_px": 2.5, "rms_mm": 2.0, "max_mm": 5.0}
MIN_CALIBRATION_MARKERS = 8
MAX_CALIBRATION_AGE_DAYS = 180.0  # a camera's mount settles and drifts: calibrate twice a year
DRIVER_UP_S = 3.0  # the in-process driver's links up again after the probes closed them
ESTOP_ACK_S = 1.5


@dataclass(frozen=True)
class Line:
    """One line of the table: what was checked (e.g. ``link robot 3``), its state, why."""

    item: str
    status: Status
    detail: str


def ok(item: str, detail: str) -> Line:
    return Line(item, "ok", detail)


def fail(item: str, detail: str) -> Line:
    return Line(item, "FAIL", detail)


def skip(item: str, detail: str) -> Line:
    return Line(item, "skip", detail)


# --- the check ------------------------------------------------------------------------------


def run_check(
    lab: Lab,
    config_dir: Path,
    window_s: float = 3.0,
    only: Iterable[str] | None = None,
    robots: list[int] | None = None,
) -> list[Line]:
    """Every line of the check (see the module docstring); UserError if the lab is running.

    ``robots``: the links (and e-stop) of these robots only, e.g. a Bluetooth gateway's."""
    sections = expand_sections(only)
    bus, session_line = open_check_bus(lab)
    lines = [session_line]
    # Without the lab's session, the e-stop line still runs the driver on a local one: what it
    # checks (the driver's code, the links) does not need the network.
    local = bus or local_bus(lab)
    try:
        if bus is not None:
            refuse_if_running(lab, bus)
        links = LinkProbes(lab, robots) if "links" in sections else None
        endpoints = Background(lambda: zenoh_endpoint_lines(lab)) if "zenoh" in sections else None
        cameras = []
        if "cameras" in sections:
            cameras = check_cameras(lab, config_dir, bus, window_s, "markers" in sections)
        if endpoints is not None:
            lines += endpoints.result()
        link_lines = links.lines() if links is not None else []
        lines += link_lines + cameras
        if "estop" in sections:
            lines.append(estop_line(lab, local, link_lines))
    finally:
        if local is not None:
            local.close()
    return lines


def expand_sections(only: Iterable[str] | None) -> set[str]:
    """The sections to run: all, or those asked for and the ones they judge on."""
    if only is None:
        return set(SECTIONS)
    asked = set(only)
    unknown = sorted(asked - set(SECTIONS))
    if unknown or not asked:
        raise UserError(f"--only: unknown section(s) {unknown}; known: {', '.join(SECTIONS)}")
    return asked | {need for s in asked for need in NEEDS.get(s, ())}


def robots_of(link_lines: list[Line], green: bool) -> list[int]:
    """The robots whose link line is (``green``) or is not ok."""
    return [int(line.item.split()[-1]) for line in link_lines if (line.status == "ok") == green]


# --- zenoh ----------------------------------------------------------------------------------


def session_overrides(lab: Lab) -> dict[str, Any]:
    """How the check's session reaches the lab: a claimed hub on this machine, else the lab
    file's connect endpoints — never its listen endpoints, which belong to the lab's nodes."""
    try:
        reach = address.reach_overrides(lab)
    except address.LabNotRunning:
        reach = {}  # real links and cameras need no peer
    if "connect" in reach:
        return reach
    return {"connect": list(lab.zenoh.connect), "listen": [], "replace_endpoints": True}


def open_check_bus(lab: Lab) -> tuple[Bus | None, Line]:
    overrides = session_overrides(lab)
    try:
        bus = Bus(lab, f"check-{os.getpid()}", announce=False, **overrides)
    except BusError as exc:
        return None, fail("zenoh session", str(exc))
    where = ", ".join(overrides["connect"]) or "no endpoint (this machine only)"
    return bus, ok("zenoh session", f"{lab.zenoh.mode} session opened, connecting to {where}")


def local_bus(lab: Lab) -> Bus | None:
    """A session of this process alone (a peer with no endpoints), or None if even that fails."""
    try:
        return Bus(
            lab,
            f"check-{os.getpid()}",
            announce=False,
            mode="peer",
            connect=[],
            listen=[],
            replace_endpoints=True,
        )
    except BusError:
        return None


def refuse_if_running(lab: Lab, bus: Bus) -> None:
    """UserError in one line when a node that owns links or cameras (or would latch the
    e-stop) is alive."""
    alive: set[str] = set()
    lock = threading.Lock()

    def on_alive(node: str, up: bool) -> None:
        with lock:
            (alive.add if up else alive.discard)(node)

    bus.watch_alive(on_alive)
    time.sleep(ALIVE_WAIT_S)
    with lock:
        running = sorted(n for n in alive if n.startswith(RUNNING_NODES))
    if running:
        raise UserError(
            f"lab {lab.lab} is running ({', '.join(running)} alive): nsblab check opens the "
            "links and cameras itself; stop nsblab run first, or watch it with nsblab monitor"
        )


def zenoh_endpoint_lines(lab: Lab) -> list[Line]:
    lines = [endpoint_line(e, connect=True) for e in lab.zenoh.connect]
    return lines + [endpoint_line(e, connect=False) for e in lab.zenoh.listen]


def endpoint_line(endpoint: str, connect: bool) -> Line:
    """A connect endpoint answers a TCP connect; a listen endpoint can be bound here."""
    item = f"zenoh {endpoint}"
    scheme, _, rest = endpoint.partition("/")
    host, _, port_text = rest.split("#")[0].rpartition(":")
    if scheme not in ("tcp", "tls") or not host or not port_text.isdigit():
        return skip(item, f"not probed: only tcp/ and tls/HOST:PORT are ({scheme}/ here)")
    host, port = host.strip("[]"), int(port_text)
    if connect:
        return _connect_line(item, host, port)
    return _bind_line(item, host, port)


def _connect_line(item: str, host: str, port: int) -> Line:
    started = time.perf_counter()
    try:
        with socket.create_connection((host, port), timeout=ZENOH_CONNECT_TIMEOUT_S):
            pass
    except TimeoutError:
        return fail(
            item, f"timed out after {ZENOH_CONNECT_TIMEOUT_S:.0f} s (router down? firewall?)"
        )
    except ConnectionRefusedError:
        return fail(item, "connection refused (is the router or the lab's hub running there?)")
    except OSError as exc:
        return fail(item, f"cannot connect: {exc.strerror or exc}")
    return ok(item, f"TCP connect in {1000 * (time.perf_counter() - started):.0f} ms")


def _bind_line(item: str, host: str, port: int) -> Line:
    if port == 0:
        return ok(item, "listen endpoint on any free port")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family) as probe:
            probe.bind((host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return fail(item, "listen endpoint in use by another process")
        return fail(item, f"cannot listen there: {exc.strerror or exc}")
    return ok(item, "listen endpoint free")


# --- links ----------------------------------------------------------------------------------


class LinkProbes:
    """Every robot's link probed at once, each in a daemon thread: a probe still blocked in
    ``open()`` at the deadline is reported and left behind (the process does not join it)."""

    def __init__(self, lab: Lab, robot_ids: list[int] | None = None) -> None:
        self.robots = [r for r in lab.robots if robot_ids is None or r.id in robot_ids]
        self.deadline = time.monotonic() + LINK_DEADLINE_S
        self.results: dict[int, Line] = {}
        self._threads = [
            threading.Thread(target=self._run, args=(r,), name=f"check-robot-{r.id}", daemon=True)
            for r in self.robots
        ]
        for thread in self._threads:
            thread.start()

    def _run(self, robot: Robot) -> None:
        self.results[robot.id] = link_line(robot)

    def lines(self) -> list[Line]:
        for thread in self._threads:
            thread.join(max(0.0, self.deadline - time.monotonic()))
        return [
            self.results.get(r.id)
            or fail(
                f"link robot {r.id}",
                f"no answer in {LINK_DEADLINE_S:.0f} s: Bluetooth connect still pending: robot "
                "off, out of range or not paired?",
            )
            for r in self.robots
        ]


def link_line(robot: Robot) -> Line:
    """Open the link, ``B`` (version and round trip), ``H`` (counters), then stop and close."""
    from nsblab.driver.client import DriverError, Khepera
    from nsblab.driver.link import LinkError, PortOpenError

    item = f"link robot {robot.id}"
    client = Khepera(robot, name=f"robot {robot.id}", timeout_s=LINK_TIMEOUT_S, retries=2)
    try:
        started = time.perf_counter()
        bios, proto = client.connect()
        rtt_ms = 1000 * (time.perf_counter() - started)
        counters = client.read_position()
        rebooted = any(e.kind == "reboot" for e in client.events())
    except PortOpenError as exc:
        return fail(item, f"{exc.url}: {exc.what}{_open_hint(exc)}")
    except (DriverError, LinkError) as exc:
        return fail(item, f"{exc.url}: {exc.what}: robot off, out of range or not paired?")
    finally:
        client.close(stop=True)
    return ok(item, _link_detail(bios, proto, rtt_ms, counters, rebooted))


def _open_hint(exc: Exception) -> str:
    cause = exc.__cause__
    code = getattr(cause, "errno", None)
    text = str(cause).lower()
    if code == errno.EACCES or "permission denied" in text:
        return " (add yourself to the dialout group: sudo usermod -aG dialout $USER, log in again)"
    if code == errno.ENOENT or "no such file" in text:
        return " (no such device: sudo rfcomm bind N ADDRESS 1? see docs/real-lab.md)"
    return ""


def _link_detail(
    bios: str, proto: str, rtt_ms: float, counters: tuple[int, int], rebooted: bool
) -> str:
    parts = [f"b,{bios},{proto} in {rtt_ms:.0f} ms", f"counters {counters[0]},{counters[1]}"]
    if counters == (0, 0):
        parts[-1] += " (powered up since the last run)"
    if rebooted:
        parts.append("reboot banner seen")
    parts.append("battery not readable over serial")
    return "; ".join(parts)


# --- cameras, calibrations, markers, target -------------------------------------------------


@dataclass
class CameraWatch:
    """What one camera delivered over the window: capture stamps and the newest image."""

    camera: Camera
    stamps: list[float] = field(default_factory=list)
    last: Any = None  # the newest frame, decoded at the end (a CameraFrame or an image)
    error: str | None = None  # the source could not be opened
    unjudged: str | None = None  # why the camera could not be watched at all (a skip)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, stamp: float, last: Any) -> None:
        with self.lock:
            self.stamps.append(stamp)
            self.last = last


def check_cameras(
    lab: Lab, config_dir: Path, bus: Bus | None, window_s: float, markers: bool
) -> list[Line]:
    """The camera and calibration lines, then (``markers``) the marker and target lines."""
    watches = [CameraWatch(c) for c in lab.cameras]
    stop = threading.Event()
    window_end = time.monotonic() + window_s
    readers = [start_watch(w, lab, bus, config_dir, stop) for w in watches]
    calibrations = {c.id: load_calibration(c, config_dir) for c in lab.cameras}
    time.sleep(max(0.0, window_end - time.monotonic()))
    stop.set()
    for reader in readers:
        reader.join(2.0)
    images = {w.camera.id: newest_image(w) for w in watches}
    camera_lines = [camera_line(w, images[w.camera.id], window_s) for w in watches]
    calibration_lines = [calibration_line(c, calibrations[c.id]) for c in lab.cameras]
    lines = [*camera_lines, *calibration_lines]
    if markers:
        usable = [
            c.id
            for c, cam, cal in zip(lab.cameras, camera_lines, calibration_lines, strict=True)
            if cam.status == "ok" and cal.status == "ok"
        ]
        lines += locate_lines(lab, usable, {c: calibrations[c][0] for c in usable}, images)
    return lines


def start_watch(
    watch: CameraWatch, lab: Lab, bus: Bus | None, config_dir: Path, stop: threading.Event
) -> threading.Thread:
    """Collect the camera's frames until ``stop``, in a thread of its own: a virtual camera's
    from its bus key (decoding only the newest at the end), a real one's from its source with
    the lab file's capture settings, as ``nsblab capture`` opens it."""
    if watch.camera.source.startswith("sim://"):
        target, args = _read_bus, (watch, bus, stop)
    else:
        target, args = _read_source, (watch, lab, config_dir, stop)
    thread = threading.Thread(target=target, args=args, name=f"check-{watch.camera.id}")
    thread.daemon = True  # a device hung in its grab must not hold the process
    thread.start()
    return thread


def _read_bus(watch: CameraWatch, bus: Bus | None, stop: threading.Event) -> None:
    if bus is None:
        watch.unjudged = "not judged: no zenoh session to receive sim:// frames on (see its line)"
        return
    key = bus.keys.camera(watch.camera.id)
    subscriber = bus.subscribe(key, CameraFrame, lambda f, _k: watch.add(f.stamp, f))
    stop.wait()
    subscriber.close()


def _read_source(watch: CameraWatch, lab: Lab, config_dir: Path, stop: threading.Event) -> None:
    from nsblab.vision.capture import open_live

    try:
        source = open_live(watch.camera, lab, None, config_dir)
    except UserError as exc:
        watch.error = str(exc)
        return
    with source:
        while not stop.is_set() and not source.ended:
            frame = source.read(timeout=0.2)
            if frame is not None and frame.image is not None:
                watch.add(frame.stamp, frame.image)


def newest_image(watch: CameraWatch) -> np.ndarray | None:
    from nsblab.vision.node import frame_image

    with watch.lock:
        last = watch.last
    if isinstance(last, CameraFrame):
        return frame_image(last)
    return last


def camera_line(watch: CameraWatch, image: np.ndarray | None, window_s: float) -> Line:
    camera = watch.camera
    item = f"camera {camera.id}"
    if watch.unjudged is not None:
        return skip(item, watch.unjudged)
    if watch.error is not None:
        return fail(item, watch.error)
    stamps = sorted(watch.stamps)
    if not stamps or image is None:
        return fail(item, f"no frame in {window_s:.1f} s{_silent_hint(camera)}")
    want = 1.0 / camera.period_s
    fps = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    gap = float(np.max(np.diff(stamps))) if len(stamps) > 1 else window_s
    grey, contrast = grey_level(image)
    size = (image.shape[1], image.shape[0])
    problems = []
    if fps < FPS_FRACTION * want:
        problems.append(f"{fps:.1f} fps, period {camera.period_s} s wants {want:.1f}")
    if gap >= MAX_GAP_PERIODS * camera.period_s:
        problems.append(f"a {gap:.2f} s gap between frames")
    if size != (camera.width, camera.height):
        problems.append(f"{size[0]}×{size[1]} frames, configured {camera.width}×{camera.height}")
    if not GREY_RANGE[0] <= grey <= GREY_RANGE[1] or contrast < MIN_CONTRAST:
        problems.append(_exposure_problem(grey, contrast))
    measured = f"{len(stamps)} frames, {fps:.1f} fps, max gap {gap:.2f} s"
    if problems:
        return fail(item, "; ".join(problems) + f" ({measured})")
    return ok(
        item, f"{measured}, {size[0]}×{size[1]}, grey {grey:.0f}/255, contrast {contrast:.0f}"
    )


def _silent_hint(camera: Camera) -> str:
    if camera.source.startswith("sim://"):
        return f" on sim/camera/{camera.id} (is the emulated lab running?)"
    return " (in use by another process? unplugged? a USB bandwidth limit?)"


def grey_level(image: np.ndarray) -> tuple[float, float]:
    """Mean and standard deviation of the grey level (0..255), on every 4th pixel."""
    sample = image[::4, ::4].astype(np.float32)
    grey = sample.mean(axis=2) if sample.ndim == 3 else sample
    return float(grey.mean()), float(grey.std())


def _exposure_problem(grey: float, contrast: float) -> str:
    if grey < GREY_RANGE[0]:
        return (
            f"dark: mean grey {grey:.0f}/255, contrast {contrast:.1f} (lens cap? lights? exposure?)"
        )
    if grey > GREY_RANGE[1]:
        return f"overexposed: mean grey {grey:.0f}/255, contrast {contrast:.1f} (exposure? gain?)"
    return f"flat image: contrast {contrast:.1f} < {MIN_CONTRAST:.0f} (lens covered? out of focus?)"


CalibrationResult = tuple[Any, list[str]]  # (the CameraCalibration or None, its problems)


def load_calibration(camera: Camera, config_dir: Path) -> CalibrationResult:
    from nsblab.vision.calibration import CameraCalibration

    if camera.calibration is None:
        return None, ["no calibration file (set its calibration: path; see nsblab calibrate)"]
    path = Path(camera.calibration)
    path = path if path.is_absolute() else config_dir / path
    try:
        calibration = CameraCalibration.load(path)
    except UserError as exc:
        return None, [str(exc)]
    problems = calibration_problems(camera, calibration)
    age = calibration_age_days(path)
    if age is not None and age > MAX_CALIBRATION_AGE_DAYS:
        problems.append(f"stale: calibrated {age:.0f} days ago (max {MAX_CALIBRATION_AGE_DAYS:g})")
    return calibration, problems


def calibration_problems(camera: Camera, calibration: Any) -> list[str]:
    """What is wrong with a loaded calibration for this camera (empty: good)."""
    problems = []
    if calibration.camera_id != camera.id:
        problems.append(f"written for camera {calibration.camera_id}")
    if tuple(calibration.image_size) != (camera.width, camera.height):
        w, h = calibration.image_size
        problems.append(f"fitted at {w}×{h}, camera is {camera.width}×{camera.height}")
    for figure, limit in CALIBRATION_LIMITS.items():
        value = getattr(calibration, figure)
        if value > limit:
            name, unit = figure.split("_")
            problems.append(f"{name} {value:.2f} {unit} > {limit:g}")
    if len(calibration.markers_used) < MIN_CALIBRATION_MARKERS:
        used = len(calibration.markers_used)
        problems.append(f"{used} reference markers used (at least {MIN_CALIBRATION_MARKERS})")
    if calibration.outliers:
        refs = ", ".join(str(i) for i in calibration.outliers)
        problems.append(f"outliers: re-measure ref {refs}")
    return problems


def calibration_age_days(path: Path) -> float | None:
    """Days since the file's ``created`` stamp (None when it has none, or not ISO 8601)."""
    try:
        created = yaml.safe_load(path.read_text(encoding="utf-8")).get("created")
        when = datetime.datetime.fromisoformat(str(created))
    except (OSError, ValueError, AttributeError, yaml.YAMLError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    now = datetime.datetime.now(datetime.timezone.utc)
    return (now - when).total_seconds() / 86400


def calibration_line(camera: Camera, result: CalibrationResult) -> Line:
    calibration, problems = result
    item = f"calibration {camera.id}"
    if problems:
        return fail(item, "; ".join(problems))
    return ok(
        item,
        f"rms {calibration.rms_px:.2f} px (max {calibration.max_px:.2f}), "
        f"{calibration.rms_mm:.2f} mm; {len(calibration.markers_used)} markers",
    )


def locate_lines(
    lab: Lab, usable: list[str], calibrations: dict[str, Any], images: dict[str, Any]
) -> list[Line]:
    """One line per robot's marker and one for the target, from the usable cameras' newest
    frames located together."""
    unusable = [c.id for c in lab.cameras if c.id not in usable]
    if not usable:
        why = f"no usable camera (camera and calibration lines of {', '.join(unusable)})"
        return [skip(f"marker robot {r.id}", why) for r in lab.robots] + [skip("target", why)]
    located = locate(lab, usable, calibrations, images)
    lines = [marker_line(lab, r, located, usable, unusable) for r in lab.robots]
    return [*lines, target_line(lab, located, usable, unusable)]


def locate(lab: Lab, usable: list[str], calibrations: dict[str, Any], images: dict[str, Any]):
    from nsblab.vision.localizer import Localizer
    from nsblab.vision.sources import Frame

    cameras = [c for c in lab.cameras if c.id in usable]
    frames = [Frame(c, 0.0, images[c]) for c in usable]
    with Localizer(lab.model_copy(update={"cameras": cameras}), calibrations) as localizer:
        return localizer.locate(frames)


def marker_line(lab: Lab, robot: Robot, located, usable: list[str], unusable: list[str]) -> Line:
    item = f"marker robot {robot.id}"
    # Two markers with one id far apart: the localizer drops the robot and says why.
    about = [
        w
        for w in located.warnings
        if w.startswith(f"robot {robot.id}:") and w.endswith("robot not located")
    ]
    twice = [w for w in located.warnings if f"marker {robot.marker_id} seen" in w]
    if twice:
        return fail(item, twice[0])
    seen = located.robot(robot.id)
    if seen is None:
        if about:
            return fail(item, about[0].split(": ", 1)[1])
        where = f"not seen by {', '.join(usable)}"
        if unusable:
            return skip(item, f"{where}; {', '.join(unusable)} not usable (see its lines)")
        return fail(item, f"{where} (covered? marker id {robot.marker_id} printed and fitted?)")
    by = ", ".join(seen.cameras)
    if seen.disagreement_m > lab.vision.disagreement_warn_m:
        return fail(
            item,
            f"{' and '.join(seen.cameras)} disagree by {seen.disagreement_m * 1000:.0f} mm "
            f"(> {lab.vision.disagreement_warn_m * 1000:.0f} mm): recalibrate "
            f"{' or '.join(seen.cameras)}",
        )
    place = f"at ({seen.x:.2f}, {seen.y:.2f}) m"
    if not inside_arena(lab, seen.x, seen.y, lab.arena.leave_margin_m):
        return fail(item, f"{place}: outside the {_arena(lab)} arena")
    agree = (
        f", agreeing within {seen.disagreement_m * 1000:.1f} mm" if len(seen.cameras) > 1 else ""
    )
    return ok(item, f"{place}, θ {math.degrees(seen.theta):.0f}°, seen by {by}{agree}")


def target_line(lab: Lab, located, usable: list[str], unusable: list[str]) -> Line:
    target = located.target
    if target is None:
        if unusable:
            return skip(
                "target", f"not seen by {', '.join(usable)}; {', '.join(unusable)} not usable"
            )
        return fail("target", "not seen (yellow disc in the arena? vision.target_hsv)")
    place = f"at ({target.x:.2f}, {target.y:.2f}) m"
    if not inside_arena(lab, target.x, target.y, 0.0):
        return fail("target", f"{place}: outside the {_arena(lab)} arena")
    return ok("target", f"{place}, seen by {', '.join(target.cameras)}")


def inside_arena(lab: Lab, x: float, y: float, margin: float) -> bool:
    a = lab.arena
    return -margin <= x <= a.width_m + margin and -margin <= y <= a.height_m + margin


def _arena(lab: Lab) -> str:
    return f"{lab.arena.width_m:g} × {lab.arena.height_m:g} m"


# --- e-stop ---------------------------------------------------------------------------------


def estop_line(lab: Lab, bus: Bus | None, link_lines: list[Line]) -> Line:
    """The driver's code drives the robots whose link is green; an e-stop is sent; each must
    acknowledge it on its state and be at rest (``E`` = 0,0)."""
    robots, left_out = robots_of(link_lines, green=True), robots_of(link_lines, green=False)
    if bus is None:
        return skip("e-stop", "not judged: no zenoh session, not even a local one (see its line)")
    if not robots:
        return skip("e-stop", "not judged: no robot's link is green")
    line = _estop_round(lab, bus, robots)
    if left_out and line.status == "ok":
        names = ", ".join(str(r) for r in left_out)
        return ok("e-stop", f"{line.detail}; robot(s) {names} skipped (link not green)")
    return line


def _estop_round(lab: Lab, bus: Bus, robots: list[int]) -> Line:
    from nsblab.driver.node import DriverNode

    states = StateLog()
    bus.subscribe(bus.keys.state_all, RobotState, states.add)
    driver = DriverNode(lab, bus, robot_ids=robots)
    driver.start()
    try:
        up = states.wait(lambda s: s.link == "up", robots, DRIVER_UP_S)
        if set(up) != set(robots):
            down = ", ".join(str(r) for r in robots if r not in up)
            return fail("e-stop", f"the driver did not bring robot(s) {down} up in {DRIVER_UP_S} s")
        sent = time.monotonic()
        publisher = bus.publisher(bus.keys.estop, EStop)
        send_estop(publisher, True, by="nsblab check", reason="nsblab check: e-stop path")
        acked = states.wait(lambda s: s.stopped == "e-stop", robots, ESTOP_ACK_S, since=sent)
        unacked = [r for r in robots if r not in acked]
        if unacked:
            names = ", ".join(str(r) for r in unacked)
            return fail("e-stop", f"robot(s) {names} did not acknowledge in {ESTOP_ACK_S} s")
        moving = still_turning(lab, driver)
        if moving:
            return fail("e-stop", "; ".join(moving))
        slowest = max(acked[r] for r in robots) - sent
        return ok("e-stop", f"acknowledged by robot(s) {_ids(robots)} in {slowest:.2f} s, E 0,0")
    finally:
        driver.stop()


def still_turning(lab: Lab, driver: Any) -> list[str]:
    from nsblab.driver.client import DriverError
    from nsblab.khepera.units import speed_to_units

    moving = []
    for robot_id, worker in driver.workers.items():
        robot = lab.robot(robot_id)
        try:
            left, right = worker.client.read_speed()
        except DriverError as exc:
            moving.append(f"robot {robot_id}: E unanswered ({exc.what})")
            continue
        units = tuple(speed_to_units(v, robot, physical=True) for v in (left, right))
        if units != (0, 0):
            moving.append(f"robot {robot_id} still turning (E {units[0]},{units[1]})")
    return moving


class StateLog:
    """The robot states this process's driver published: when each robot first met a test."""

    def __init__(self) -> None:
        self._states: list[tuple[float, RobotState]] = []
        self._lock = threading.Lock()

    def add(self, state: RobotState, key: str) -> None:
        with self._lock:
            self._states.append((time.monotonic(), state))

    def wait(
        self,
        test: Callable[[RobotState], bool],
        robots: list[int],
        timeout_s: float,
        since: float = 0.0,
    ) -> dict[int, float]:
        """Robot → the arrival time of its first state meeting ``test`` after ``since``."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                met: dict[int, float] = {}
                for at, state in self._states:
                    if at >= since and state.robot in robots and test(state):
                        met.setdefault(state.robot, at)
            if len(met) == len(robots) or time.monotonic() >= deadline:
                return met
            time.sleep(0.01)


def _ids(robots: list[int]) -> str:
    return ", ".join(str(r) for r in robots)


# --- threads --------------------------------------------------------------------------------


class Background:
    """A function run in a daemon thread; ``result()`` waits for its value."""

    def __init__(self, call: Callable[[], Any]) -> None:
        self._value: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(call,), daemon=True)
        self._thread.start()

    def _run(self, call: Callable[[], Any]) -> None:
        try:
            self._value = call()
        except BaseException as exc:  # re-raised in the caller's thread
            self._error = exc

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


# --- output ---------------------------------------------------------------------------------

_COLOURS = {"ok": "\033[32m", "FAIL": "\033[31m", "skip": "\033[90m"}
_RESET = "\033[0m"


def exit_code(lines: list[Line]) -> int:
    return 0 if all(line.status == "ok" for line in lines) else 1


def render(lines: list[Line], color: bool) -> str:
    """One table: item, state (green, red or grey on a terminal), detail."""
    width = max(len(line.item) for line in lines)
    rows = []
    for line in lines:
        status = f"{line.status:<4}"
        if color:
            status = f"{_COLOURS[line.status]}{status}{_RESET}"
        rows.append(f"{line.item:<{width}}  {status}  {line.detail}")
    return "\n".join(rows)


def summary(lines: list[Line], seconds: float) -> str:
    failed = sum(line.status == "FAIL" for line in lines)
    skipped = sum(line.status == "skip" for line in lines)
    if not failed and not skipped:
        return f"{len(lines)} lines, all ok in {seconds:.1f} s: ready for a mission"
    return f"{len(lines)} lines: {failed} FAIL, {skipped} skip in {seconds:.1f} s: not ready"


def as_json(lab: Lab, lines: list[Line], seconds: float) -> str:
    code = exit_code(lines)
    return json.dumps(
        {
            "lab": lab.lab,
            "ok": code == 0,
            "exit": code,
            "seconds": round(seconds, 2),
            "lines": [asdict(line) for line in lines],
        }
    )


# --- the command ----------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    check = subparsers.add_parser(
        "check",
        help="check a lab before its mission: links, cameras, calibrations, markers, e-stop",
        description="Check the lab cold, before nsblab run: every robot's link answers, every "
        "camera delivers frames at its period, its calibration is good, every robot's marker "
        "and the target are seen in the arena, the Zenoh endpoints answer and the e-stop path "
        "stops every robot. One line per item: ok, FAIL (with the reason) or skip (a line it "
        "depends on failed). It opens the links and cameras itself, so it refuses while the "
        "lab runs. Exit 0 when every line is ok, 1 otherwise, 2 for bad input.",
    )
    check.add_argument("--config", required=True, help="lab file or built-in name")
    check.add_argument("--json", action="store_true", help="print one JSON object, not the table")
    check.add_argument(
        "--only",
        help=f"sections, comma-separated: {','.join(SECTIONS)} (markers needs cameras, estop "
        "links; e.g. links,estop on a Bluetooth gateway, cameras,markers on the camera PC)",
    )
    check.add_argument(
        "--robots",
        help="check these robots' links (and the e-stop) only, comma-separated ids, e.g. the "
        "ones a Bluetooth gateway owns (default: every robot)",
    )
    check.add_argument(
        "--window", type=float, default=3.0, help="seconds of frames measured per camera (3)"
    )
    check.set_defaults(func=run_check_command)


def run_check_command(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    if not 0.5 <= args.window <= 10:
        raise UserError(f"--window {args.window}: must be 0.5..10 s")
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    lab = load_config(args.config)
    robots = parse_robot_ids(args.robots, lab)
    config_dir = resolve_config_path(args.config).resolve().parent
    # The in-process driver's warnings (e-stop engaged, robot stopped) are the check's lines.
    logging.getLogger("nsblab.driver").setLevel(logging.ERROR)
    lines = run_check(lab, config_dir, args.window, only, robots)
    seconds = time.perf_counter() - started
    if args.json:
        print(as_json(lab, lines, seconds))
    else:
        print(render(lines, color=sys.stdout.isatty()))
        print(summary(lines, seconds))
    sys.stdout.flush()
    return exit_code(lines)
