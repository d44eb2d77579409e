"""End-to-end figures of the emulated six-robot lab as real processes over Zenoh.

For each mode (``peer``: nodes meshed through a hub session; ``router``: clients of a real
``nsblab router``) and each frame encoding (``jpeg``, ``raw``), the lab runs the escort mission
(the target is sent back and forth so the robots keep driving) for ``--duration`` seconds, with
``--load N`` busy background processes (at normal priority, as a browser or a recording on a
lab PC), and the bench prints, from what it hears on the bus:

- latency from the frames' capture stamp to the serial write of each wheel command, split in
  stages: capture → frames on the bus (the emulator renders and encodes them: a real camera's
  exposure and read-out, which it stamps *after*), frames → set decoded in the vision node
  (transport, decode, pairing), the localizer (marker and target detection at 1280×960),
  vision → controller sent (pose transport and the control step), controller → driver
  (command transport), held in the driver until the instant, the write's round trip;
- write jitter: |write − apply_at| of every command that reached the driver before its instant
  (time-triggered actuation, issue #12), and the late and expired commands the drivers counted;
- capture instants skipped by the emulator's cameras (per camera Σ(round(Δstamp/T) − 1)),
  pose sets lost (gaps in ``seq``), commands retried/failed;
- CPU of each part of the lab (cores: CPU seconds per wall second, from every node's
  ``node/*/stats`` and this process, which holds the supervisor and the hub) and the total
  against the budget of issue #19: ≤ 0.8 core for the lab, ≤ 0.05 for each small node.

It also times, in this process, what the emulator's cameras cost per frame set (render and
JPEG encode of both cameras) and the JPEG decode in the vision node, to separate the inherent
image work from loop overhead. Goals (issue #12), printed with ✓/✗: write jitter p99 ≤ 2 ms
quiet and ≤ 3 ms with ``--load 1``, late commands ≤ 0.5 % with the built-in L, no capture
instant skipped and no pose set lost, capture → command at the driver p99 < L, the lab's CPU
≤ 0.8 core. Timings on a shared 2-core machine are pessimistic.

``--startup ROUNDS`` prints instead how fast nodes start (issue #19): each node kind's imports
in a fresh interpreter (wall and CPU), then ROUNDS times the controller of a running lab killed,
restarted by the supervisor and timed from the new process's start to its first telemetry on
the bus (goal ≤ 1 s on a quiet machine), with the CPU it had used by then.

    OMP_NUM_THREADS=1 python bench/system.py --startup 5

    OMP_NUM_THREADS=1 python bench/system.py --duration 60 --modes peer --frames jpeg --load 1
"""

from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support.probe

from busy import start_load, stop_load  # bench/busy.py, beside this script

from nsblab.bus.cpu import LAB_GOAL_CORES, NODE_GOAL_CORES, cores_report, pid_cpu_s
from nsblab.bus.messages import (
    FRAME_HEADER,
    LastCommand,
    PoseSet,
    RobotState,
    SimTruth,
    Telemetry,
    WheelCommand,
)
from nsblab.config import load_config
from nsblab.system.lab import EmulatedLab
from tests.support.probe import SHORT_MISSION

BIG_PARTS = ("cameras", "vision")  # their own goals are per frame (bench/render.py, vision.py)
GOALS = ({"x": 0.80, "y": 0.95}, {"x": 0.80, "y": 1.10})


