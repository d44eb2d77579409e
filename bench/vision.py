"""Localizer time per pair of frames at 640×480 and 1280×960, split into its stages.

    OMP_NUM_THREADS=1 python bench/vision.py [--scenes 30] [--repeat 8] [--blur-scenes 6]
    OMP_NUM_THREADS=1 python bench/vision.py --calibration-only [contour edges]
    OMP_NUM_THREADS=1 python bench/vision.py --tracking-only [--tracking-sets 60] [--repeat 3]

For each resolution the paper lab's two virtual cameras render random team poses; the cameras
are calibrated from rendered reference images, as in the tests. Each pair of frames then goes
through ``Localizer.locate`` repeatedly and the wall-clock time of every stage is recorded:
detection (ArUco, both frames concurrently), blob (the target, both frames concurrently) and
fusion (floor mapping, two-camera fusion, tracks). Printed: median and p99 in ms, for OpenCV's
own thread pool left on and off (``cv2.setNumThreads``), and for the two frames in threads or in
sequence. Goals on 2 cores: ≤ 6 ms per 640×480 pair, ≤ 20 ms per 1280×960 pair (period 70 ms).
Timings on a shared machine are pessimistic; the CPU time per pair (process time, both threads)
and the CPU time of each stage on one frame (thread time) are printed too, as they are less
sensitive to other load: on two idle cores a pair takes about one frame's detection and blob
plus the fusion.

The random scenes are unrelated, so those lines search whole frames (``full_search_period_s``
0). Then the tracker: the paper team driving arcs at 3–12 cm/s for ``--tracking-sets`` sets,
frames encoded as the cameras send them (JPEG with restart markers), CPU per pair (process time,
both threads, JPEG decode included) on the sets tracked in windows, on those that also search
the frames' border strips (a robot gone from view) and on the full searches, the
found rate of the robots in view and their position p99, and the tracked pair in whole colour
decodes of a frame timed beside each set (the load varies; ``--tracking-only``: just these lines).

Then, on the virtual cameras' realistic frames (sensor model: RGGB, shot and read noise, γ 2.2,
JPEG 90), with 20 robots: the found rate (robots whose whole card is in a camera's view, found
there once with every corner within 3 px), the position and heading errors and the measured
corner bias δ̂ against the optical blur σ; a distorting lens (k1 = −0.045) with and without
intrinsics (the target's error; the calibration's refusal); and cameras 35 ms apart while the
robots drive at 15 cm/s (the fused overlap robots' disagreement, with and without bringing the
views to one instant).

``--calibration-only``: the two cameras' calibration rms and δ̂ from their reference images at
σ 0.4 / 0.9 / 1.5 px, with the sensor model and with the plain display-space renderer, for each
corner refinement named (default: the edges refinement).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support.realcam

from nsblab.camera_model import QUIET_ZONE_CELLS, card_side, marker_corners
from nsblab.config import load_config
from nsblab.config.schema import Intrinsics, Lab, SensorModel
from nsblab.jpeg_tiles import restart_interval
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.sim_backend.rig import VirtualCameraRig
from nsblab.sim_backend.world import World, random_start_poses
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.fitting import calibrate_image
from nsblab.vision.frames import JpegFrame
from nsblab.vision.localizer import Localizer
from nsblab.vision.pairing import FramePairer
from nsblab.vision.reference import ReferenceMarker
from nsblab.vision.sources import Frame
from tests.support.realcam import random_world

GOALS_MS = {(640, 480): 6.0, (1280, 960): 20.0}
STAGES = ("detection", "blob", "fusion", "total")


def lab_at(width: int, height: int):
    lab = load_config("paper")
    for camera in lab.cameras:
        # the same optics on a coarser sensor: the blur, in pixels, shrinks with the pixel count
        camera.blur_px *= width / camera.width
        camera.width, camera.height = width, height
    # the blob area bounds are in pixels: scale them with the image
    scale = (width * height) / (1280 * 960)
    lab.vision.target_min_area_px = max(10.0, lab.vision.target_min_area_px * scale)
    return lab


def scenes(lab, count: int) -> list[tuple[World, list[Frame]]]:
    cameras = [VirtualCamera(c, lab, seed=k) for k, c in enumerate(lab.cameras)]
    out = []
    for k in range(10 * count):
        if len(out) == count:
            break
        world = World(lab, random_start_poses(lab, seed=k, margin_m=0.04))
        rng = np.random.default_rng(k)
        while True:
            p = rng.uniform([0.1, 0.1], [lab.arena.width_m - 0.1, lab.arena.height_m - 0.1])
            if np.min(np.hypot(*(world.poses[:, :2] - p).T)) > 0.09:
                break
        world.target.position = p
        try:
            frames = [Frame(c.camera.id, 0.0, c.render(world, 0.07 * k)) for c in cameras]
        except (ValueError, cv2.error) as exc:  # a renderer corner case: not what is timed here
            print(f"  (scene {k} skipped: the renderer failed: {type(exc).__name__})")
            continue
        out.append((world, frames))
    return out


def run(lab, calibrations, data, repeat: int, threads: bool) -> tuple[dict, float, float]:
    """Per-stage wall times (ms), CPU ms per pair, and the fraction of robots found: the whole
    frames searched every set (the scenes are unrelated: nothing to track)."""
    lab = lab.model_copy(deep=True)
    lab.vision.full_search_period_s = 0.0
    times = {s: [] for s in STAGES}
    cpu = []
    found = total = 0
    with Localizer(lab, calibrations, threads=threads) as localizer:
        localizer.locate(data[0][1])  # warm up (thread pool, caches)
        for r in range(repeat):
            for k, (_, frames) in enumerate(data):
                stamp = 0.07 * (r * len(data) + k)
                pair = [Frame(f.camera_id, stamp, f.image) for f in frames]
                c0 = time.process_time()
                poses = localizer.locate(pair)
                cpu.append(1000 * (time.process_time() - c0))
                for s in STAGES:
                    times[s].append(poses.timings_ms[s])
                found += len(poses.robots)
                total += len(lab.robots)
    return times, float(np.median(cpu)), found / total


def cpu_per_frame(lab, calibrations, data) -> dict[str, float]:
    """Median thread CPU time (ms) of each stage on one frame: insensitive to other load."""
    out = {"detection": [], "blob": []}
    with Localizer(lab, calibrations, threads=False) as localizer:
        for _, frames in data:
            for frame in frames:
                for stage, run_stage in (
                    ("detection", localizer.detectors[frame.camera_id].detect),
                    ("blob", localizer.blobs[frame.camera_id].detect),
                ):
                    best = math.inf
                    for _ in range(3):
                        c0 = time.thread_time()
                        run_stage(frame.image)
                        best = min(best, time.thread_time() - c0)
                    out[stage].append(1000 * best)
    return {stage: float(np.median(v)) for stage, v in out.items()}


def report(name: str, times: dict, cpu_ms: float, found: float, goal: float) -> None:
    cells = "  ".join(
        f"{s} {np.median(v):5.2f} / {np.percentile(v, 99):5.2f}" for s, v in times.items()
    )
    verdict = "meets" if np.median(times["total"]) <= goal else "misses"
    print(
        f"  {name:<26} {cells}   cpu {cpu_ms:5.2f}   found {100 * found:5.1f}%   "
        f"({verdict} the {goal:.0f} ms goal)"
    )


# --- tracking: a driving team, frames as the cameras send them ---------------------------------


def tiled_jpeg(camera: VirtualCamera, world: World, t: float) -> bytes:
    """The camera's frame as the bus carries it: JPEG with restart markers (``jpeg_tiles``)."""
    image = camera.render(world, t, compress=False)
    quality = camera.camera.sensor.jpeg_quality if camera.camera.sensor is not None else 90
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    params += [cv2.IMWRITE_JPEG_RST_INTERVAL, restart_interval(image.shape[1])]
    ok, data = cv2.imencode(".jpg", image, params)
    assert ok
    return data.tobytes()


