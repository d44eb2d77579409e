"""What one virtual camera frame costs to render, with and without the sensor model.

The paper lab's left camera (1280×960) renders the six-robot team, standing still and driving
(wheel speeds 0.15 / 0.13 m/s, so every robot is smeared over the exposure), with today's
display-space renderer (``sensor: null``) and with the sensor model as the lab configures it.
Figures are thread CPU per frame (the emulator renders each camera in its own thread), for
``render`` without the JPEG (the node sends the sensor's JPEG as the bus encoding) and for the
JPEG encode at the sensor's quality. Goal (issue 12): with the sensor model, render ≤ 6 ms per
frame still and ≤ 8 ms driving, so that two cameras at a 70 ms period keep their capture grid on
a 2-core machine with one other busy process. Moving robots are drawn once and smeared (see
``nsblab.sim_backend.cameras``), so driving costs about a smear per robot more than still.
OpenCV's default JPEG (baseline, 4:2:0) is already its fastest: 4:4:4 or OPTIMIZE cost ~2×,
PROGRESSIVE ~5×.

    OMP_NUM_THREADS=1 python bench/render.py --frames 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nsblab.config import load_config
from nsblab.config.schema import SensorModel
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World


def thread_ms(work, frames: int) -> tuple[float, float]:
    """Median and max thread CPU (ms) of ``work(k)`` over ``frames`` calls, after one warm-up."""
    work(0)
    costs = []
    for k in range(1, frames + 1):
        start = time.thread_time()
        work(k)
        costs.append((time.thread_time() - start) * 1000)
    return float(np.median(costs)), float(np.max(costs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20, help="frames timed per line")
    args = parser.parse_args()
    lab = load_config("paper")
    configured = lab.cameras[0]
    variants = {
        "plain renderer (sensor: null)": configured.model_copy(update={"sensor": None}),
        "sensor model as configured": configured.model_copy(
            update={"sensor": configured.sensor or SensorModel()}
        ),
    }
    print(f"== render cost per frame, {configured.width}×{configured.height}, thread CPU ==")
    for name, camera in variants.items():
        cam = VirtualCamera(camera, lab, seed=1)
        for motion in ("still", "driving"):
            world = World(lab)
            if motion == "driving":
                world.wheel_speeds[:] = [0.15, 0.13]
            median, worst = thread_ms(
                lambda k, cam=cam, world=world: cam.render(world, 0.07 * k, compress=False),
                args.frames,
            )
            print(f"  {name:<32} {motion:<8} median {median:6.1f} ms   max {worst:6.1f} ms")
        if cam.sensor is not None:
            frame = cam.render(World(lab), compress=False)
            stage = cam.sensor
            median, _ = thread_ms(lambda k, s=stage, f=frame: s.encode(f), args.frames)
            quality = cam.sensor.model.jpeg_quality
            print(f"  {'JPEG encode at quality ' + str(quality):<41} median {median:6.1f} ms")


if __name__ == "__main__":
    main()