class LoopProbe:
    """Stage stamps of every (pose set, robot) as heard on the bus."""

    def __init__(self, lab: EmulatedLab) -> None:
        self._lock = threading.Lock()
        self.poses: dict[int, PoseSet] = {}
        self.sent: dict[tuple[int, int], float] = {}
        self.written: dict[int, list[LastCommand]] = defaultdict(list)
        self.states: dict[int, RobotState] = {}
        self.counted_from: dict[int, RobotState] = {}  # each driver's counters when measuring began
        self.capture_stamps: dict[str, list[float]] = defaultdict(list)
        bus = lab.bus
        bus.subscribe(bus.keys.poses, PoseSet, self._on_poses)
        bus.subscribe(bus.keys.cmd_all, WheelCommand, self._on_command)
        bus.subscribe(bus.keys.state_all, RobotState, self._on_state)
        bus.subscribe(bus.keys.truth, SimTruth, self._on_truth)
        # Frames undecoded: only the arrival time per capture stamp (header fields).
        self.frames_seen: dict[float, float] = {}
        self._frames_sub = bus.session.declare_subscriber(bus.keys.camera_all, self._on_frame)
        self.truths = 0
        self.wall_s = 0.0
        self.measuring = False

    def _on_frame(self, sample) -> None:
        arrived = time.time()
        if not self.measuring:
            return
        header = sample.payload.to_bytes()[: FRAME_HEADER.size]
        if len(header) == FRAME_HEADER.size:
            stamp = round(FRAME_HEADER.unpack(header)[4], 6)
            camera = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:  # the later of the set's frames is the one the set waits for
                self.frames_seen[stamp] = max(self.frames_seen.get(stamp, 0.0), arrived)
                self.capture_stamps[camera].append(stamp)

    def _on_truth(self, truth: SimTruth, key: str) -> None:
        if self.measuring:
            self.truths += 1

    def _on_poses(self, poses: PoseSet, key: str) -> None:
        with self._lock:
            if self.measuring:
                self.poses[poses.seq] = poses

    def _on_command(self, command: WheelCommand, key: str) -> None:
        with self._lock:
            if self.measuring:
                self.sent[(command.robot, command.seq)] = command.stamp

    def _on_state(self, state: RobotState, key: str) -> None:
        with self._lock:
            self.states[state.robot] = state
            last = state.last_command
            if not self.measuring or last is None:
                return
            self.counted_from.setdefault(state.robot, state)
            writes = self.written[state.robot]
            if not writes or writes[-1].stamp != last.stamp:
                writes.append(last)

    def figures(self, period_s: float) -> dict[str, dict[str, float] | float]:
        with self._lock:
            stages: dict[str, list[float]] = defaultdict(list)
            for robot, writes in self.written.items():
                for write in writes:
                    seq, written = write.seq, write.stamp
                    if write.received is not None and seq in self.poses:
                        stages[TO_DRIVER].append(write.received - self.poses[seq].stamp)
                    if write.received is not None and write.sent is not None:
                        stages["controller→driver (command transport)"].append(
                            write.received - write.sent
                        )
                        stages["held in the driver until the instant"].append(
                            written - write.received
                        )
                    if write.acked_s is not None:
                        stages["write (D round trip)"].append(write.acked_s)
                    poses = self.poses.get(seq)
                    sent = self.sent.get((robot, seq))
                    if poses is None or sent is None or poses.frames_at is None:
                        continue
                    located = poses.frames_at + (poses.locate_s or 0.0)
                    arrived = self.frames_seen.get(round(poses.stamp, 6))
                    if arrived is not None:
                        stages["capture→frames on the bus (render+encode)"].append(
                            arrived - poses.stamp
                        )
                        stages["frames on the bus→set decoded (vision)"].append(
                            poses.frames_at - arrived
                        )
                        # What a real lab measures: its camera stamps a frame after the grab.
                        stages["frames on the bus→serial write"].append(written - arrived)
                        stages["  … less the localizer (loop overhead)"].append(
                            written - arrived - (poses.locate_s or 0.0)
                        )
                    stages["capture→frames decoded"].append(poses.frames_at - poses.stamp)
                    stages["localizer"].append(poses.locate_s or 0.0)
                    stages["vision→controller sent"].append(sent - located)
                    stages["controller→serial write"].append(written - sent)
                    stages["loop overhead (total − localizer)"].append(
                        written - poses.stamp - (poses.locate_s or 0.0)
                    )
                    stages["TOTAL capture→serial write"].append(written - poses.stamp)
            writes = [w for ws in self.written.values() for w in ws]
            on_time = [
                w
                for w in writes
                if w.apply_at is not None and w.received is not None and w.received <= w.apply_at
            ]
            seqs = sorted(self.poses)
            lost = (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
            out: dict[str, dict[str, float] | float] = {
                name: _quantiles(values) for name, values in stages.items()
            }
            out[JITTER] = _quantiles([abs(w.stamp - w.apply_at) for w in on_time])
            out["period |Δt−T| of serial writes"] = _quantiles(
                [
                    abs(b.stamp - a.stamp - period_s)
                    for ws in self.written.values()
                    for a, b in itertools.pairwise(ws)
                ]
            )
            written, late, expired = self._counted()
            out["commands written"] = float(written)
            out[LATE] = float(late)
            out["late fraction %"] = 100 * late / written if written else float("nan")
            out["commands expired"] = float(expired)
            out[SKIPPED] = float(
                sum(_skipped(stamps, period_s) for stamps in self.capture_stamps.values())
            )
            out["pose sets"] = float(len(seqs))
            out["pose sets expected (wall / T)"] = self.wall_s / period_s
            out["pose sets lost"] = float(lost)
            out["truth messages per second"] = self.truths / max(self.wall_s, 1e-9)
            out["commands retried"] = float(sum(s.retries for s in self.states.values()))
            out["commands failed"] = float(sum(s.failures for s in self.states.values()))
            return out

    def _counted(self) -> tuple[int, int, int]:
        """Commands the drivers wrote, wrote late and let expire while measuring (under lock)."""
        totals = [0, 0, 0]
        for robot, first in self.counted_from.items():
            last = self.states[robot]
            if last.written < first.written:
                continue  # the driver restarted: its counters began again
            totals[0] += last.written - first.written
            totals[1] += last.late - first.late
            totals[2] += last.expired - first.expired
        return totals[0], totals[1], totals[2]


JITTER = "write jitter |write − apply_at| (on time)"
LATE = "commands late"
SKIPPED = "capture instants skipped"
TO_DRIVER = "capture→command at the driver (must be < L)"


def _skipped(stamps: list[float], period_s: float) -> int:
    """Capture instants missing between consecutive frames of one camera."""
    ordered = sorted(set(stamps))
    return sum(max(round((b - a) / period_s) - 1, 0) for a, b in itertools.pairwise(ordered))


def _quantiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "p99": float("nan"), "n": 0.0}
    data = np.asarray(values) * 1e3
    return {
        "median": float(np.median(data)),
        "p99": float(np.percentile(data, 99)),
        "n": float(len(data)),
    }


