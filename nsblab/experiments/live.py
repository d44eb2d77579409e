"""What a live emulated run really did: the trace, the offline metrics and the loop figures.

``LiveRecorder`` listens to the bus like any observer: the emulator's true world
(``sim/truth``), the controller's telemetry, the pose sets and the drivers' robot states. Each
control cycle becomes one trace row in the offline simulation's format — the poses, speeds and
wheels of the *true* world at that moment beside what the controller computed — so the same
``summarize`` and the same figures serve both, and a speed limit is checked against what the
emulated robots really did.

The loop figures follow one command from its capture to its serial write, in stages (Unix s,
reported in ms, median and p99 over the run): capture → frame set held by the vision node
(``frames_at − stamp``), localize (``locate_s``), vision → controller (the controller's cycle
start less the localizer's end), the control step (``cycle_s``), controller → driver
(``received − sent``), held until the instant (``stamp − received``) and the write's round
trip (``acked_s``). ``jitter_ms`` is each on-time write's distance from its scheduled instant
``|stamp − apply_at|``; late writes (the command reached the driver after its instant) are
counted in ``late_commands`` instead, from the drivers' own counters. ``cpu_cores`` is what
each process of the lab cost from the mission's start to its end, in cores (CPU s per wall s,
``nsblab.bus.cpu``), as the lab measured it (None when it did not).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np

from nsblab.bus.messages import LastCommand, PoseSet, RobotState, SimTruth, Telemetry
from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.experiments.figures import write_figures
from nsblab.experiments.metrics import run_config, run_summary, trace_events
from nsblab.experiments.trace import Source, TraceBuilder, save_trace


def quantiles(values: list[float], scale: float = 1.0) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p99": None}
    data = np.asarray(values) * scale
    return {"median": float(np.median(data)), "p99": float(np.percentile(data, 99))}


STAGES = (
    "capture_to_frames",
    "localize",
    "vision_to_controller",
    "control_step",
    "controller_to_driver",
    "held",
    "write",
)


class LiveRecorder:
    def __init__(self, lab: Lab, bus: Bus, source: Source = "truth") -> None:
        self.lab = lab
        self._lock = threading.Lock()
        self._ids = [r.id for r in lab.robots]
        # The same rows a recording of this run gives to ``nsblab plot``; a real lab's from the
        # poses the cameras saw (source "vision").
        self.builder = TraceBuilder(lab, source=source)
        self.truth: SimTruth | None = None
        self.truth_speeds_max = 0.0
        self.truth_wheels_max = 0.0
        self.pose_stamps: dict[int, float] = {}
        self.poses_received = 0
        self.states: dict[int, RobotState] = {}
        self.writes: list[LastCommand] = []  # every distinct write heard during the mission
        self.latencies_s: list[float] = []
        self.pose_sets: dict[int, PoseSet] = {}
        self.cycles: dict[int, Telemetry] = {}
        self.mission = "waiting"
        self.task_names: list[str] = []
        self.last_errors: list[float] = []
        self.cpu_cores: dict[str, Any] | None = None  # set by the lab (nsblab.bus.cpu)
        bus.subscribe(bus.keys.truth, SimTruth, self._on_truth)
        bus.subscribe(bus.keys.poses, PoseSet, self._on_poses)
        bus.subscribe(bus.keys.state_all, RobotState, self._on_state)
        bus.subscribe(bus.keys.telemetry, Telemetry, self._on_telemetry)

    # --- inputs -----------------------------------------------------------------------------

    def _on_truth(self, truth: SimTruth, key: str) -> None:
        with self._lock:
            self.truth = truth
            self.builder.add(truth)
            if self.mission != "waiting":
                self.truth_speeds_max = max(self.truth_speeds_max, max(truth.p_speeds))
                self.truth_wheels_max = max(
                    self.truth_wheels_max, float(np.abs(truth.wheel_speeds).max())
                )

    def _on_poses(self, poses: PoseSet, key: str) -> None:
        with self._lock:
            self.builder.add(poses)
            self.poses_received += 1
            self.pose_stamps[poses.seq] = poses.stamp
            if self.mission != "waiting":
                self.pose_sets[poses.seq] = poses

    def _on_state(self, state: RobotState, key: str) -> None:
        with self._lock:
            previous = self.states.get(state.robot)
            self.states[state.robot] = state
            command = state.last_command
            if command is None or command.stamp == 0.0:
                return
            if (
                previous is not None
                and previous.last_command is not None
                and (previous.last_command.stamp == command.stamp)
            ):
                return  # the same write, reported again
            capture = self.pose_stamps.get(command.seq)
            if capture is not None and self.mission != "waiting":
                self.latencies_s.append(command.stamp - capture)
                self.writes.append(command)

    def _on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        with self._lock:
            self.mission = telemetry.mission
            self.task_names = list(telemetry.tasks)
            self.last_errors = list(telemetry.task_errors)
            self.builder.add(telemetry)
            if self.mission != "waiting":
                self.cycles[telemetry.seq] = telemetry

    # --- reading it -------------------------------------------------------------------------

    def links_up(self) -> set[int]:
        with self._lock:
            return {i for i, s in self.states.items() if s.link == "up"}

    def progress_line(self, elapsed_s: float) -> str:
        with self._lock:
            errors = ", ".join(
                f"{n} {e:.3f}" for n, e in zip(self.task_names, self.last_errors, strict=False)
            )
            up = sum(1 for s in self.states.values() if s.link == "up")
            speed = max(self.truth.p_speeds) if self.truth else 0.0
            return (
                f"t={elapsed_s:5.1f}s  {self.mission:<10}  links {up}/{len(self._ids)}  "
                f"poses {self.poses_received}  max |v_P| now {speed * 100:4.1f} cm/s  "
                f"errors: {errors}"
            )

    def loop_figures(self) -> dict[str, Any]:
        with self._lock:
            seqs = sorted(self.pose_stamps)
            expected = seqs[-1] - seqs[0] + 1 if seqs else 0
            states = list(self.states.values())
            written = sum(s.written for s in states)
            late = sum(s.late for s in states)
            return {
                "poses_received": len(seqs),
                "poses_lost": max(expected - len(seqs), 0),
                "actuation_delay_ms": self.lab.controller.actuation_delay_s * 1e3,
                "compensation": self.lab.controller.compensation,
                "late_commands": {
                    "count": late,
                    "written": written,
                    "fraction": late / written if written else None,
                    "expired": sum(s.expired for s in states),
                },
                "jitter_ms": quantiles(self._jitter_s(), 1e3),
                "stages_ms": {k: quantiles(v, 1e3) for k, v in self._stages_s().items()},
                "latency_ms": quantiles(self.latencies_s, 1e3),
                "commands_retried": sum(s.retries for s in states),
                "commands_failed": sum(s.failures for s in states),
                "cpu_cores": self.cpu_cores,
            }

    def _jitter_s(self) -> list[float]:
        """|write − instant| of each write that reached the driver in time."""
        return [
            abs(w.stamp - w.apply_at)
            for w in self.writes
            if w.apply_at is not None and w.received is not None and w.received <= w.apply_at
        ]

    def _stages_s(self) -> dict[str, list[float]]:
        """The stages of each write whose pose set and control cycle were heard (under lock)."""
        stages: dict[str, list[float]] = {name: [] for name in STAGES}
        for seq, poses in self.pose_sets.items():
            cycle = self.cycles.get(seq)
            if poses.frames_at is None or poses.locate_s is None:
                continue
            stages["capture_to_frames"].append(poses.frames_at - poses.stamp)
            stages["localize"].append(poses.locate_s)
            if cycle is not None:
                located = poses.frames_at + poses.locate_s
                stages["vision_to_controller"].append(cycle.stamp - cycle.cycle_s - located)
                stages["control_step"].append(cycle.cycle_s)
        for w in self.writes:
            if w.sent is None or w.received is None:
                continue
            stages["controller_to_driver"].append(w.received - w.sent)
            stages["held"].append(w.stamp - w.received)
            if w.acked_s is not None:
                stages["write"].append(w.acked_s)
        return stages

    @property
    def rows(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.builder.rows)

    def trace(self) -> dict[str, np.ndarray]:
        with self._lock:
            return self.builder.trace()

    def write_run(
        self, run_dir: Path, events: list[tuple[float | None, str]] | None = None
    ) -> dict[str, Any]:
        """summary.json, trace.npz and the figures of the run; returns the summary.

        The summary has ``metrics.run_summary``'s keys, as offline; its ``mission_events`` are
        ``events`` if given, else those the trace shows (phases, entrapment, arrival). The speed
        maxima also count the truths heard between control cycles."""
        where = "emulated" if self.builder.source == "truth" else "lab"
        config = run_config(self.lab, where)
        loop = self.loop_figures()
        if not self.rows:
            summary = run_summary(None, self.lab, config, events=events or [], loop=loop)
        else:
            trace = self.trace()
            summary = run_summary(
                trace,
                self.lab,
                config,
                events=trace_events(trace) if events is None else events,
                loop=loop,
            )
            summary["max_robot_speed_m_s"] = max(
                summary["max_robot_speed_m_s"], self.truth_speeds_max
            )
            summary["max_wheel_speed_m_s"] = max(
                summary["max_wheel_speed_m_s"], self.truth_wheels_max
            )
            save_trace(trace, run_dir / "trace.npz")
            write_figures(trace, run_dir)
        (run_dir / "summary.json").write_text(
            json.dumps(summary, indent=2) + "\n", encoding="utf-8"
        )
        return summary
