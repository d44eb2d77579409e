"""The two-camera localizer: frames in, one set of floor poses out.

``Localizer(lab, calibrations).locate(frames)`` runs, per frame set:

1. detection — ArUco markers in every camera's frame, the cameras concurrently when one searches
   its whole frame (OpenCV releases the GIL, so two frames take about the time of one on two
   cores), in sequence when all search windows (mostly Python: threads would only contend);
2. blob — the target's yellow disc in every frame, likewise;
3. fusion — each robot's marker mapped to the floor at its marker height, robots seen twice
   fused, duplicate and unknown marker ids set aside, missing robots counted, the target fused
   and its velocity tracked.

Cameras that free-run capture a set's frames at different instants. The set's stamp is the
latest usable capture stamp t*, and every view is brought to t* with its robot's (or the
target's) tracked velocity before fusing (``fusion.advance_view``); ``Localization.skew_s`` is
the spread of the stamps. A robot without a velocity yet is fused as seen, its disagreement
limits widened by its top speed × the skew, so the skew is not taken for calibration drift;
its track is then fed that fused pose at the views' weighted mean stamp, where a constant-speed
robot was when the weighted mean of its positions is taken (``_capture_stamp``).

Everything that goes wrong with the input — a frame missing, blank, unreadable or of the wrong
size, a duplicate or unknown marker, cameras that disagree — becomes a line in
``Localization.warnings`` and never an exception, so the vision node keeps running.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from nsblab.camera_model import QUIET_ZONE_CELLS, card_side
from nsblab.config.schema import Lab, Robot
from nsblab.errors import UserError
from nsblab.vision.blob import Blob, BlobDetector, disc_centre
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.detect import (
    MarkerDetection,
    MarkerDetector,
    QuadsFound,
    detect_all,
    edge_bias,
)
from nsblab.vision.frames import ArrayFrame, FrameError, FrameImage
from nsblab.vision.fusion import (
    MarkerView,
    PoseTrack,
    Presence,
    TargetView,
    advance_view,
    fuse_target,
    fuse_views,
    marker_views,
)
from nsblab.vision.tracking import EDGE_PX, Window, predict, robot_windows, target_window

BLANK_STD = 2.0  # grey-level spread under which a frame counts as blank (black, covered lens)
COARSE_MIN_SIDE_PX = 24.0  # markers must stay this big in the coarse detection pass


@dataclass(frozen=True)
class LocatedRobot:
    """A robot's axle centre (m), heading (rad), the cameras that saw it and a 0..1 quality."""

    id: int
    x: float
    y: float
    theta: float
    cameras: list[str]
    quality: float
    disagreement_m: float = 0.0


@dataclass(frozen=True)
class LocatedTarget:
    """The target's centre (m) and estimated velocity (m/s)."""

    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    cameras: list[str] = field(default_factory=list)


@dataclass
class Localization:
    """One localisation: capture stamp (s), robots seen, target, missing robots, warnings, timings.

    ``unseen`` counts, for robots not in ``robots``, the frame sets they have gone unseen;
    ``missing`` lists those unseen for ``vision.missing_after_frames`` or more. ``stamp`` is the
    latest usable capture stamp; ``skew_s`` the spread of those stamps, ``offsets_s`` each
    camera's capture stamp minus ``stamp`` (≤ 0).
    """

    stamp: float
    robots: list[LocatedRobot]
    target: LocatedTarget | None
    missing: list[int]
    unseen: dict[int, int]
    warnings: list[str]
    timings_ms: dict[str, float]
    skew_s: float = 0.0
    offsets_s: dict[str, float] = field(default_factory=dict)
    whole_frames: list[str] = field(default_factory=list)  # cameras searched whole for markers
    cpu_ms: dict[str, float] = field(default_factory=dict)  # thread CPU per stage, all cameras
    border_frames: list[str] = field(default_factory=list)  # … searched in windows and borders

    def robot(self, robot_id: int) -> LocatedRobot | None:
        return next((r for r in self.robots if r.id == robot_id), None)

    def to_dict(self) -> dict:
        return {
            "stamp": self.stamp,
            "robots": [asdict(r) for r in self.robots],
            "target": None if self.target is None else asdict(self.target),
            "missing": self.missing,
            "unseen": {str(k): v for k, v in self.unseen.items()},
            "warnings": self.warnings,
            "timings_ms": self.timings_ms,
            "skew_s": self.skew_s,
            "offsets_s": self.offsets_s,
            "whole_frames": self.whole_frames,
            "cpu_ms": self.cpu_ms,
            "border_frames": self.border_frames,
        }


