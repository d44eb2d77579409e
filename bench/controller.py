"""Time one full ``Controller.step`` for growing teams, structured against the dense reference.

    /work/venv/bin/python bench/controller.py [--reps N] [--sizes 6 50 500 5000]

Prints the median and p99 of one step (poses in, quantised wheel speeds out) for random,
non-degenerate formations around the target (robots on a jittered ring, so every task is
active and a few obstacle rows too), and the dense/structured ratio. Goals: 6 robots well under
1 ms, 5000 robots within one 70 ms period, structured ≥ 10× faster than dense from 50 robots on.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import time

import numpy as np

from nsblab.config import Lab, load_config
from nsblab.controller.controller import Controller
from nsblab.controller.dense import DenseController

TARGET = np.array([0.8, 0.75])
DENSE_BUDGET_S = 20.0  # skip the dense reference when its estimated run would exceed this


def team_lab(size: int) -> Lab:
    base = load_config("paper")
    data = base.model_dump()
    template = {**base.robots[0].model_dump(), "start": None}
    data["robots"] = [
        {**template, "id": i + 1, "marker_id": i + 1, "link": f"socket://127.0.0.1:{9000 + i}"}
        for i in range(size)
    ]
    return Lab.model_validate(data)


def formation(size: int, rng: np.random.Generator) -> np.ndarray:
    """Robots spread around a ring whose circumference gives each about 0.25 m."""
    radius = max(0.3, 0.25 * size / (2 * np.pi))
    angle = np.sort(rng.uniform(0, 2 * np.pi, size))
    rho = radius * rng.uniform(0.8, 1.2, size)
    xy = TARGET + np.column_stack((rho * np.cos(angle), rho * np.sin(angle)))
    return np.column_stack((xy, rng.uniform(-np.pi, np.pi, size)))


def time_steps(ctrl: Controller, poses: list[np.ndarray], reps: int) -> np.ndarray:
    velocity = np.array([0.01, -0.005])
    ctrl.step(poses[0], TARGET, velocity)  # warm-up: caches and first-call costs
    out = np.empty(reps)
    for k in range(reps):
        p = poses[k % len(poses)]
        start = time.perf_counter_ns()
        ctrl.step(p, TARGET, velocity)
        out[k] = time.perf_counter_ns() - start
    return out / 1e3  # µs


def fmt(us: float) -> str:
    return f"{us / 1e3:9.2f} ms" if us >= 1e3 else f"{us:9.1f} µs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=0, help="steps per size (0: by size)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[6, 50, 500, 5000])
    parser.add_argument("--projection", choices=["nested", "augmented"], default="nested")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"one Controller.step (sequential, operational, {args.projection}), OMP_NUM_THREADS=1")
    print(
        f"{'robots':>7} | {'structured median':>17} {'p99':>12} | "
        f"{'dense median':>13} {'p99':>12} | ratio"
    )
    for size in args.sizes:
        lab = team_lab(size)
        poses = [formation(size, rng) for _ in range(8)]
        reps = args.reps or (2000 if size <= 50 else 200 if size <= 500 else 40)
        fast = time_steps(Controller(lab, projection=args.projection), poses, reps)
        line = f"{size:7d} | {fmt(np.median(fast)):>17} {fmt(np.percentile(fast, 99)):>12} | "
        dense = DenseController(lab, projection=args.projection)
        probe = time_steps(dense, poses, 1) if size <= 1000 else None
        if probe is None:
            # dense cost grows as (2l)³: extrapolate from 500 robots
            small = team_lab(500)
            probe_ctrl = DenseController(small, projection=args.projection)
            base = np.median(time_steps(probe_ctrl, [formation(500, rng)], 3))
            estimate = base * (size / 500) ** 3 / 1e6
            line += f"skipped (est. {estimate:.0f} s per step, {8 * (2 * size) ** 2 / 1e9:.1f} GB"
            line += " per matrix)"
        else:
            dense_reps = max(3, min(reps, int(DENSE_BUDGET_S / max(probe[0] * 1e-6, 1e-9))))
            slow = time_steps(dense, poses, dense_reps)
            line += f"{fmt(np.median(slow)):>13} {fmt(np.percentile(slow, 99)):>12} | "
            line += f"{np.median(slow) / np.median(fast):5.1f}×"
        print(line, flush=True)


if __name__ == "__main__":
    main()
