"""What one virtual camera frame costs, render + sensor model + JPEG, as the camera node sends it.

The paper lab's left camera (1280×960) renders the six-robot team, standing still and driving
(wheel speeds 0.15 / 0.13 m/s, the world stepped 70 ms a frame, so every robot is smeared over
the exposure and redrawn every frame), through the path the camera process takes:
``VirtualCamera.render_jpeg`` (the redrawn boxes, read out over a static read-out, the JPEG
spliced: see ``nsblab.sim_backend.cameras`` and ``sensor``). Figures are process CPU per frame
with OpenCV on one thread, as ``camera_process`` runs it, split by stage:

    render   the moving objects' regions drawn, smeared, blurred, mosaiced (``_redrawn``)
    sensor   those boxes read out (noise, gamma) and demosaiced (``develop_boxes``)
    JPEG     the tiles they touch encoded, spliced into the static read-out's JPEG

Goal (issue 19, item 2): render + sensor + JPEG ≤ 5 ms a frame while the robots drive on the
issue author's machine, which is ~1.6× slower than the one this bench was tuned on: ≈ 3 ms
here (``GOAL_HERE_MS``). The ratio printed is the median over that goal (≤ 1 meets it).
The plain renderer (``sensor: null``) and a whole-frame JPEG encode are printed for reference.

    OMP_NUM_THREADS=1 python bench/render.py --frames 40
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from nsblab import jpeg_tiles
from nsblab.config import load_config
from nsblab.config.schema import Lab, SensorModel
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World

GOAL_AUTHOR_MS = 5.0  # the goal, on the issue author's machine
GOAL_HERE_MS = 3.0  # the same on this ~1.6× faster machine, with room for slower lab PCs
FRAME_S = 0.07


def timed(work: Callable[[], object]) -> tuple[object, float]:
    """``work()``'s result and the process CPU (ms) it took."""
    start = time.process_time()
    result = work()
    return result, (time.process_time() - start) * 1000


def cpu_ms(work: Callable[[], object]) -> float:
    return timed(work)[1]


def stage_costs(cam: VirtualCamera, lab: Lab, driving: bool, frames: int) -> dict[str, list]:
    """Per-frame CPU (ms) of each stage of ``render_jpeg`` over ``frames`` frames, after one
    warm-up frame."""
    world = World(lab)
    if driving:
        world.wheel_speeds[:] = [0.15, 0.13]
    quality = cam.sensor.model.jpeg_quality
    costs: dict[str, list] = {"render": [], "sensor": [], "JPEG": [], "total": []}
    for k in range(frames + 1):
        if driving:
            world.step(FRAME_S)
        t = FRAME_S * (k + 1)
        # render_jpeg's own steps, timed one by one
        parts, render = timed(lambda: cam._redrawn(cam._staged_groups(world, None)))
        developed = cpu_ms(lambda t=t, p=parts: cam.sensor.jpeg_over_static(p, t, quality))
        sensor = cpu_ms(lambda t=t, p=parts: cam.sensor.develop_boxes(p, t))
        jpeg, total = developed - sensor, render + developed
        if k:
            for name, value in zip(costs, (render, sensor, jpeg, total), strict=True):
                costs[name].append(value)
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=40, help="frames timed per line")
    args = parser.parse_args()
    cv2.setNumThreads(1)  # as camera_process runs it
    lab = load_config("paper")
    configured = lab.cameras[0]
    camera = configured.model_copy(update={"sensor": configured.sensor or SensorModel()})
    size = f"{camera.width}×{camera.height}"
    print(f"== camera frame cost, {size}, process CPU, median (best, max) ==")
    for motion in ("still", "driving"):
        cam = VirtualCamera(camera, lab, seed=1)
        costs = stage_costs(cam, lab, motion == "driving", args.frames)
        stages = "  ".join(
            f"{name} {np.median(costs[name]):4.1f}" for name in ("render", "sensor", "JPEG")
        )
        total = float(np.median(costs["total"]))
        print(
            f"  {motion:<8} render+sensor+JPEG {total:5.2f} ms"
            f" (best {np.min(costs['total']):5.2f}, max {np.max(costs['total']):5.1f})"
            f"   [{stages}]   goal ≤ {GOAL_HERE_MS:.0f} ms here: ratio {total / GOAL_HERE_MS:.2f}"
            f"   (author's machine ≈ {total * 1.6:4.1f} of {GOAL_AUTHOR_MS:.0f} ms)"
        )
    plain = VirtualCamera(configured.model_copy(update={"sensor": None}), lab, seed=1)
    world = World(lab)
    world.wheel_speeds[:] = [0.15, 0.13]
    runs = []
    for _ in range(args.frames):
        world.step(FRAME_S)
        runs.append(cpu_ms(lambda: plain.render(world, world.t)))
    print(f"  reference: plain renderer (sensor: null), driving {np.median(runs):5.1f} ms")
    frame = VirtualCamera(camera, lab, seed=1).render(World(lab), compress=False)
    whole = [cpu_ms(lambda: jpeg_tiles.encode(frame, 90)) for _ in range(args.frames)]
    print(f"  reference: whole-frame JPEG encode at quality 90 {np.median(whole):5.1f} ms")


if __name__ == "__main__":
    main()