def driving(lab: Lab, sets: int, seed: int = 7) -> tuple[list[np.ndarray], list[set], list[list]]:
    """``sets`` frame sets, one period apart, of the team driving arcs at 3–12 cm/s: the true
    poses, the robots (indices) whose whole card is in a view, and each set's JPEGs."""
    world = World(lab, random_start_poses(lab, seed=seed, margin_m=0.15))
    world.target.position = np.array([lab.arena.width_m / 2, lab.arena.height_m / 2])
    rng = np.random.default_rng(seed)
    for i in range(len(lab.robots)):
        v, turn = rng.uniform(0.03, 0.12), rng.uniform(-0.02, 0.02)
        world.set_wheel_speeds(i, v - turn, v + turn)
    cameras = [VirtualCamera(c, lab, seed=70 + k) for k, c in enumerate(lab.cameras)]
    ids = [r.marker_id for r in lab.robots]
    truths, visible, data = [], [], []
    for n in range(sets):
        t = n * lab.period_s
        world.advance_to(t)
        truths.append(world.poses.copy())
        seen = set().union(*(whole_cards(c, lab, world) for c in cameras))
        visible.append({i for i, m in enumerate(ids) if m in seen})
        data.append([tiled_jpeg(c, world, t) for c in cameras])
    return truths, visible, data