def run_lab(
    mode: str, frames: str, duration_s: float, warmup_s: float, load: int, delay_s: float | None
) -> bool:
    overrides = {**SHORT_MISSION, "mission": {**SHORT_MISSION["mission"], "duration_s": 3600}}
    if delay_s is not None:
        overrides["controller"] = {"actuation_delay_s": delay_s}
    with tempfile.TemporaryDirectory(prefix=f"bench-system-{mode}-") as tmp:
        lab = EmulatedLab(
            Path(tmp),
            "paper",
            overrides,
            node_args={"emulator": ["--frames", frames]},
            mode="client" if mode == "router" else "peer",
        )
        probe = LoopProbe(lab)
        with lab:
            lab.mission("start")
            time.sleep(warmup_s)
            busy = start_load(load)
            try:
                cpu0 = lab.cpu_sample()
                probe.measuring = True
                started = time.monotonic()
                goal = 0
                while time.monotonic() - started < duration_s:
                    if lab.recorder.mission == "done":  # keep the team driving: send it back
                        goal ^= 1
                        lab.mission("move_target", target=GOALS[goal])
                    lab.supervisor.poll()
                    time.sleep(0.2)
                probe.measuring = False
                wall = time.monotonic() - started
                probe.wall_s = wall
                cpu1 = lab.cpu_sample()
            finally:
                stop_load(busy)
        delay_ms = lab.lab.controller.actuation_delay_s * 1e3
        print(
            f"\n== mode {mode}, frames {frames}, {duration_s:.0f} s, --load {load}, "
            f"L {delay_ms:.0f} ms =="
        )
        figures = probe.figures(lab.lab.period_s)
        _print(figures)
        cores = cores_report(cpu0, cpu1)
        _print_cores(cores)
        return _print_goals(figures, cores, load, lab.lab.controller.actuation_delay_s)


def _print(figures: dict) -> None:
    for name, value in figures.items():
        if isinstance(value, dict):
            print(
                f"  {name:<44} median {value['median']:7.2f} ms   p99 {value['p99']:7.2f} ms"
                f"   (n={value['n']:.0f})"
            )
        else:
            print(f"  {name:<44} {value:.1f}")


