"""Localizer time per pair of frames at 640×480 and 1280×960, split into its stages.

    OMP_NUM_THREADS=1 python bench/vision.py [--scenes 30] [--repeat 8]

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
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

from nsblab.config import load_config
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World, random_start_poses
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.localizer import Localizer
from nsblab.vision.sources import Frame

GOALS_MS = {(640, 480): 6.0, (1280, 960): 20.0}
STAGES = ("detection", "blob", "fusion", "total")


def lab_at(width: int, height: int):
    lab = load_config("paper")
    for camera in lab.cameras:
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
    """Per-stage wall times (ms), CPU ms per pair, and the fraction of robots found."""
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
                    ("blob", localizer.blobs.detect),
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=8)
    args = parser.parse_args()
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


if __name__ == "__main__":
    main()