def tracking_line(width: int, height: int, sets: int, repeat: int) -> str:
    """CPU per pair (process time, decode included) while tracking and on the full searches;
    found: robots located within 3 mm of where they are, of those whose card is whole in a
    view (the others drive off the floor)."""
    lab = lab_at(width, height)
    calibrations = calibrate_virtual(lab)
    truths, visible, data = driving(lab, sets)
    tracked, border, whole, errors, decodes = [], [], [], [], []
    found = total = 0
    for _ in range(repeat):
        with Localizer(lab, calibrations) as localizer:
            for n, (poses, pair) in enumerate(zip(truths, data, strict=True)):
                stamp = n * lab.period_s
                frames = [
                    Frame(c.id, stamp, JpegFrame(b)) for c, b in zip(lab.cameras, pair, strict=True)
                ]
                c0 = time.process_time()
                located = localizer.locate(frames)
                cpu = 1000 * (time.process_time() - c0)
                bucket = border if located.border_frames else tracked
                (whole if located.whole_frames else bucket).append(cpu)
                decodes.append(whole_decode_ms(pair[0]))  # beside each set: the same load
                for i in visible[n]:
                    pose = located.robot(lab.robots[i].id)
                    total += 1
                    if pose is not None:
                        errors.append(1000 * math.hypot(pose.x - poses[i, 0], pose.y - poses[i, 1]))
                        found += errors[-1] < 3
    decode = float(np.median(decodes))
    mean = (sum(tracked) + sum(border) + sum(whole)) / (len(tracked) + len(border) + len(whole))
    borders = (
        f"windows and border strips {np.median(border):5.2f} ms ({len(border)} sets), "
        if border
        else ""
    )
    return (
        f"  {width}×{height} tracking, {sets} sets × {repeat}, JPEG decode included: cpu per pair "
        f"tracked {np.median(tracked):5.2f} / p99 {np.percentile(tracked, 99):5.2f} ms "
        f"({len(tracked)} sets), {borders}full search {np.median(whole):5.2f} / p99 "
        f"{np.percentile(whole, 99):5.2f} ms ({len(whole)} sets), mean {mean:5.2f} ms; found "
        f"{100 * found / max(total, 1):5.1f} % of {total} in view, position p99 "
        f"{np.percentile(errors, 99):.2f} mm  (one whole colour decode of a frame, median beside "
        f"each set: {decode:.2f} ms; tracked pair = {np.median(tracked) / decode:.2f} decodes)"
    )


def whole_decode_ms(data: bytes) -> float:
    """CPU time of one whole colour decode of a frame (ms): the yardstick of the machine's load."""
    c0 = time.process_time()
    cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return 1000 * (time.process_time() - c0)


# --- robustness on realistic frames ---------------------------------------------------------


