"""``nsblab demo``: the paper's escort mission on the built-in emulated lab, end to end.

Six emulated Kheperas on pseudo-terminals, two virtual cameras, and the vision, controller and
driver nodes as separate processes over Zenoh on loopback — the same processes and code a real
lab runs (``EmulatedLab``). The demo starts the mission, prints progress, and writes a run
folder: ``summary.json`` (the offline simulation's metrics, measured from the emulator's true
world, plus the ``loop`` figures), ``trace.npz``, the paper's figures and the nodes' log.

Once the lab is up it prints the commands that watch, steer and e-stop it from another terminal
(the demo claims its lab's address, so ``--config`` alone reaches it). Ctrl-C, closing the
terminal, ``kill`` or a service manager's stop all end it the same way: the drivers stop every
robot, the other nodes follow, and the summary is still written.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import shlex
import threading
import time
from pathlib import Path
from typing import Any

from nsblab.bus.cpu import LAB_GOAL_CORES, cores_line
from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.experiments.commands import mission_lines
from nsblab.lifecycle import stop_on_signals
from nsblab.logs import setup_logging
from nsblab.system.daemon import start_recorder
from nsblab.system.lab import EmulatedLab


def run_demo(args: argparse.Namespace) -> int:
    run_dir = Path(args.out or time.strftime("runs/demo-%Y%m%d-%H%M%S"))
    load_config(args.config)  # a bad lab file fails before anything is made
    prepare_outputs(run_dir, args.record)
    overrides = {"mission": {"duration_s": args.duration}} if args.duration else None
    setup_logging("demo", logging.WARNING)
    stop = threading.Event()
    stop_on_signals(stop)
    lab = EmulatedLab(
        run_dir,
        args.config,
        overrides,
        node_args={"emulator": ["--frames", args.frames]},
        owner="nsblab demo",
    )
    config = lab.lab
    try:
        recorder = start_recorder(config, lab.bus, args.record)
    except BaseException:
        lab.stop()
        raise
    print(
        f"nsblab demo: lab {config.lab!r}, {len(config.robots)} emulated robots, "
        f"{len(config.cameras)} virtual cameras, run folder {run_dir}"
    )
    try:
        lab.supervisor.start()
        if lab.wait_ready(abort=stop):
            # This process hosts the lab's hub: what start-up made is frozen, so the mission's
            # collections scan only what the mission makes and never hold the hub up long.
            gc.freeze()
            print(f"lab ready: nodes {', '.join(sorted(lab.alive))}; all links up; poses arriving")
            print_commands(args.config)
            started = lab.mission("start")
            print(f"mission started ({started.state}); Ctrl-C stops every robot")
            follow(lab, stop)
            lab.measure_cpu()  # before the nodes stop: the mission's steady part
        if stop.is_set():
            print("interrupted: stopping the robots")
    finally:
        lab.supervisor.stop()  # drivers first: their final stops go into the recording
        if recorder is not None:
            print(f"recording {args.record}: {recorder.close()}")
        lab.stop()
    summary = lab.recorder.write_run(run_dir)
    print_summary(summary, run_dir)
    return 0 if summary.get("done_time_s") is not None else 1


def prepare_outputs(run_dir: Path, record: str | None) -> None:
    """The run folder made and the recording's place checked before any node starts."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {run_dir}: cannot create the run folder: {exc.strerror}") from None
    if not os.access(run_dir, os.W_OK):
        raise UserError(f"--out {run_dir}: the run folder is not writable")
    if record:
        path = Path(record)
        folder = path.parent if str(path.parent) else Path(".")
        if path.is_dir():
            raise UserError(f"--record {record}: is a folder, not a file")
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise UserError(f"--record {record}: {folder} is not a writable folder")


def print_commands(config: str) -> None:
    """What to type in another terminal to watch, steer and e-stop this lab."""
    lab = shlex.quote(str(config))
    print(f"  watch it:    nsblab monitor --config {lab}")
    print(f"  e-stop it:   nsblab estop --config {lab}   (release: add --reset)")
    print(f"  mission:     nsblab mission --config {lab} state|pause|resume|stop")


def follow(lab: EmulatedLab, stop: threading.Event) -> None:
    """Print progress once a second until the mission is done, its duration has passed or a
    stop signal came."""
    duration = lab.lab.mission.duration_s
    last = lab.lab.mission.phase_list()[-1].name
    started = time.monotonic()
    next_print = started
    done_at: float | None = None
    while not stop.is_set():
        lab.supervisor.poll()
        if lab.supervisor.failure is not None:
            raise UserError(lab.supervisor.failure.describe())
        now = time.monotonic()
        if now >= next_print:
            print(lab.recorder.progress_line(now - started), flush=True)
            next_print += 1.0
        if done_at is None and lab.recorder.mission == last:
            done_at = now
            print(f"mission done: its last phase, {last}, entered")
        if done_at is not None and now - done_at > 1.0:
            return
        if now - started > duration:
            print(f"duration of {duration:.0f} s reached before the mission ended")
            return
        stop.wait(0.02)


def print_summary(summary: dict[str, Any], run_dir: Path) -> None:
    loop = summary.get("loop", {})
    latency = loop.get("latency_ms", {})

    def fmt(value: Any, unit: str = "", scale: float = 1.0) -> str:
        return "—" if value is None else f"{value * scale:.3g}{unit}"

    if summary.get("config"):
        print("\n".join(line.strip() for line in mission_lines(summary)))
    print(
        f"max robot speed {fmt(summary.get('max_robot_speed_m_s'), ' cm/s', 100)}, "
        f"min robot distance {fmt(summary.get('min_robot_distance_m'), ' cm', 100)}, "
        f"poses {loop.get('poses_received')} received / {loop.get('poses_lost')} lost, "
        f"latency median {fmt(latency.get('median'), ' ms')} p99 {fmt(latency.get('p99'), ' ms')}"
    )
    print(loop_line(loop))
    if loop.get("cpu_cores"):
        print(cores_line(loop["cpu_cores"], LAB_GOAL_CORES))
    print(f"run folder: {run_dir} (summary.json, trace.npz, figures, nodes.log)")


STAGE_LABELS = {
    "capture_to_frames": "frames",
    "localize": "localize",
    "vision_to_controller": "→ctrl",
    "control_step": "step",
    "controller_to_driver": "→driver",
    "held": "held",
    "write": "write",
}


def loop_line(loop: dict[str, Any]) -> str:
    """The delay, the late commands, the write jitter and the stages' p99 on one line."""
    late = loop.get("late_commands") or {}
    fraction = late.get("fraction")
    share = "—" if fraction is None else f"{100 * fraction:.2f} %"
    p99 = (loop.get("jitter_ms") or {}).get("p99")
    stages = loop.get("stages_ms") or {}
    parts = [
        f"{label} {stages[name]['p99']:.0f}"
        for name, label in STAGE_LABELS.items()
        if (stages.get(name) or {}).get("p99") is not None
    ]
    return (
        f"delay {loop.get('actuation_delay_ms', 0):.0f} ms ({loop.get('compensation', '—')}); "
        f"late {late.get('count', 0)} of {late.get('written', '—')} ({share}); "
        f"write jitter p99 {'—' if p99 is None else f'{p99:.1f} ms'}; "
        f"stages p99 ms: {', '.join(parts) or '—'}"
    )
