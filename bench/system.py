"""End-to-end figures of the emulated six-robot lab as real processes over Zenoh.

For each mode (``peer``: nodes meshed through a hub session; ``router``: clients of a real
``nsblab router``) and each frame encoding (``jpeg``, ``raw``), the lab runs the escort mission
(the target is sent back and forth so the robots keep driving) for ``--duration`` seconds, and
the bench prints, from what it hears on the bus:

- latency from the frames' capture stamp to the serial write of each wheel command, split in
  stages: capture → frames on the bus (the emulator renders and encodes them: a real camera's
  exposure and read-out, which it stamps *after*), frames → set decoded in the vision node
  (transport, decode, pairing), the localizer (marker and target detection at 1280×960),
  vision → controller sent (pose transport and the control step), controller → serial write
  (command transport, driver); "frames on the bus → serial write" is what a real lab's loop
  costs, and less the localizer, the loop's own overhead;
- period jitter: |Δt − T| between consecutive serial writes of each robot;
- pose sets lost (gaps in ``seq``), commands retried/failed;
- CPU use of each node process (``/proc/<pid>/stat``, % of one core).

It also times, in this process, what the emulator's cameras cost per frame set (render and
JPEG encode of both cameras) and the JPEG decode in the vision node, to separate the inherent
image work from loop overhead. Goals (issue #5): latency p99 ≤ 5 ms, jitter p99 ≤ 2 ms, no pose
set lost. Timings on a shared 2-core machine are pessimistic.

    OMP_NUM_THREADS=1 python bench/system.py --duration 60 --modes peer,router --frames raw,jpeg
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support.probe

from nsblab.bus.messages import FRAME_HEADER, PoseSet, RobotState, SimTruth, WheelCommand
from nsblab.config import load_config
from nsblab.system.lab import EmulatedLab
from tests.support.probe import SHORT_MISSION, child_pids, cmdline

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
GOALS = ({"x": 0.80, "y": 0.95}, {"x": 0.80, "y": 1.10})


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process, s (fields 14 and 15 of /proc/<pid>/stat)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


class LoopProbe:
    """Stage stamps of every (pose set, robot) as heard on the bus."""

    def __init__(self, lab: EmulatedLab) -> None:
        self._lock = threading.Lock()
        self.poses: dict[int, PoseSet] = {}
        self.sent: dict[tuple[int, int], float] = {}
        self.written: dict[int, list[tuple[int, float]]] = defaultdict(list)
        self.states: dict[int, RobotState] = {}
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
            with self._lock:  # the later of the set's frames is the one the set waits for
                self.frames_seen[stamp] = max(self.frames_seen.get(stamp, 0.0), arrived)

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
            writes = self.written[state.robot]
            if not writes or writes[-1] != (last.seq, last.stamp):
                writes.append((last.seq, last.stamp))

    def figures(self, period_s: float) -> dict[str, dict[str, float] | float]:
        with self._lock:
            stages: dict[str, list[float]] = defaultdict(list)
            for robot, writes in self.written.items():
                for seq, written in writes:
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
            jitter = [
                abs(b[1] - a[1] - period_s)
                for writes in self.written.values()
                for a, b in itertools.pairwise(writes)
            ]
            seqs = sorted(self.poses)
            lost = (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
            out: dict[str, dict[str, float] | float] = {
                name: _quantiles(values) for name, values in stages.items()
            }
            out["jitter |Δt−T| of serial writes"] = _quantiles(jitter)
            out["pose sets"] = float(len(seqs))
            out["pose sets expected (wall / T)"] = self.wall_s / period_s
            out["pose sets lost"] = float(lost)
            out["truth messages per second"] = self.truths / max(self.wall_s, 1e-9)
            out["commands retried"] = float(sum(s.retries for s in self.states.values()))
            out["commands failed"] = float(sum(s.failures for s in self.states.values()))
            return out


def _quantiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "p99": float("nan"), "n": 0.0}
    data = np.asarray(values) * 1e3
    return {
        "median": float(np.median(data)),
        "p99": float(np.percentile(data, 99)),
        "n": float(len(data)),
    }


def node_pids(lab: EmulatedLab) -> dict[str, int]:
    pids = {c.spec.kind: c.process.pid for c in lab.supervisor.children if c.process}
    if lab.router is not None:
        pids["router"] = lab.router.pid
    for pid in list(pids.values()):
        for child in child_pids(pid):  # python -m nsblab may fork nothing; kept for daemons
            argv = cmdline(child)
            if "node" in argv:
                pids[argv[argv.index("node") + 1]] = child
    return pids


def run_lab(mode: str, frames: str, duration_s: float, warmup_s: float) -> None:
    overrides = {**SHORT_MISSION, "mission": {**SHORT_MISSION["mission"], "duration_s": 3600}}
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
            pids = node_pids(lab)
            cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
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
            cpu1 = {k: cpu_seconds(p) for k, p in pids.items()}
        _print(mode, frames, duration_s, lab.lab.period_s, probe, cpu0, cpu1, wall)


def _print(mode, frames, duration_s, period_s, probe, cpu0, cpu1, wall) -> None:
    print(f"\n== mode {mode}, frames {frames}, {duration_s:.0f} s ==")
    for name, value in probe.figures(period_s).items():
        if isinstance(value, dict):
            print(
                f"  {name:<44} median {value['median']:7.2f} ms   p99 {value['p99']:7.2f} ms"
                f"   (n={value['n']:.0f})"
            )
        else:
            print(f"  {name:<44} {value:.1f}")
    for kind in sorted(cpu0):
        a, b = cpu0[kind], cpu1.get(kind)
        if a is not None and b is not None:
            print(f"  CPU {kind:<40} {100 * (b - a) / wall:6.1f} % of one core")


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="measured seconds per lab")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring")
    parser.add_argument("--modes", default="peer,router", help="peer and/or router")
    parser.add_argument("--frames", default="raw,jpeg", help="raw and/or jpeg")
    parser.add_argument("--no-images", action="store_true", help="skip the in-process image costs")
    args = parser.parse_args()
    if not args.no_images:
        image_costs()
    for mode in args.modes.split(","):
        for frames in args.frames.split(","):
            run_lab(mode.strip(), frames.strip(), args.duration, args.warmup)
    print("\ngoals: latency p99 ≤ 5 ms, jitter p99 ≤ 2 ms, 0 pose sets lost")


if __name__ == "__main__":
    main()