def lab20(width: int = 1280, height: int = 960, sigma: float = 0.9) -> Lab:
    """The paper lab with 20 robots (marker ids 0–19), the sensor model and blur σ."""
    lab = lab_at(width, height)
    base = lab.robots[0]
    lab.robots = [
        base.model_copy(update={"id": i + 1, "marker_id": i, "link": f"socket://x:{i}"})
        for i in range(20)
    ]
    for camera in lab.cameras:
        camera.sensor = camera.sensor or SensorModel()
        camera.blur_px = sigma
        camera.noise_std = 0.0
    return lab


def whole_cards(camera: VirtualCamera, lab: Lab, world: World) -> dict[int, np.ndarray]:
    """Marker id → true corners (px) of every robot whose whole card is in the camera's view."""
    out = {}
    for robot, (x, y, theta) in zip(lab.robots, world.poses, strict=True):
        phi = theta + robot.yaw_offset_rad
        side = card_side(lab.vision.aruco_dictionary, robot.marker_size_m, QUIET_ZONE_CELLS)
        if camera.in_view(marker_corners(x, y, robot.marker_height_m, phi, side), 2.0).all():
            marker = marker_corners(x, y, robot.marker_height_m, phi, robot.marker_size_m)
            out[robot.marker_id] = camera.project(marker)
    return out


def blur_line(width: int, height: int, sigma: float, count: int) -> str:
    """Found rate, pose errors and δ̂ at blur σ on ``count`` scenes of 20 robots."""
    lab = lab20(width, height, sigma)
    calibrations = calibrate_virtual(lab, seed=int(100 * sigma))
    cameras = [VirtualCamera(c, lab, seed=50 + k) for k, c in enumerate(lab.cameras)]
    found = views = 0
    position, heading = [], []
    with Localizer(lab, calibrations) as localizer:
        for n in range(count):
            world = random_world(lab, seed=300 + n)
            frames = [Frame(c.camera.id, 0.07 * n, c.render(world, 0.07 * n)) for c in cameras]
            for camera, frame in zip(cameras, frames, strict=True):
                seen: dict[int, list[np.ndarray]] = {}
                for d in localizer.detectors[camera.camera.id].detect(frame.image):
                    seen.setdefault(d.marker_id, []).append(d.corners)
                for marker_id, truth in whole_cards(camera, lab, world).items():
                    views += 1
                    got = seen.get(marker_id, [])
                    found += len(got) == 1 and np.linalg.norm(got[0] - truth, axis=1).max() < 3
            poses = localizer.locate(frames)
            for i, robot in enumerate(lab.robots):
                pose = poses.robot(robot.id)
                if pose is not None:
                    x, y, theta = world.poses[i]
                    position.append(1000 * math.hypot(pose.x - x, pose.y - y))
                    heading.append(math.degrees(abs(math.remainder(pose.theta - theta, math.tau))))
    bias = " / ".join(f"{c.edge_bias_px:.2f}" for c in calibrations.values())
    return (
        f"  σ {sigma:3.1f} px  found {100 * found / max(views, 1):5.1f} % of {views}  position "
        f"median {np.median(position):.2f} p99 {np.percentile(position, 99):.2f} mm  heading p99 "
        f"{np.percentile(heading, 99):.2f}°  corner bias δ̂ {bias} px  (calibration rms "
        + " / ".join(f"{c.rms_px:.2f}" for c in calibrations.values())
        + " px)"
    )


def calibration_line(sigma: float, refinement: str, sensor: bool = True) -> str:
    """Both cameras' calibration rms and δ̂ from their reference images at blur σ."""
    lab = lab20(1280, 960, sigma)
    lab.vision.corner_refinement = refinement
    if not sensor:
        for camera in lab.cameras:
            camera.sensor = None
    calibrations = calibrate_virtual(lab, seed=int(100 * sigma))
    rms = " / ".join(f"{c.rms_px:.3f}" for c in calibrations.values())
    bias = " / ".join(f"{c.edge_bias_px:+.2f}" for c in calibrations.values())
    used = " / ".join(str(len(c.markers_used)) for c in calibrations.values())
    return (
        f"  σ {sigma:3.1f} px  {refinement:<8} {'sensor' if sensor else 'display'}: calibration "
        f"rms {rms} px, δ̂ {bias} px, markers used {used}"
    )


