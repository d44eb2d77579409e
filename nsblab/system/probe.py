"""Observing a live emulated lab from outside, as the tests and ``bench/system.py`` do.

``Observer`` listens on a session of the lab (the hub) to the emulator's true world
(``sim/truth``), the drivers' robot states, the controller's telemetry and the wheel commands,
and keeps them in arrival order with helpers to ask "was every robot at 0 after t?".
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nsblab.bus.messages import RobotState, SimTruth, Telemetry, WheelCommand
from nsblab.bus.session import Bus

# A short escort: the paper's start, the target taken 15 cm instead of 40 cm.
SHORT_MISSION = {"mission": {"waypoints": [{"x": 0.80, "y": 0.95}], "duration_s": 60}}
MOVING_M_S = 0.01  # a robot whose rim speed exceeds this is moving


def wait_until(condition: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``condition`` until truthy (returned); TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@dataclass(frozen=True)
class TruthSample:
    stamp: float
    wheel_speeds: list[list[float]]
    p_speeds: list[float]
    target: list[float]
    target_moving: bool

    def still(self, robots: list[int], ids: list[int]) -> bool:
        """Whether every robot of ``robots`` (ids, in ``ids`` order) has both wheels at 0."""
        return all(self.wheel_speeds[ids.index(r)] == [0.0, 0.0] for r in robots)

    def moving(self, robot: int, ids: list[int]) -> bool:
        return max(abs(v) for v in self.wheel_speeds[ids.index(robot)]) > MOVING_M_S


class Observer:
    """Everything the tests judge by, as heard on the hub session (with arrival order)."""

    def __init__(self, bus: Bus) -> None:
        self.ids = [r.id for r in bus.lab.robots]
        self._lock = threading.Lock()
        self.truth: list[TruthSample] = []
        self.states: dict[int, list[RobotState]] = {i: [] for i in self.ids}
        self.telemetry: list[Telemetry] = []
        self.commands: list[tuple[float, WheelCommand]] = []
        bus.subscribe(bus.keys.truth, SimTruth, self._on_truth)
        bus.subscribe(bus.keys.state_all, RobotState, self._on_state)
        bus.subscribe(bus.keys.telemetry, Telemetry, self._on_telemetry)
        bus.subscribe(bus.keys.cmd_all, WheelCommand, self._on_command)

    def _on_truth(self, truth: SimTruth, key: str) -> None:
        sample = TruthSample(
            truth.stamp, truth.wheel_speeds, truth.p_speeds, truth.target, truth.target_moving
        )
        with self._lock:
            self.truth.append(sample)

    def _on_state(self, state: RobotState, key: str) -> None:
        with self._lock:
            self.states.setdefault(state.robot, []).append(state)

    def _on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        with self._lock:
            self.telemetry.append(telemetry)

    def _on_command(self, command: WheelCommand, key: str) -> None:
        with self._lock:
            self.commands.append((time.time(), command))

    def truth_since(self, stamp: float) -> list[TruthSample]:
        with self._lock:
            return [t for t in self.truth if t.stamp >= stamp]

    def last_state(self, robot: int) -> RobotState | None:
        with self._lock:
            states = self.states.get(robot) or []
            return states[-1] if states else None

    def telemetry_since(self, stamp: float) -> list[Telemetry]:
        with self._lock:
            return [t for t in self.telemetry if t.stamp >= stamp]

    def commands_since(self, stamp: float) -> list[WheelCommand]:
        with self._lock:
            return [c for t, c in self.commands if t >= stamp]

    def any_moving(self, since: float, robots: list[int] | None = None) -> bool:
        robots = robots or self.ids
        return any(t.moving(r, self.ids) for t in self.truth_since(since) for r in robots)

    def wait_moving(self, timeout_s: float = 30.0) -> None:
        since = time.time()
        wait_until(lambda: self.any_moving(since), timeout_s, "a robot to move")


def child_pids(pid: int) -> list[int]:
    """The direct children of a process (Linux /proc)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def lab_processes(marker: str) -> list[int]:
    """Pids of the ``nsblab`` processes whose command line mentions ``marker`` (a run folder)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            argv = cmdline(int(entry.name))
            if any("nsblab" in a for a in argv) and any(marker in a for a in argv):
                pids.append(int(entry.name))
    return pids


def first_still(seen: Observer, since: float) -> TruthSample | None:
    """The first true-world sample after ``since`` with every wheel of the team at 0."""
    return next((t for t in seen.truth_since(since) if t.still(seen.ids, seen.ids)), None)


class Terminal:
    """A process run as a person runs it: in a pseudo-terminal that is its controlling terminal,
    so closing the terminal (``close``) hangs it up exactly as closing a terminal window does."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        import fcntl
        import pty
        import subprocess
        import termios

        self.master, slave = pty.openpty()

        def own_terminal() -> None:
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.process = subprocess.Popen(
            argv,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=env,
            start_new_session=True,
            preexec_fn=own_terminal,
        )
        os.close(slave)
        self._text: list[str] = []
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        import select

        while not self._closing.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self.master, 65536)
            except OSError:
                return
            if not chunk:
                return
            with self._lock:
                self._text.append(chunk.decode("utf-8", "replace"))

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self._text)

    def close(self) -> None:
        """Close the terminal: the kernel hangs up its session (SIGHUP)."""
        self._closing.set()
        self._reader.join()
        os.close(self.master)