@dataclass
class _CameraResult:
    """What one camera's frame gave: markers, target blob, and what was wrong with it."""

    camera_id: str
    stamp: float = float("nan")  # capture stamp (s)
    markers: list[MarkerDetection] = field(default_factory=list)
    blob: Blob | None = None
    warnings: list[str] = field(default_factory=list)
    frame: FrameImage | None = None  # set while the frame is usable
    raw: object | None = None  # the frame as handed in
    found: QuadsFound | None = None
    windows: dict[int, Window] = field(default_factory=dict)  # marker id → where to look
    target_window: Window | None = None
    whole_markers: bool = True  # search the whole frame for markers
    border_px: float = 0.0  # … else the windows and the border strips this wide (px)
    whole_target: bool = True  # … and for the target
    target_missed: bool = False  # … nor the target
    cpu_s: dict[str, float] = field(default_factory=dict)  # decode, detection, blob


class Localizer:
    """Turns frame sets from the lab's cameras into ``Localization``s (see the module docstring).

    ``calibrations``: one ``CameraCalibration`` per configured camera (a mapping by camera id or
    a sequence). ``coarse_scale``: the detection's coarse pass (``MarkerDetector``); by default
    chosen per camera so the robots' markers stay ≥ 24 px in it. ``threads``: detect the cameras
    concurrently.
    """

    def __init__(
        self,
        lab: Lab,
        calibrations: Mapping[str, CameraCalibration] | Sequence[CameraCalibration],
        coarse_scale: float | None = None,
        threads: bool = True,
    ) -> None:
        self.lab = lab
        if not isinstance(calibrations, Mapping):
            calibrations = {c.camera_id: c for c in calibrations}
        self.camera_ids = [c.id for c in lab.cameras]
        missing = [c for c in self.camera_ids if c not in calibrations]
        if missing:
            raise UserError(f"no calibration for camera(s) {', '.join(missing)}")
        self.calibrations = {c: calibrations[c] for c in self.camera_ids}
        self.detectors = {}
        for camera_id, cal in self.calibrations.items():
            sides = self._marker_sides_px(cal)
            scale = coarse_scale
            if scale is None:  # coarse pass only where the markers stay big enough in it
                scale = 0.5 if 0.5 * sides[0] >= COARSE_MIN_SIDE_PX else 1.0
            bias = edge_bias(lab.vision.corner_refinement, cal.corner_refinement, cal.edge_bias_px)
            self.detectors[camera_id] = MarkerDetector(
                lab.vision, cal.intrinsics, scale, bias, marker_sides_px=sides
            )
        self.blobs = {
            c: BlobDetector(lab.vision, cal.intrinsics) for c, cal in self.calibrations.items()
        }
        self.robots_by_marker: dict[int, Robot] = {r.marker_id: r for r in lab.robots}
        self.presence = Presence([r.id for r in lab.robots], lab.vision.missing_after_frames)
        self.max_gap_s = max(5 * lab.period_s, 0.2)
        self.track = PoseTrack(frames=lab.vision.target_velocity_frames, max_gap_s=self.max_gap_s)
        self.robot_tracks = {
            r.id: PoseTrack(frames=lab.vision.robot_velocity_frames, max_gap_s=self.max_gap_s)
            for r in lab.robots
        }
        # G (plane → image) at the target disc's height, per camera: H⁻¹ without an inversion
        self._discs = {
            c: cal.plane_to_image(lab.target.height_m) for c, cal in self.calibrations.items()
        }
        self._predicted: dict[float, list] = {}  # capture stamp → every robot's _recent, one set
        self._last_whole: dict[str, float] = {}
        self._last_border: dict[str, float] = {}  # … of its last search of its border strips
        self._away: set[int] = set()  # robots gone from view, this set (``_gone``)
        self._entry = {
            c: self._entry_scale(cal) for c, cal in self.calibrations.items()
        }  # camera → stamp of its last whole-frame search
        self._pool = (
            ThreadPoolExecutor(max_workers=len(self.camera_ids), thread_name_prefix="localizer")
            if threads and len(self.camera_ids) > 1
            else None
        )

    def _marker_sides_px(self, calibration: CameraCalibration) -> tuple[float, float]:
        """Smallest and largest robot-marker side (px) in a camera's image: at its corners and
        centre."""
        w, h = calibration.image_size
        spots = [(w / 2, h / 2), (0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)]
        sides = [
            r.marker_size_m / calibration.metres_per_pixel(r.marker_height_m, spot)
            for r in self.lab.robots
            for spot in spots
        ]
        return min(sides), max(sides)

    def _entry_scale(self, calibration: CameraCalibration) -> tuple[float, float, float]:
        """A camera's largest card diagonal (px), its largest px per m and the robots' top
        speed (m/s): what sizes its border strips (``_border_px``)."""
        largest = self._marker_sides_px(calibration)[1]
        robots = self.lab.robots
        ratio = max(
            card_side(self.lab.vision.aruco_dictionary, r.marker_size_m, QUIET_ZONE_CELLS)
            / r.marker_size_m
            for r in robots
        )
        px_per_m = largest / min(r.marker_size_m for r in robots)
        top = max(max(-r.wheel_speed_min_m_s, r.wheel_speed_max_m_s) for r in robots)
        return math.sqrt(2) * ratio * largest, px_per_m, top

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> Localizer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- one frame set ----------------------------------------------------------------------

    def locate(self, frames: Sequence[object]) -> Localization:
        """Poses from one frame set: objects with ``camera_id``, ``stamp`` and ``image`` (a
        decoded image or a ``FrameImage``)."""
        started = time.perf_counter()
        fusion_cpu = time.thread_time()
        warnings: list[str] = []
        by_camera = self._sort_frames(frames, warnings)
        results = {c: _CameraResult(c, raw=by_camera.get(c)) for c in self.camera_ids}
        self._predicted.clear()
        self._away = set()
        for result in results.values():
            self._plan(result)
        fusion_cpu = time.thread_time() - fusion_cpu

        t0 = time.perf_counter()
        planned = list(results.values())
        self._map(self._find, planned, any(r.whole_markers for r in planned))
        usable = [r for r in results.values() if r.frame is not None]
        if self._someone_lost(usable):  # search the rest of the frames at once
            self._map(self._find_whole, [r for r in usable if not r.whole_markers])
            usable = [r for r in results.values() if r.frame is not None]
        detectors = [self.detectors[r.camera_id] for r in usable]
        refine_cpu = time.thread_time()
        for result, markers in zip(
            usable, detect_all(detectors, [r.found for r in usable]), strict=True
        ):
            result.markers = markers
        refine_cpu = time.thread_time() - refine_cpu
        t1 = time.perf_counter()
        blobs = self._map(self._blob, usable, any(r.whole_target for r in usable))
        for result, blob in zip(usable, blobs, strict=True):
            result.blob = blob
        if all(r.blob is None for r in usable) or any(r.target_missed for r in usable):
            # the target lost, or not where predicted: the rest searched whole
            again = [r for r in usable if not r.whole_target]
            for r in again:
                r.whole_target = True
            for result, blob in zip(again, self._map(self._blob, again), strict=True):
                result.blob = blob
        t2 = time.perf_counter()
        cpu = time.thread_time()
        stamp = self._stamp([by_camera[r.camera_id] for r in usable] or list(by_camera.values()))
        offsets = {r.camera_id: r.stamp - stamp for r in usable}
        for result in results.values():
            warnings.extend(result.warnings)
        robots = self._fuse_robots(usable, stamp, warnings)
        target = self._fuse_target(usable, stamp, warnings)
        missing, unseen = self._presence(robots, warnings)
        fusion_cpu += time.thread_time() - cpu
        t3 = time.perf_counter()
        timings = {
            "detection": 1000 * (t1 - t0),
            "blob": 1000 * (t2 - t1),
            "fusion": 1000 * (t3 - t2),
            "total": 1000 * (t3 - started),
        }
        cpu_ms = {
            stage: 1000 * sum(r.cpu_s.get(stage, 0.0) for r in results.values())
            for stage in ("decode", "detection", "blob")
        }
        cpu_ms["detection"] += 1000 * refine_cpu
        cpu_ms["fusion"] = 1000 * fusion_cpu
        skew = max(offsets.values(), default=0.0) - min(offsets.values(), default=0.0)
        whole = [r.camera_id for r in usable if r.whole_markers]
        border = [r.camera_id for r in usable if not r.whole_markers and r.border_px > 0]
        return Localization(
            stamp,
            robots,
            target,
            missing,
            unseen,
            warnings,
            timings,
            skew,
            offsets,
            whole,
            cpu_ms,
            border,
        )

    # --- where to look ----------------------------------------------------------------------

    def _plan(self, result: _CameraResult) -> None:
        """Windows around the tracked robots and target in this camera, or a whole-frame search
        (tracking's rules: module docstring)."""
        stamp = float(getattr(result.raw, "stamp", float("nan")))
        result.stamp = stamp
        period = self.lab.vision.full_search_period_s
        last = self._last_whole.get(result.camera_id)
        due = (
            period == 0
            or not np.isfinite(stamp)
            or last is None
            or not last <= stamp < last + period
        )
        calibration = self.calibrations[result.camera_id]
        recent = self._predicted.get(stamp)
        if recent is None:  # cameras capturing together share their predictions
            recent = [self._recent(self.robot_tracks[r.id], stamp) for r in self.lab.robots]
            self._predicted[stamp] = recent
        gone = self._gone(recent)
        self._away |= gone
        untracked = [r.id for r, p in zip(self.lab.robots, recent, strict=True) if p is None]
        border = self._border_px(result.camera_id, stamp) if gone else 0.0
        lost = due or border is None or any(i not in gone for i in untracked)
        if not lost:
            tracked = [(r, p) for r, p in zip(self.lab.robots, recent, strict=True) if p]
            dts, poses = [p[0] for _, p in tracked], [p[1] for _, p in tracked]
            windows = robot_windows(calibration, [r for r, _ in tracked], poses, dts)
            for (robot, _), window in zip(tracked, windows, strict=True):
                if window is not None:
                    result.windows[robot.marker_id] = window
            result.border_px = border or 0.0
        result.whole_markers = lost
        centre = self._recent(self.track, stamp)
        if centre is not None and not due:
            height = self.lab.target.height_m
            (x, y, _), dt = centre[1], centre[0]
            result.target_window = target_window(
                calibration, (x, y), self.lab.target.radius_m, height, dt
            )
        result.whole_target = due or centre is None

    def _gone(self, recent: list) -> set[int]:
        """The robots gone from view: missing (unseen for ``missing_after_frames`` sets) and no
        longer tracked. They can only come back into a camera's view across its frame's edge,
        so the frames' border strips are searched for them, not the whole frames (a robot
        taken off the floor made every set a whole-frame search); one put down inside the view
        is found by the periodic whole-frame search."""
        limit = self.lab.vision.missing_after_frames
        unseen = self.presence.unseen
        return {
            robot.id
            for robot, p in zip(self.lab.robots, recent, strict=True)
            if p is None and unseen.get(robot.id, 0) >= limit
        }

    def _border_px(self, camera_id: str, stamp: float) -> float | None:
        """How wide the border strips must be for a robot come into view since this camera's
        last search of its border (px): a card's diagonal, the distance a robot drives at top
        speed meanwhile, the edge ArUco leaves. None if that search is over two periods ago
        (frames lost): the whole frame then."""
        last = self._last_border.get(camera_id)
        if (
            last is None
            or not np.isfinite(stamp)
            or not 0 < stamp - last <= 2.5 * self.lab.period_s
        ):
            return None
        card_px, px_per_m, top = self._entry[camera_id]
        return card_px + top * (stamp - last) * px_per_m + EDGE_PX

    def _recent(
        self, track: PoseTrack, stamp: float
    ) -> tuple[float, tuple[float, float, float]] | None:
        """(Δ since the last sample s, the pose predicted at ``stamp``) of a track seen within
        ``max_gap_s``, else None."""
        last = track.last()
        if last is None or not np.isfinite(stamp):
            return None
        dt = stamp - last[0]
        if abs(dt) > self.max_gap_s:
            return None
        return dt, predict(last[1:], track.velocity(), dt)

    @staticmethod
    def _stamp(frames: list[object]) -> float:
        """The set's capture stamp: the latest of its (usable) frames' stamps (s), NaN if none."""
        stamps = [float(f.stamp) for f in frames]  # type: ignore[attr-defined]
        return float(np.max(stamps)) if stamps else float("nan")

    def _sort_frames(self, frames: Sequence[object], warnings: list[str]) -> dict[str, object]:
        by_camera: dict[str, object] = {}
        for frame in frames:
            cam = str(getattr(frame, "camera_id", ""))
            if cam not in self.calibrations:
                warnings.append(f"frame from unknown camera {cam!r} ignored")
            elif cam in by_camera:
                warnings.append(f"camera {cam}: two frames in one set, the second ignored")
            else:
                by_camera[cam] = frame
        return by_camera

    def _check_frame(self, result: _CameraResult) -> FrameImage | None:
        """The camera's frame image if it can be used; the reason in ``result.warnings`` if not."""
        camera_id, frame = result.camera_id, result.raw
        if frame is None:
            result.warnings.append(f"camera {camera_id}: no frame")
            return None
        image = getattr(frame, "image", None)
        if image is None:
            reason = getattr(frame, "error", None) or "frame dropped"
            result.warnings.append(f"camera {camera_id}: no image ({reason})")
            return None
        if not isinstance(image, FrameImage):
            image = self._check_array(camera_id, np.asarray(image), result.warnings)
            if image is None:
                return None
        try:
            image.open()
        except FrameError as exc:
            result.warnings.append(f"camera {camera_id}: unreadable frame ({exc}); frame ignored")
            return None
        expected = self.calibrations[camera_id].image_size
        if image.size != expected:
            result.warnings.append(
                f"camera {camera_id}: image is {image.width}×{image.height} but the camera "
                f"was calibrated at {expected[0]}×{expected[1]}; frame ignored"
            )
            return None
        if self._blank(result, image):
            return None
        return image

    @staticmethod
    def _check_array(camera_id: str, image: np.ndarray, warnings: list[str]) -> FrameImage | None:
        """A decoded image as a frame image, or None (and why) if it is not an 8-bit image."""
        if image.ndim == 3 and image.shape[2] in (1, 4):
            image = image[:, :, 0] if image.shape[2] == 1 else np.ascontiguousarray(image[:, :, :3])
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            warnings.append(
                f"camera {camera_id}: not an image (array of shape {image.shape}); frame ignored"
            )
            return None
        if image.dtype != np.uint8:
            warnings.append(f"camera {camera_id}: image is {image.dtype}, not 8-bit; ignored")
            return None
        return ArrayFrame(image)

    @staticmethod
    def _blank(result: _CameraResult, image: FrameImage) -> bool:
        """Whether the frame is blank, if that is known without decoding more of it (warned)."""
        sample = image.sample()
        if sample is None or float(sample.std()) >= BLANK_STD:
            return False
        result.warnings.append(
            f"camera {result.camera_id}: blank frame (uniform grey level "
            f"{float(sample.mean()):.0f}): lens covered, lights off or camera fault"
        )
        return True

    def _map(self, fn, results: list[_CameraResult], whole: bool = True) -> list:
        """fn(result) for every usable camera, concurrently when there are several and some
        search ``whole`` frames (OpenCV's work then, which releases the GIL). Windows are mostly
        Python: two threads would only hand the GIL to and fro (1.5 ms of CPU a 1280×960 pair)
        to gain a few ms of latency in a 70 ms period."""
        if self._pool is None or len(results) < 2 or not whole:
            return [fn(r) for r in results]
        return list(self._pool.map(fn, results))

    def _find(self, result: _CameraResult) -> None:
        """Check the camera's frame and find its markers: in the windows planned, or in the
        whole frame."""
        cpu = time.thread_time()
        try:
            frame = result.frame = self._check_frame(result)
            if frame is not None:
                decoded = frame.decode_cpu_s()
                result.found = self._markers(result, frame)
                result.cpu_s["decode"] = frame.decode_cpu_s() - decoded
        except (FrameError, cv2.error) as exc:  # bytes or an image OpenCV cannot digest
            what = exc.err if isinstance(exc, cv2.error) else str(exc)
            result.warnings.append(f"camera {result.camera_id}: marker detection failed: {what}")
            result.frame = None
        result.cpu_s["detection"] = time.thread_time() - cpu - result.cpu_s.get("decode", 0.0)

    def _someone_lost(self, results: list[_CameraResult]) -> bool:
        """Whether a robot was found in no camera while some camera searched only windows.

        A robot missed where one camera predicted it but found where another did is where it
        was predicted: that camera could not read its marker (blur at 640×480, a view's angle,
        a hand over it), and searching its whole frame finds nothing more (it made most sets
        full searches at 640×480)."""
        if all(r.whole_markers for r in results):
            return False
        found = {i for r in results if r.found is not None for i in r.found.ids}
        return any(
            robot.marker_id not in found
            for robot in self.lab.robots
            if robot.id not in self._away  # searched for in the border strips
        )

    def _find_whole(self, result: _CameraResult) -> None:
        """The camera's whole frame searched for markers (after its windows)."""
        cpu = time.thread_time()
        frame = result.frame
        decoded = frame.decode_cpu_s()
        try:
            result.found = self._whole_markers(result, frame)
        except (FrameError, cv2.error) as exc:
            what = exc.err if isinstance(exc, cv2.error) else str(exc)
            result.warnings.append(f"camera {result.camera_id}: marker detection failed: {what}")
            result.frame = None
        spent = frame.decode_cpu_s() - decoded
        result.cpu_s["decode"] = result.cpu_s.get("decode", 0.0) + spent
        result.cpu_s["detection"] += time.thread_time() - cpu - spent

    def _markers(self, result: _CameraResult, frame: FrameImage) -> QuadsFound | None:
        if not result.whole_markers:
            windows = {i: w.box for i, w in result.windows.items()}
            found = self.detectors[result.camera_id].find_in_windows(
                frame, windows, result.border_px
            )
            if result.border_px and np.isfinite(result.stamp):
                self._last_border[result.camera_id] = result.stamp
            return found
        return self._whole_markers(result, frame)

    def _whole_markers(self, result: _CameraResult, frame: FrameImage) -> QuadsFound | None:
        """Markers in the whole frame; None (warned) if it turns out blank."""
        detector = self.detectors[result.camera_id]
        result.whole_markers = True
        if result.whole_target and detector.coarse_scale < 1:
            frame.prefetch_reduced(round(1 / detector.coarse_scale))
        found = detector.find(frame)
        if self._blank(result, frame):
            result.frame = None
            return None
        if np.isfinite(result.stamp):
            self._last_whole[result.camera_id] = result.stamp
            self._last_border[result.camera_id] = result.stamp
        return found

    def _blob(self, result: _CameraResult) -> Blob | None:
        cpu = time.thread_time()
        frame = result.frame
        decoded = frame.decode_cpu_s()
        try:
            return self._target_blob(result, frame)
        except (FrameError, cv2.error) as exc:
            what = exc.err if isinstance(exc, cv2.error) else str(exc)
            result.warnings.append(f"camera {result.camera_id}: target detection failed: {what}")
            return None
        finally:
            spent = frame.decode_cpu_s() - decoded
            result.cpu_s["decode"] = result.cpu_s.get("decode", 0.0) + spent
            result.cpu_s["blob"] = time.thread_time() - cpu - spent

    def _target_blob(self, result: _CameraResult, frame: FrameImage) -> Blob | None:
        detector = self.blobs[result.camera_id]
        window = result.target_window
        if not result.whole_target:
            blob = None if window is None else detector.detect_in(frame, window.box)
            if blob is not None or window is None or not window.decisive:
                return blob
            result.target_missed = True
        return detector.detect(frame)

    # --- fusion -----------------------------------------------------------------------------

    def _fuse_robots(
        self, results: list[_CameraResult], stamp: float, warnings: list[str]
    ) -> list[LocatedRobot]:
        views: dict[int, list[MarkerView]] = {}
        banned: set[int] = set()
        for result in results:
            ids = [d.marker_id for d in result.markers]
            unknown = sorted({i for i in ids if i not in self.robots_by_marker})
            if unknown:
                warnings.append(
                    f"camera {result.camera_id}: unknown marker id(s) {unknown} ignored"
                )
            for marker_id in sorted({i for i in ids if ids.count(i) > 1}):
                if marker_id in self.robots_by_marker:
                    banned.add(marker_id)
                    warnings.append(
                        f"camera {result.camera_id}: marker {marker_id} seen "
                        f"{ids.count(marker_id)} times (two robots wear it?); robot "
                        f"{self.robots_by_marker[marker_id].id} not located"
                    )
            single = [
                d
                for d in result.markers
                if d.marker_id in self.robots_by_marker and ids.count(d.marker_id) == 1
            ]
            robots = [self.robots_by_marker[d.marker_id] for d in single]
            cal = self.calibrations[result.camera_id]
            for robot, view in zip(
                robots, marker_views(robots, result.camera_id, single, cal), strict=True
            ):
                track = self.robot_tracks[robot.id]
                view = advance_view(view, track.velocity(), stamp - result.stamp)
                views.setdefault(robot.id, []).append(view)
        poses = []
        for robot in self.lab.robots:
            if robot.marker_id in banned:
                self.robot_tracks[robot.id].clear()  # not tracked: the next set searches whole
            if robot.marker_id in banned or robot.id not in views:
                continue
            slack = self._unknown_motion_m(robot, results, stamp)
            warn_m = self.lab.vision.disagreement_warn_m + slack
            fused = fuse_views(views[robot.id], warn_m)
            if fused.disagreement_m > 2 * robot.body_radius_m + slack:
                warnings.append(
                    f"robot {robot.id}: cameras {' and '.join(fused.cameras)} see marker "
                    f"{robot.marker_id} {fused.disagreement_m * 1000:.0f} mm apart: two markers "
                    "with one id; robot not located"
                )
                self.robot_tracks[robot.id].clear()
                continue
            if fused.disagreement_m > warn_m:
                warnings.append(
                    f"robot {robot.id}: cameras {' and '.join(fused.cameras)} disagree by "
                    f"{fused.disagreement_m * 1000:.1f} mm (> {warn_m * 1000:.1f} mm): "
                    "calibration drift? re-run nsblab calibrate"
                )
            track = self.robot_tracks[robot.id]
            seen_at = stamp if track.known else self._capture_stamp(views[robot.id], results)
            track.update(seen_at, fused.x, fused.y, fused.theta)
            poses.append(
                LocatedRobot(
                    id=robot.id,
                    x=fused.x,
                    y=fused.y,
                    theta=fused.theta,
                    cameras=fused.cameras,
                    quality=fused.quality,
                    disagreement_m=fused.disagreement_m,
                )
            )
        return poses

    @staticmethod
    def _capture_stamp(
        views: Sequence[MarkerView | TargetView], results: list[_CameraResult]
    ) -> float:
        """The views' capture stamps, weighted as the fusion weights them (s)."""
        stamps = {r.camera_id: r.stamp for r in results}
        w = np.array([v.weight for v in views], dtype=float)
        t = np.array([stamps[v.camera_id] for v in views])
        return float(w @ t / w.sum()) if w.sum() > 0 else float(t.mean())

    def _unknown_motion_m(self, robot: Robot, results: list[_CameraResult], stamp: float) -> float:
        """How far the robot may have moved between the set's captures while it has no velocity
        to bring its views to one instant (m): its top speed × the skew."""
        if self.robot_tracks[robot.id].known or not results:
            return 0.0
        top = max(-robot.wheel_speed_min_m_s, robot.wheel_speed_max_m_s)
        return top * max(stamp - r.stamp for r in results)

    def _fuse_target(
        self, results: list[_CameraResult], stamp: float, warnings: list[str]
    ) -> LocatedTarget | None:
        height = self.lab.target.height_m
        views = []
        vx, vy, _ = self.track.velocity()
        for result in results:
            if result.blob is None:
                continue
            cal = self.calibrations[result.camera_id]
            centre = disc_centre(
                result.blob, cal.image_to_plane(height), self._discs[cal.camera_id]
            )
            x, y = centre + np.array([vx, vy]) * (stamp - result.stamp)
            weight = result.blob.area_px
            views.append(
                TargetView(result.camera_id, float(x), float(y), weight, result.blob.touches_border)
            )
        fused = fuse_target(views)
        if fused is None:
            return None
        centre, cameras, gap = fused
        if gap > max(self.lab.vision.disagreement_warn_m, self.lab.target.radius_m):
            warnings.append(
                f"target: cameras {' and '.join(cameras)} see yellow blobs {gap * 1000:.0f} mm "
                "apart (something else yellow in view?)"
            )
        used = [v for v in views if v.camera_id in cameras]
        seen_at = stamp if self.track.known else self._capture_stamp(used, results)
        self.track.update(seen_at, float(centre[0]), float(centre[1]))
        vx, vy, _ = self.track.velocity()
        return LocatedTarget(float(centre[0]), float(centre[1]), vx, vy, cameras)

    def _presence(
        self, robots: list[LocatedRobot], warnings: list[str]
    ) -> tuple[list[int], dict[int, int]]:
        now_missing, found = self.presence.update(r.id for r in robots)
        limit = self.lab.vision.missing_after_frames
        for robot_id in now_missing:
            warnings.append(f"robot {robot_id}: missing (unseen for {limit} frame sets)")
        for robot_id, lost in found:
            warnings.append(f"robot {robot_id}: found again after {lost} frame sets")
        unseen = {i: c for i, c in self.presence.unseen.items() if c > 0}
        return self.presence.missing, unseen