def calibration_lines(refinements: list[str]) -> None:
    print("calibration rms vs blur (1280×960 reference images; sensor RGGB γ2.2 JPEG90, display):")
    for refinement in refinements:
        for sensor in (True, False):
            for sigma in (0.4, 0.9, 1.5):
                print(calibration_line(sigma, refinement, sensor), flush=True)


def lens_line(k1: float, count: int) -> str:
    """Robots and target through a barrel lens with intrinsics; the refusal without them."""
    lab = lab20()
    for camera in lab.cameras:
        f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
        camera.intrinsics = Intrinsics(
            fx=f, fy=f, cx=(camera.width - 1) / 2, cy=(camera.height - 1) / 2, dist=[k1, 0, 0, 0, 0]
        )
    calibrations = calibrate_virtual(lab, seed=3)
    cameras = [VirtualCamera(c, lab, seed=60 + k) for k, c in enumerate(lab.cameras)]
    robots, target = [], []
    with Localizer(lab, calibrations) as localizer:
        for n in range(count):
            world = random_world(lab, seed=400 + n)
            try:
                frames = [Frame(c.camera.id, 0.07 * n, c.render(world, 0.07 * n)) for c in cameras]
            except cv2.error:
                continue  # the renderer's empty-remap-box fault with a lens
            poses = localizer.locate(frames)
            for i, robot in enumerate(lab.robots):
                pose = poses.robot(robot.id)
                if pose is not None:
                    robots.append(
                        1000 * math.hypot(pose.x - world.poses[i, 0], pose.y - world.poses[i, 1])
                    )
            if poses.target is not None:
                target.append(
                    1000
                    * math.hypot(
                        *(np.array([poses.target.x, poses.target.y]) - world.target.position)
                    )
                )
    camera = lab.cameras[0]
    layout = reference_layout(lab, camera)
    image = VirtualCamera(camera, lab, seed=5).render_reference(layout)
    reference = [ReferenceMarker(i, x, y, z, lab.robots[0].marker_size_m) for i, x, y, z in layout]
    forced = calibrate_image(image, reference, lab.vision, camera.id, None, force=True)
    radial = forced.residuals["radial_px_at_corner"]
    return (
        f"  lens k1 {k1:+.3f}: with intrinsics robots p99 {np.percentile(robots, 99):.2f} mm, "
        f"target median {np.median(target):.2f} max {np.max(target):.2f} mm ({len(target)} "
        f"scenes); without: {'refused' if forced.warnings else 'ACCEPTED'} (radial "
        f"{abs(radial):.1f} px at the corner; forced rms {forced.rms_px:.2f} px, "
        f"{len(forced.outliers)} markers dropped)"
    )


SKEW_POSES = [(0.78, 0.35, 1.571), (0.82, 0.62, 1.871), (0.80, 0.90, -1.571), (0.79, 1.18, -1.771)]