def _print_cores(cores: dict) -> None:
    """Cores per budget part, the small nodes against their own goal, and the total."""
    for part, value in cores["nodes"].items():
        goal = "" if part in BIG_PARTS else f"   (goal ≤ {NODE_GOAL_CORES:g})"
        print(f"  CPU {part:<40} {value:6.3f} core{goal}")
    print(f"  CPU {'TOTAL':<40} {cores['total']:6.3f} core   (goal ≤ {LAB_GOAL_CORES:g})")


def _print_goals(figures: dict, cores: dict, load: int, delay_s: float) -> bool:
    """The goals of issue #12 with ✓/✗; True if all are met."""
    jitter_p99 = figures[JITTER]["p99"]
    jitter_goal = 2.0 if load == 0 else 3.0
    to_driver_p99 = figures[TO_DRIVER]["p99"] if TO_DRIVER in figures else float("nan")
    goals = [
        (f"write jitter p99 ≤ {jitter_goal:g} ms (--load {load})", jitter_p99 <= jitter_goal),
        ("late commands ≤ 0.5 %", figures["late fraction %"] <= 0.5),
        ("no capture instant skipped", figures[SKIPPED] == 0),
        ("no pose set lost", figures["pose sets lost"] == 0),
        (f"capture → driver p99 < L = {delay_s * 1e3:.0f} ms", to_driver_p99 < delay_s * 1e3),
        (f"lab CPU ≤ {LAB_GOAL_CORES:g} core", cores["total"] <= LAB_GOAL_CORES),
    ]
    print("  goals:")
    for text, met in goals:
        print(f"    {'✓' if met else '✗'} {text}")
    return all(met for _, met in goals)


def image_costs(iterations: int = 20) -> None:
    """Per frame set, in this process: rendering and JPEG work of the two virtual cameras."""
    import cv2

    from nsblab.sim_backend.node import JPEG_QUALITY
    from nsblab.sim_backend.rig import VirtualCameraRig
    from nsblab.sim_backend.world import World

    lab = load_config("paper")
    world = World(lab)
    rig = VirtualCameraRig(lab, seed=1, compress=False)  # the JPEG is timed on its own
    render, encode, decode = [], [], []
    for k in range(iterations):
        world.advance_to(k * lab.period_s)
        t0 = time.perf_counter()
        frames = [f for f in rig.frames(world) if f.image is not None]
        render.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        encoded = [
            cv2.imencode(".jpg", f.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]
            for f in frames
        ]
        encode.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for data in encoded:
            cv2.imdecode(data, cv2.IMREAD_COLOR)
        decode.append(time.perf_counter() - t0)
    print("\n== image work per frame set (2 cameras, 1280×960, in-process) ==")
    for name, values in (("render", render), ("JPEG encode", encode), ("JPEG decode", decode)):
        q = _quantiles(values)
        print(f"  {name:<36} median {q['median']:7.2f} ms   p99 {q['p99']:7.2f} ms")


NODE_MODULES = {
    "controller": "nsblab.controller.node",
    "driver": "nsblab.driver.node",
    "vision": "nsblab.vision.node",
    "emulator": "nsblab.sim_backend.node",
}
# What ``nsblab node KIND`` imports before it builds its node, timed in a fresh interpreter.
IMPORT_TIMER = (
    "import time; w = time.perf_counter(); c = time.process_time()\n"
    "import nsblab.cli, nsblab.system.runtime, nsblab.system.nodes, {module}\n"
    "print(time.perf_counter() - w, time.process_time() - c)"
)
FIRST_ANSWER_GOAL_S = 1.0  # issue #19: a restarted controller answers within 1 s, quiet machine