def skew_line(skew_s: float, speed_m_s: float, sets: int) -> str:
    """Overlap robots' disagreement with the cameras ``skew_s`` apart, robots at ``speed_m_s``."""
    lab = load_config("paper")
    lab.robots = lab.robots[: len(SKEW_POSES)]
    lab.cameras[0].capture_offset_s, lab.cameras[1].capture_offset_s = 0.0, skew_s
    world = World(lab, np.array(SKEW_POSES))
    for i in range(len(SKEW_POSES)):
        world.set_wheel_speeds(i, speed_m_s, speed_m_s)
    rig = VirtualCameraRig(lab, seed=40)
    pairer = FramePairer([c.id for c in lab.cameras], lab.vision.pair_tolerance_s, 10.0)
    while world.t < (sets - 1) * lab.period_s + skew_s - 1e-9:
        for frame in rig.frames(world):
            pairer.add(Frame(frame.camera_id, frame.stamp, frame.image), now=world.t)
        world.step(0.005)
    for frame in rig.frames(world):
        pairer.add(Frame(frame.camera_id, frame.stamp, frame.image), now=world.t)
    frame_sets = []
    while (frames := pairer.pop(now=1e9)) is not None:
        frame_sets.append(frames)
    calibrations = calibrate_virtual(lab, seed=11)
    compensated, raw = [], []
    with Localizer(lab, calibrations) as localizer:
        for k, frames in enumerate(frame_sets):
            poses = localizer.locate(frames)
            if k >= 2:  # two sets give the velocities
                compensated += [1000 * r.disagreement_m for r in poses.robots if len(r.cameras) > 1]
            with Localizer(lab, calibrations, threads=False) as fresh:  # no velocity: as seen
                raw += [
                    1000 * r.disagreement_m
                    for r in fresh.locate(frames).robots
                    if len(r.cameras) > 1
                ]
    return (
        f"  camera skew {1000 * skew_s:.0f} ms, robots at {100 * speed_m_s:.0f} cm/s: overlap "
        f"disagreement median {np.median(compensated):.2f} max {np.max(compensated):.2f} mm "
        f"(uncompensated median {np.median(raw):.2f} max {np.max(raw):.2f} mm)"
    )


def robustness(count: int) -> None:
    print("found / accuracy vs blur (1280×960, 20 robots, sensor RGGB γ2.2 JPEG90):")
    for sigma in (0.4, 0.8, 1.0, 1.2, 1.5):
        print(blur_line(1280, 960, sigma, count), flush=True)
    print("640×480 (4 cm markers ≈ 16 px: too small for blur > 0.5 px):")
    for sigma in (0.4, 0.7):
        print(blur_line(640, 480, sigma, count), flush=True)
    print(lens_line(-0.045, count), flush=True)
    print(skew_line(0.035, 0.15, 8), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=8)
    parser.add_argument("--blur-scenes", type=int, default=6, help="scenes per blur level")
    parser.add_argument(
        "--tracking-sets", type=int, default=60, help="frame sets of the driving team tracked"
    )
    parser.add_argument("--tracking-only", action="store_true", help="only the tracking lines")
    parser.add_argument(
        "--robustness-only", action="store_true", help="skip the timing lines (blur, lens, skew)"
    )
    parser.add_argument(
        "--calibration-only",
        nargs="*",
        metavar="REFINEMENT",
        help="only the calibration rms lines, for these corner refinements (default: edges)",
    )
    args = parser.parse_args()
    if args.calibration_only is not None:
        calibration_lines(args.calibration_only or ["edges"])
        return
    if args.tracking_only:
        for width, height in GOALS_MS:
            print(tracking_line(width, height, args.tracking_sets, args.repeat), flush=True)
        return
    if args.robustness_only:
        robustness(args.blur_scenes)
        return
    print(
        f"localizer per pair of frames, ms: median / p99 (cores: {os.cpu_count()}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')})"
    )
    default_threads = cv2.getNumThreads()
    for (width, height), goal in GOALS_MS.items():
        lab = lab_at(width, height)
        calibrations = calibrate_virtual(lab)
        data = scenes(lab, args.scenes)
        cpu = cpu_per_frame(lab, calibrations, data)
        print(
            f"{width}×{height}, {args.scenes} scenes × {args.repeat}; CPU per frame (thread "
            f"time, best of 3): detection {cpu['detection']:.2f} ms, blob {cpu['blob']:.2f} ms"
        )
        for cv_threads in (1, default_threads):
            cv2.setNumThreads(cv_threads)
            for threads in (True, False):
                label = f"cv2 threads {cv_threads}, {'2 workers' if threads else 'sequential'}"
                report(label, *run(lab, calibrations, data, args.repeat, threads), goal)
        cv2.setNumThreads(default_threads)
    print("tracking (vision.full_search_period_s 1 s; cv2 threads default, 2 workers):")
    for width, height in GOALS_MS:
        print(tracking_line(width, height, args.tracking_sets, args.repeat), flush=True)
    robustness(args.blur_scenes)


if __name__ == "__main__":
    main()