def node_imports() -> None:
    """Each node kind's imports in a fresh interpreter: wall and CPU, s."""
    print("\n== node start: imports of `nsblab node KIND` in a fresh interpreter ==")
    for kind, module in NODE_MODULES.items():
        out = subprocess.run(
            [sys.executable, "-c", IMPORT_TIMER.format(module=module)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        wall, cpu = float(out[0]), float(out[1])
        print(f"  {kind:<12} imports {1e3 * wall:6.0f} ms wall  {1e3 * cpu:6.0f} ms CPU")


def controller_restarts(rounds: int, load: int) -> None:
    """Kill the controller of a running lab, let the supervisor restart it and time, from the
    new process's start, its first telemetry on the bus (its answer to a pose set): wall s and
    the CPU s the new process had used by then (``/proc``), which load does not inflate."""
    overrides = {**SHORT_MISSION, "mission": {**SHORT_MISSION["mission"], "duration_s": 3600}}
    answers: list[float] = []
    alive: list[float] = []  # when a controller's liveliness token appeared
    lock = threading.Lock()
    with tempfile.TemporaryDirectory(prefix="bench-restart-") as tmp:
        lab = EmulatedLab(Path(tmp), "paper", overrides)

        def heard(telemetry: Telemetry, key: str) -> None:
            with lock:
                answers.append(time.time())

        def token(node: str, up: bool) -> None:
            if up and node == "controller":
                with lock:
                    alive.append(time.time())

        lab.bus.subscribe(lab.bus.keys.telemetry, Telemetry, heard)
        lab.bus.watch_alive(token, history=False)
        print(f"\n== controller restart → first answer on the bus (--load {load}) ==")
        with lab:
            lab.mission("start")
            time.sleep(2.0)
            busy = start_load(load)
            try:
                for k in range(rounds):
                    wall, cpu, up = _one_restart(lab, answers, alive, lock)
                    met = "✓" if wall <= FIRST_ANSWER_GOAL_S else "✗"
                    print(
                        f"  restart {k + 1}: first telemetry {1e3 * wall:6.0f} ms after the new "
                        f"process started (its session up at {1e3 * up:.0f} ms; "
                        f"{1e3 * cpu:.0f} ms of its CPU)  {met} ≤ {FIRST_ANSWER_GOAL_S:g} s"
                    )
                    time.sleep(1.0)
            finally:
                stop_load(busy)


def _one_restart(
    lab: EmulatedLab, answers: list[float], alive: list[float], lock: threading.Lock
) -> tuple[float, float, float]:
    """(first telemetry, its CPU by then, its liveliness token) s after the new process began."""
    child = next(c for c in lab.supervisor.children if c.spec.kind == "controller")
    assert child.process is not None
    old = child.process.pid
    os.kill(old, 9)
    deadline = time.monotonic() + 60
    while child.process is None or child.process.pid == old:
        if time.monotonic() > deadline:
            raise SystemExit("the supervisor did not restart the controller in 60 s")
        lab.supervisor.poll()
        time.sleep(0.002)
    started = time.time()
    pid = child.process.pid
    while True:
        with lock:
            first = next((t for t in answers if t > started), None)
            up = next((t for t in alive if t > started), float("nan"))
        if first is not None:
            cpu = pid_cpu_s(pid)
            return first - started, cpu if cpu is not None else float("nan"), up - started
        if time.time() - started > 60:
            raise SystemExit("the restarted controller sent no telemetry in 60 s")
        lab.supervisor.poll()
        time.sleep(0.002)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="measured seconds per lab")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring")
    parser.add_argument("--modes", default="peer,router", help="peer and/or router")
    parser.add_argument("--frames", default="raw,jpeg", help="raw and/or jpeg")
    parser.add_argument("--no-images", action="store_true", help="skip the in-process image costs")
    parser.add_argument(
        "--startup",
        type=int,
        metavar="ROUNDS",
        help="only the node start figures: each kind's imports, then ROUNDS controller restarts "
        "timed to their first answer",
    )
    parser.add_argument(
        "--load",
        type=int,
        default=0,
        metavar="N",
        help="N busy background processes at normal priority while measuring (default 0)",
    )
    parser.add_argument(
        "--delay",
        type=float,
        metavar="SECONDS",
        help="controller.actuation_delay_s (L) for the run (default: the built-in lab's)",
    )
    args = parser.parse_args()
    if args.delay is not None and not 0 <= args.delay <= 1:
        parser.error(f"--delay must be 0..1 s, got {args.delay}")
    if args.load < 0:
        parser.error(f"--load must be 0 or more, got {args.load}")
    if args.startup is not None:
        node_imports()
        controller_restarts(args.startup, args.load)
        return
    if not args.no_images:
        image_costs()
    met = [
        run_lab(mode.strip(), frames.strip(), args.duration, args.warmup, args.load, args.delay)
        for mode in args.modes.split(",")
        for frames in args.frames.split(",")
    ]
    print(f"\nall goals met in {sum(met)} of {len(met)} runs")


if __name__ == "__main__":
    main()
